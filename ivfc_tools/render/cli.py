"""Commands ``ivfc render``, ``ivfc inspect``, ``ivfc preview``, ``ivfc export``: parse options, call one function."""
from __future__ import annotations

import json
from pathlib import Path

import click

from .. import conventions as cv
from .backends import BACKENDS
from .skips import DEFAULT_MAX_SKIP_FRACTION


def _open_frames(dataset, root, split, cache_dir, mug_meta, out, workers: int = 1):
    """(frames, reader skips) of a split, read by ``workers`` processes; ClickException with the reader's
    one-line message on failure, or if ``out`` lies inside the dataset root."""
    from ..datasets import DatasetError, open_dataset, require_outside

    try:
        require_outside(out, root)
        ds = open_dataset(dataset, root, split, cache_dir=cache_dir, mug_meta=mug_meta)
        frames = list(ds.frames(progress=True, workers=workers))
    except DatasetError as e:
        raise click.ClickException(str(e)) from None
    return frames, list(ds.skipped)


_max_skip_opt = click.option(
    "--max-skip-fraction", type=click.FloatRange(0, 1), default=DEFAULT_MAX_SKIP_FRACTION, show_default=True,
    help="fail (exit 1, after writing the record) if more of the input than this is broken")


def _report_skips(record: dict, path) -> None:
    """Skips by class on stderr (render.skips); ClickException if the record says the run failed."""
    from .skips import summary_lines

    for line in summary_lines(record["skipped"], record["reader_skipped"]):
        click.echo(line, err=True)
    if record.get("failed"):
        raise click.ClickException(f"{path}: {record['failed']}")


_dataset_opts = [
    click.option("--dataset", type=click.Choice(cv.DATASETS), required=True),
    click.option("--root", type=click.Path(exists=True, file_okay=False), required=True, help="dataset root"),
    click.option("--split", required=True),
    click.option("--priors", type=click.Path(file_okay=False), required=True, help="output of ivfc build-prior"),
    click.option("--cache-dir", type=click.Path(file_okay=False), default=None, help="derived labels cache"),
    click.option("--mug-meta", type=click.Path(exists=True, dir_okay=False), default=None,
                 help="SPD mug_meta.pkl: mugs in SPD's re-centred frame"),
]


def _with(opts):
    def deco(f):
        for o in reversed(opts):
            f = o(f)
        return f

    return deco


@click.command("render")
@_with(_dataset_opts)
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--backend", type=click.Choice(BACKENDS), default="raycast", show_default=True,
              help="raycast: open3d, exact to ~1e-8 NOCS; egl|osmesa: GL depth, ~1e-4 at 128² (sub-pixel snapping)")
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True)
@click.option("--map-size", type=click.IntRange(8), default=128, show_default=True)
@click.option("--rgb-size", type=click.IntRange(8), default=256, show_default=True)
@click.option("--pad", type=click.FloatRange(min=0.1), default=2.0, show_default=True)
@click.option("--ball-radius", type=click.FloatRange(min=1e-3), default=0.5, show_default=True)
@click.option("--half", is_flag=True, help="store coordinate channels as half floats")
@click.option("--shard-size", type=click.IntRange(1), default=1000, show_default=True)
@click.option("--num-shards", type=click.IntRange(1), default=1, show_default=True, help="partitions (array jobs)")
@click.option("--shard-index", type=click.IntRange(0), default=0, show_default=True)
@click.option("--resume", is_flag=True, help="re-render only missing/incomplete shards")
@_max_skip_opt
def render(dataset, root, split, priors, cache_dir, mug_meta, out, backend, workers, map_size, rgb_size, pad,
           ball_radius, half, shard_size, num_shards, shard_index, resume, max_skip_fraction):
    """Render NOCS / IVFC / Ball maps of every instance of a split into EXR tar shards."""
    from .maps import MapParams
    from .config import RenderConfig, RenderError
    from .run import run_render
    from .worker import prestart

    if shard_index >= num_shards:
        raise click.BadParameter(f"must be < --num-shards ({num_shards})", param_hint="--shard-index")
    prestart(backend, workers)  # the workers' imports overlap the reading of the split
    loaders = workers if backend == "raycast" else 1  # (GL runs spawn their workers later, fresh)
    frames, reader_skips = _open_frames(dataset, root, split, cache_dir, mug_meta, out, loaders)
    cfg = RenderConfig(dataset=dataset, split=split, root=str(root), priors=Path(priors), out=Path(out),
                       backend=backend, workers=workers,
                       params=MapParams(map_size, rgb_size, pad, ball_radius, half), shard_size=shard_size,
                       num_shards=num_shards, shard_index=shard_index, resume=resume, reader_skipped=reader_skips,
                       max_skip_fraction=max_skip_fraction)
    try:
        res = run_render(frames, cfg)
    except RenderError as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"{res.samples} samples in {len(res.shards_rendered)} new shards ({len(res.shards_kept)} kept) "
               f"in {res.seconds:.1f} s = {res.rate:.1f} instances/s; {len(res.skipped)} skipped; "
               f"{'manifest' if res.manifest_path else 'no manifest'}: {res.manifest_path}")
    _report_skips(res.manifest, res.manifest_path)


