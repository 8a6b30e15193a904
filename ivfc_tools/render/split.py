"""Read a dataset split and render it: what ``ivfc render`` does, as one function for scripts.

>>> res = render_split("real275", "/data/NOCS", "test", "PRIORS", "shards/real-test", workers=4)  # doctest: +SKIP
>>> res.samples, res.manifest_path                                                                # doctest: +SKIP

Like ``multiprocessing``, a script calling it with ``workers`` > 1 needs the ``if __name__ == "__main__":`` guard.
"""
from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

from .config import RenderConfig
from .maps import MapParams
from .planfile import frames_of, read_plan
from .preflight import check_priors_dir, require_instances
from .run import RenderResult, run_render, write_render_plan
from .worker import prestart


def read_split(dataset: str, root, split: str, out, *, cache_dir=None, derive: bool = False, mug_meta=None,
               labels_in_mug_frame: bool = False, names=None, verify: bool = True, workers: int = 1,
               progress: bool = False) -> tuple[list, list]:
    """(frames, reader skips) of a split, read by ``workers`` processes; ``derive``: derive the labels of
    frames that have none (written to ``cache_dir`` when given, read from it next time); ``names``: only these
    frames; ``verify``: decode the depth of frames with an SPD ``_label.pkl`` too (SPD applied its filters when it
    wrote them). DatasetError on failure, or if ``out`` or ``cache_dir`` lies inside the dataset root (nothing
    writes into a dataset)."""
    from ..datasets import open_dataset, require_outside

    require_outside(out, root)
    if cache_dir is not None:
        require_outside(cache_dir, root)
    ds = open_dataset(dataset, root, split, cache_dir=cache_dir, derive=derive, mug_meta=mug_meta,
                      labels_in_mug_frame=labels_in_mug_frame, verify_depth=verify)
    frames = list(ds.frames(progress=progress, workers=workers, names=names))
    return frames, list(ds.skipped)


def _prepare(dataset, root, split, priors, out, plan, *, cache_dir, derive, mug_meta, labels_in_mug_frame, backend,
             workers, map_size, rgb_size, pad, ball_radius, half, shard_size, num_shards, shard_index, resume,
             verify, executor, max_skip_fraction, progress, log=None):
    """(frames, RenderConfig): the priors checked, then the split read (only this partition's frames if ``plan``)."""
    check_priors_dir(priors)
    names = None
    if plan is not None:  # only the frames of this partition's shards
        names = frames_of(plan, [j for j in range(len(plan["shards"])) if j % num_shards == shard_index])
    if executor == "local":
        prestart(backend, workers)  # the raycast workers' imports overlap the reading of the split
    loaders = workers if backend == "raycast" and executor == "local" else 1  # (GL runs spawn workers later)
    frames, reader_skips = read_split(dataset, root, split, out, cache_dir=cache_dir, derive=derive,
                                      mug_meta=mug_meta, labels_in_mug_frame=labels_in_mug_frame, names=names,
                                      verify=verify, workers=loaders, progress=progress)
    if plan is not None and log is not None:
        n_all = len({name for sh in plan["shards"] for name, _ in sh["frames"]})
        log(f"plan.json: read {len(names)} of {n_all} planned frames (shards {shard_index} mod {num_shards})")
    require_instances(frames, reader_skips, derive)
    cfg = RenderConfig(dataset=dataset, split=split, root=str(root), priors=Path(priors), out=Path(out),
                       backend=backend, workers=workers,
                       params=MapParams(map_size, rgb_size, pad, ball_radius, half), shard_size=shard_size,
                       num_shards=num_shards, shard_index=shard_index, resume=resume, reader_skipped=reader_skips,
                       max_skip_fraction=max_skip_fraction, progress=progress)
    return frames, cfg


_RUN_DEFAULTS = {f.name: f.default for f in fields(RenderConfig)
                 if f.name in ("backend", "workers", "shard_size", "num_shards", "shard_index", "resume",
                               "max_skip_fraction")}
_DEFAULTS = dict(cache_dir=None, derive=False, mug_meta=None, labels_in_mug_frame=False, verify=False,
                 executor="local", progress=False, **_RUN_DEFAULTS, **asdict(MapParams()))
"""render_split's option defaults: the map parameters' and the run configuration's own (defined once there)."""


def render_split(dataset: str, root, split: str, priors, out, *, ray_address=None, log=None,
                 **options) -> RenderResult:
    """Render NOCS / IVFC / Ball maps of every instance of ``split`` of ``dataset`` ('real275' | 'camera25' |
    'wild6d') under ``root`` into ``out/<dataset>-<split>-%06d.tar`` shards and ``out/manifest.json``, as
    ``ivfc render`` with the same options does (the same bytes for any ``workers`` or executor).

    priors  : output folder of ``build_priors`` (checked before the split is read)
    options : as the CLI's (defaults in ``_DEFAULTS``): ``map_size`` / ``rgb_size`` px, crop side = ``pad`` x
              max(box w, h), ``ball_radius`` NOCS units, ``workers``, ``num_shards`` / ``shard_index``
              (partitions; an ``out/plan.json`` from :func:`plan_split` limits reading to this partition's
              frames), ``executor`` 'local' | 'ray' (one Ray task per shard, joining ``ray_address``);
    log     : callable(str) for progress notes (the frames a partition reads), e.g. ``print``
    Raises RenderError (a wrong priors folder, a split with no instance at all, e.g. unlabelled without
    ``derive``) or DatasetError, each one line naming the file; returns the :class:`RenderResult`.
    """
    opts = {**_DEFAULTS, **options}
    plan = read_plan(Path(out))
    frames, cfg = _prepare(dataset, root, split, priors, out, plan, log=log, **opts)
    run_exec = None
    if opts["executor"] == "ray":
        from .ray_executor import RayExecutor

        run_exec = RayExecutor(ray_address)
    return run_render(frames, cfg, plan=plan, executor=run_exec)


def plan_split(dataset: str, root, split: str, priors, out, **options) -> tuple[Path, int]:
    """``ivfc render --plan-only``: read the whole split once and write ``out/plan.json`` (items -> shards, each
    shard's frames) for partitioned runs; returns (its path, the number of planned instances)."""
    opts = {**_DEFAULTS, **options}
    frames, cfg = _prepare(dataset, root, split, priors, out, None, **opts)
    return write_render_plan(frames, cfg), sum(len(f.instances) for f in frames)
