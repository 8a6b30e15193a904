"""``ivfc datasets``: check a dataset layout, write derived labels."""
from __future__ import annotations

from pathlib import Path

import click

from .. import conventions as cv
from ..cliutil import Group


def _common(f):
    f = click.option("--dataset", "dataset", type=click.Choice(cv.DATASETS), required=True,
                     help="Dataset layout (synth output uses the same layouts).")(f)
    f = click.option("--root", type=click.Path(path_type=Path), required=True,
                     help="Dataset root (holding Real/, CAMERA/, obj_models/, gts/; or test_set/ for Wild6D).")(f)
    f = click.option("--mug-meta", "mug_meta", type=click.Path(path_type=Path), default=None,
                     help="SPD mug_meta.pkl: output mug poses in SPD's re-centred mug frame "
                          "(t' = t - s R shift, s' = s / scale). Default: the model file's frame.")(f)
    f = click.option("--labels-in-mug-frame", is_flag=True,
                     help="Label pkls without a mug_meta_applied key hold mug poses in the mug_meta frame "
                          "(true for the SPD release).")(f)
    return f


@click.group("datasets", cls=Group)
def datasets() -> None:
    """Dataset readers: validate layouts, derive and cache labels."""


@datasets.command("check")
@_common
@click.option("--split", default=None, help="One split (default: all splits of the dataset).")
@click.option("--cache", "cache_dir", type=click.Path(path_type=Path), default=None,
              help="Label cache written by `ivfc datasets labels`.")
@click.option("--derive", is_flag=True, help="Derive poses for frames without labels (not cached by check).")
@click.option("--examples", default=3, show_default=True, help="Example paths per filter reason.")
def check(dataset, root, mug_meta, labels_in_mug_frame, split, cache_dir, derive, examples):
    """Validate a dataset and print per-split counts; exit 1 if any file is broken."""
    from .check import check_dataset, format_report

    reports = check_dataset(dataset, root, [split] if split else None, progress=True, cache_dir=cache_dir,
                            derive=derive, mug_meta=mug_meta, labels_in_mug_frame=labels_in_mug_frame)
    click.echo(format_report(reports, examples))
    n = sum(len(r.errors) for r in reports)
    if n:
        raise click.ClickException(f"{n} error(s) in {dataset} at {root}")


@datasets.command("labels")
@_common
@click.option("--split", required=True, help="Split to label.")
@click.option("--derive", is_flag=True, help="Derive poses (coord vs depth) where no gts exist.")
@click.option("--out", "cache_dir", type=click.Path(path_type=Path), required=True,
              help="Cache folder (mirrors the dataset tree); existing labels there are kept (resume).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 64), help="Worker processes.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="ray: chunks of frames as Ray tasks (pip install 'ivfc[ray]'); --out must be seen by every node")
@click.option("--ray-address", default=None, help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray)")
def labels(dataset, root, mug_meta, labels_in_mug_frame, split, derive, cache_dir, workers, executor, ray_address):
    """Write gts-matched or derived labels in SPD _label.pkl format under --out; resumable."""
    from . import open_dataset, require_outside
    from .nocs import NocsDataset, cache_labels

    if dataset == "wild6d":
        raise click.ClickException("wild6d frames are annotated; there are no labels to derive")
    require_outside(cache_dir, root)
    ds = open_dataset(dataset, root, split, cache_dir=cache_dir, derive=derive, mug_meta=mug_meta,
                      labels_in_mug_frame=labels_in_mug_frame)
    assert isinstance(ds, NocsDataset)
    if executor == "ray":
        from .ray_labels import cache_labels_ray

        counts = cache_labels_ray(ds, ray_address, progress=True)
    else:
        counts = cache_labels(ds, progress=True, workers=workers)
    click.echo(", ".join(f"{k} {v}" for k, v in counts.items()))
    for s in ds.skipped:
        click.echo(f"  {s.kind}: {s.path}: {s.reason}")
    if counts["failed"]:
        raise click.ClickException(f"{counts['failed']} frame(s) failed")
