"""Commands ``ivfc render``, ``ivfc inspect``, ``ivfc preview``, ``ivfc export``: parse options, call one function."""
from __future__ import annotations

import json
from pathlib import Path

import click

from .. import conventions as cv
from ..cliutil import Command, comma_list_option
from .backends import BACKENDS


def _open_frames(dataset, root, split, cache_dir, mug_meta, out, workers: int = 1, labels_in_mug_frame: bool = False):
    """(frames, reader skips) of a split, read by ``workers`` processes; DatasetError on failure, or if ``out``
    lies inside the dataset root."""
    from ..datasets import open_dataset, require_outside

    require_outside(out, root)
    ds = open_dataset(dataset, root, split, cache_dir=cache_dir, mug_meta=mug_meta,
                      labels_in_mug_frame=labels_in_mug_frame)
    frames = list(ds.frames(progress=True, workers=workers))
    return frames, list(ds.skipped)


_dataset_opts = [
    click.option("--dataset", type=click.Choice(cv.DATASETS), required=True),
    click.option("--root", type=click.Path(exists=True, file_okay=False), required=True, help="dataset root"),
    click.option("--split", required=True),
    click.option("--priors", type=click.Path(file_okay=False), required=True, help="output of ivfc build-prior"),
    click.option("--cache-dir", type=click.Path(file_okay=False), default=None, help="derived labels cache"),
    click.option("--mug-meta", type=click.Path(exists=True, dir_okay=False), default=None,
                 help="SPD mug_meta.pkl: mugs in SPD's re-centred frame"),
    click.option("--labels-in-mug-frame", is_flag=True,
                 help="label pkls without a mug_meta_applied key hold mug poses already in the mug_meta frame "
                      "(SPD's released _label.pkl files); needs --mug-meta"),
]


def _with(opts):
    def deco(f):
        for o in reversed(opts):
            f = o(f)
        return f

    return deco


@click.command("render", cls=Command)
@_with(_dataset_opts)
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--backend", type=click.Choice(BACKENDS), default="raycast", show_default=True,
              help="raycast: open3d, exact to ~1e-8 NOCS; egl|osmesa: GL depth, ~1e-4 at 128² (sub-pixel snapping)")
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True)
@click.option("--map-size", type=click.IntRange(8), default=128, show_default=True)
@click.option("--rgb-size", type=click.IntRange(8), default=576, show_default=True,
              help="side of the stored RGB crop; 576 at --pad 2.5 is never upsampled to a 256 px DZI input")
@click.option("--pad", type=click.FloatRange(min=0.1), default=2.5, show_default=True,
              help="stored crop side / max(bbox w, h); >= 2.375 holds every DZI crop (scale 1.25, shift 0.25)")
@click.option("--ball-radius", type=click.FloatRange(min=1e-3), default=0.5, show_default=True)
@click.option("--half", is_flag=True, help="store coordinate channels as half floats")
@click.option("--shard-size", type=click.IntRange(1), default=1000, show_default=True)
@click.option("--num-shards", type=click.IntRange(1), default=1, show_default=True, help="partitions (array jobs)")
@click.option("--shard-index", type=click.IntRange(0), default=0, show_default=True)
@click.option("--resume", is_flag=True, help="re-render only missing/incomplete shards")
def render(dataset, root, split, priors, cache_dir, mug_meta, labels_in_mug_frame, out, backend, workers, map_size,
           rgb_size, pad, ball_radius, half, shard_size, num_shards, shard_index, resume):
    """Render NOCS / IVFC / Ball maps of every instance of a split into EXR tar shards."""
    from .maps import MapParams
    from .config import RenderConfig
    from .run import run_render
    from .worker import prestart

    if shard_index >= num_shards:
        raise click.BadParameter(f"must be < --num-shards ({num_shards})", param_hint="--shard-index")
    prestart(backend, workers)  # the workers' imports overlap the reading of the split
    loaders = workers if backend == "raycast" else 1  # (GL runs spawn their workers later, fresh)
    frames, reader_skips = _open_frames(dataset, root, split, cache_dir, mug_meta, out, loaders, labels_in_mug_frame)
    cfg = RenderConfig(dataset=dataset, split=split, root=str(root), priors=Path(priors), out=Path(out),
                       backend=backend, workers=workers,
                       params=MapParams(map_size, rgb_size, pad, ball_radius, half), shard_size=shard_size,
                       num_shards=num_shards, shard_index=shard_index, resume=resume, reader_skipped=reader_skips)
    res = run_render(frames, cfg)
    for sk in res.skipped:
        click.echo(f"skipped {sk['key']}: {sk['reason']}", err=True)
    if res.shards_rendered and res.samples == 0:
        raise click.ClickException(f"no instance could be rendered (first reason: {res.skipped[0]['reason']})")
    click.echo(f"{res.samples} samples in {len(res.shards_rendered)} new shards ({len(res.shards_kept)} kept) "
               f"in {res.seconds:.1f} s = {res.rate:.1f} instances/s; {len(res.skipped)} skipped; "
               f"{'manifest' if res.manifest_path else 'no manifest'}: {res.manifest_path}")