@click.command("inspect")
@click.argument("path", type=click.Path(exists=True))
@click.option("--json", "as_json", is_flag=True, help="machine-readable output")
def inspect(path, as_json):
    """Show header, channels, dtypes, value ranges, coverage and metadata of an EXR, a shard or a render folder;
    exit 1 if anything is wrong (listed: broken or extra members, shards that differ from the manifest)."""
    from .inspect import format_report, inspect_path

    try:
        rep = inspect_path(path)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    click.echo(json.dumps(rep, indent=1, default=str) if as_json else format_report(rep))
    if rep["problems"]:  # (all listed above)
        raise click.ClickException(f"{rep['problems'][0]} ({len(rep['problems'])} problem(s) in {path})")


@click.command("preview")
@click.argument("path", type=click.Path(exists=True))
@click.option("--out", type=click.Path(dir_okay=False), required=True)
@click.option("--n", type=click.IntRange(1), default=16, show_default=True)
def preview(path, out, n):
    """Contact sheet, one row per sample: RGB | NOCS | IVFC | Ball | masks."""
    from ..shards.exr import ExrError
    from .preview import contact_sheet
    from ..shards import ShardError

    try:
        rows = contact_sheet(path, out, n)
    except (ValueError, ExrError, ShardError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"{rows} samples -> {out}")


@click.command("export")
@click.option("--format", "fmt", type=click.Choice(["givepose"]), default="givepose", show_default=True)
@_with(_dataset_opts)
@click.option("--out", type=click.Path(file_okay=False), required=True)
@click.option("--maps", default="ivfc", show_default=True, help="comma list of ivfc,nocs,ball")
@click.option("--backend", type=click.Choice(BACKENDS), default="raycast", show_default=True,
              help="raycast: open3d, exact to ~1e-8 NOCS; egl|osmesa: GL depth, ~1e-4 at 128² (sub-pixel snapping)")
@click.option("--ball-radius", type=click.FloatRange(min=1e-3), default=0.5, show_default=True)
@_max_skip_opt
def export(fmt, dataset, root, split, priors, cache_dir, mug_meta, out, maps, backend, ball_radius,
           max_skip_fraction):
    """Full-frame 8-bit map PNGs where GIVEPose's loader reads them (IVFC/<sub_path>_coor_<idx>.png)."""
    from .export import MAP_DIRS, export_givepose
    from .maps import MapParams
    from ..prior.store import load_consensus
    from .worker import Worker

    wanted = [m.strip() for m in maps.split(",") if m.strip()]
    bad = [m for m in wanted if m not in MAP_DIRS]
    if bad or not wanted:
        raise click.BadParameter(f"unknown map(s) {', '.join(bad) or '(none)'}; use ivfc,nocs,ball",
                                 param_hint="--maps")
    frames, reader_skips = _open_frames(dataset, root, split, cache_dir, mug_meta, out)
    try:
        for c in sorted({i.category for f in frames for i in f.instances}):
            load_consensus(Path(priors), c)
        w = Worker(backend, MapParams(map_size=16), Path(priors))
        written, skipped = export_givepose(frames, root, w, out, wanted, ball_radius)
        w.close()
    except OSError as e:  # prior.store's PriorStoreError is one
        raise click.ClickException(f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e)) from None
    click.echo(f"{len(written)} PNGs under {out}; {len(skipped)} skipped")
    _report_skips(*_export_record(Path(out), frames, wanted, written, skipped, reader_skips, max_skip_fraction))


def _export_record(out: Path, frames, maps, written, skipped, reader_skips, max_fraction) -> tuple[dict, Path]:
    """Write ``OUT/export.json`` (what was written, every skip, whether the run failed: render.skips) -> (record,
    path)."""
    from ..fsutil import write_json
    from .skips import verdict

    skipped = [{"key": k, "reason": r} for k, r in skipped]
    reader = [{"path": sk.path, "reason": sk.reason, "kind": sk.kind} for sk in reader_skips]
    planned = len(maps) * sum(len(f.instances) for f in frames)
    record = {"format": "ivfc-export/1", "maps": list(maps), "pngs": len(written), "planned": planned,
              "skipped": skipped, "reader_skipped": reader, "max_skip_fraction": max_fraction,
              "failed": verdict(planned, len(written), skipped, reader, max_fraction)}
    path = out / "export.json"
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(path, record)
    except OSError as e:
        raise click.ClickException(f"{path}: cannot write ({e.strerror or e})") from None
    return record, path
