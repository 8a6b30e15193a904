"""Read a dataset split and render it: what ``ivfc render`` does, as one function for scripts.

>>> res = render_split("real275", "/data/NOCS", "test", "PRIORS", "shards/real-test", workers=4)  # doctest: +SKIP
>>> res.samples, res.manifest_path                                                                # doctest: +SKIP

Like ``multiprocessing``, a script calling it with ``workers`` > 1 needs the ``if __name__ == "__main__":`` guard.
"""
from __future__ import annotations

from pathlib import Path

from .config import RenderConfig
from .maps import MapParams
from .preflight import check_priors_dir, require_instances
from .run import RenderResult, run_render
from .worker import prestart


def read_split(dataset: str, root, split: str, out, *, cache_dir=None, derive: bool = False, mug_meta=None,
               workers: int = 1, progress: bool = False) -> tuple[list, list]:
    """(frames, reader skips) of a split, read by ``workers`` processes; ``derive``: derive the labels of
    frames that have none (written to ``cache_dir`` when given, read from it next time). DatasetError on
    failure, or if ``out`` or ``cache_dir`` lies inside the dataset root (nothing writes into a dataset)."""
    from ..datasets import open_dataset, require_outside

    require_outside(out, root)
    if cache_dir is not None:
        require_outside(cache_dir, root)
    ds = open_dataset(dataset, root, split, cache_dir=cache_dir, derive=derive, mug_meta=mug_meta)
    frames = list(ds.frames(progress=progress, workers=workers))
    return frames, list(ds.skipped)


def render_split(dataset: str, root, split: str, priors, out, *, cache_dir=None, derive: bool = False,
                 mug_meta=None, backend: str = "raycast", workers: int = 1, map_size: int = 128,
                 rgb_size: int = 256, pad: float = 2.0, ball_radius: float = 0.5, half: bool = False,
                 shard_size: int = 1000, num_shards: int = 1, shard_index: int = 0, resume: bool = False,
                 progress: bool = False) -> RenderResult:
    """Render NOCS / IVFC / Ball maps of every instance of ``split`` of ``dataset`` ('real275' | 'camera25' |
    'wild6d') under ``root`` into ``out/<dataset>-<split>-%06d.tar`` shards and ``out/manifest.json``, as
    ``ivfc render`` with the same options does (the same bytes for any ``workers``).

    priors : output folder of ``build_priors`` (checked before the split is read)
    sizes  : ``map_size`` / ``rgb_size`` px, crop side = ``pad`` x max(box w, h), ``ball_radius`` NOCS units
    Raises RenderError (a wrong priors folder, a split with no instance at all, e.g. unlabelled without
    ``derive``) or DatasetError, each one line naming the file; returns the :class:`RenderResult`.
    """
    check_priors_dir(priors)
    prestart(backend, workers)  # the raycast workers' imports overlap the reading of the split
    loaders = workers if backend == "raycast" else 1  # (GL runs spawn their workers later, fresh)
    frames, reader_skips = read_split(dataset, root, split, out, cache_dir=cache_dir, derive=derive,
                                      mug_meta=mug_meta, workers=loaders, progress=progress)
    require_instances(frames, reader_skips, derive)
    cfg = RenderConfig(dataset=dataset, split=split, root=str(root), priors=Path(priors), out=Path(out),
                       backend=backend, workers=workers,
                       params=MapParams(map_size, rgb_size, pad, ball_radius, half), shard_size=shard_size,
                       num_shards=num_shards, shard_index=shard_index, resume=resume, reader_skipped=reader_skips,
                       progress=progress)
    return run_render(frames, cfg)