@click.command("inspect", cls=Command)
@click.argument("path", type=click.Path(exists=True))
@click.option("--json", "as_json", is_flag=True, help="machine-readable output")
def inspect(path, as_json):
    """Show header, channels, dtypes, value ranges, coverage and metadata of an EXR, a shard or a render folder."""
    from .inspect import format_report, inspect_path

    try:
        rep = inspect_path(path)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    click.echo(json.dumps(rep, indent=1, default=str) if as_json else format_report(rep))
    bad = [s["name"] for s in rep.get("shards") or [] if s.get("matches_manifest") is False]
    if bad:  # the report is printed in full first; the exit status tells scripts the render is not intact
        raise click.ClickException(f"{path}: {len(bad)} shard(s) do not match the manifest: {', '.join(bad)}")


@click.command("preview", cls=Command)
@click.argument("path", type=click.Path(exists=True))
@click.option("--out", type=click.Path(dir_okay=False), required=True)
@click.option("--n", type=click.IntRange(1), default=16, show_default=True)
def preview(path, out, n):
    """Contact sheet, one row per sample: RGB | NOCS | IVFC | Ball | masks."""
    from .preview import contact_sheet

    try:
        rows = contact_sheet(path, out, n)
    except ValueError as e:  # ExrError / ShardError: the command's one-line IvfcError handling
        raise click.ClickException(str(e)) from None
    click.echo(f"{rows} samples -> {out}")


@click.command("export", cls=Command)
@click.option("--format", "fmt", type=click.Choice(["givepose"]), default="givepose", show_default=True)
@_with(_dataset_opts)
@click.option("--out", type=click.Path(file_okay=False), required=True)
@comma_list_option("--maps", choices=cv.COORD_MAPS, what="map", default="ivfc", show_default=True,
                   help="comma list of maps")
@click.option("--backend", type=click.Choice(BACKENDS), default="raycast", show_default=True,
              help="raycast: open3d, exact to ~1e-8 NOCS; egl|osmesa: GL depth, ~1e-4 at 128² (sub-pixel snapping)")
@click.option("--ball-radius", type=click.FloatRange(min=1e-3), default=0.5, show_default=True)
def export(fmt, dataset, root, split, priors, cache_dir, mug_meta, labels_in_mug_frame, out, maps, backend,
           ball_radius):
    """Full-frame 8-bit map PNGs where GIVEPose's loader reads them (IVFC/<sub_path>_coor_<idx>.png)."""
    from .export import export_givepose
    from .maps import MapParams
    from ..prior.store import load_consensus
    from .worker import Worker

    frames, reader_skips = _open_frames(dataset, root, split, cache_dir, mug_meta, out,
                                        labels_in_mug_frame=labels_in_mug_frame)
    try:
        for c in sorted({i.category for f in frames for i in f.instances}):
            load_consensus(Path(priors), c)
        w = Worker(backend, MapParams(map_size=16), Path(priors))
        written = export_givepose(frames, root, w, out, maps, ball_radius, reader_skipped=reader_skips)
        w.close()
    except OSError as e:  # prior.store's PriorStoreError is one
        raise click.ClickException(str(e)) from None
    click.echo(f"{len(written)} PNGs under {out}")
