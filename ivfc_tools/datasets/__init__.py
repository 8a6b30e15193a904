"""Dataset readers behind one interface: ``open_dataset(name, root, split) -> Dataset`` yielding ``Frame`` s.

>>> ds = open_dataset("real275", "/data/NOCS", "train", cache_dir="/cache", derive=True)   # doctest: +SKIP
>>> for frame in ds.frames(): ...                                                            # doctest: +SKIP
>>> ds.skipped   # [(path, reason), ...] of everything dropped, each with .kind             # doctest: +SKIP
"""
from __future__ import annotations

from pathlib import Path

from .. import conventions as cv
from .base import Dataset, Frame, Instance, Skip
from .io import DatasetError
from .labels import read_mug_meta
from .nocs import SPECS, NocsDataset
from .wild6d import Wild6DDataset

SPLITS: dict[str, tuple[str, ...]] = {**{k: v.layout.splits for k, v in SPECS.items()}, "wild6d": ("test",)}


def open_dataset(name: str, root, split: str, *, cache_dir=None, derive: bool = False, mug_meta=None,
                 labels_in_mug_frame: bool = False, categories=None, seed: int = 0,
                 verify_depth: bool = True) -> Dataset:
    """Open a split of ``name`` in cv.DATASETS ('real275' | 'camera25' | 'wild6d') under ``root``.

    cache_dir : folder for derived labels (mirrors the dataset tree; the dataset dir is never written)
    derive    : derive poses (Umeyama + RANSAC on _coord.png vs depth) for frames with no label pkl / gts
    mug_meta  : path of SPD ``mug_meta.pkl`` (or its loaded dict): mug poses are output in SPD's re-centred
                mug frame (Instance.mug_shift/mug_scale set); None: in the model file's own NOCS frame
    labels_in_mug_frame : label pkls without a ``mug_meta_applied`` key hold mug poses in the mug_meta frame
                (True for the SPD release)
    categories: Wild6D only, restrict to these categories
    verify_depth: REAL275/CAMERA25: False skips the depth of frames that have an SPD ``_label.pkl``
    Raises DatasetError (one line naming the path) for an unknown dataset/split or a missing split folder.
    """
    if name not in cv.DATASETS:
        raise DatasetError(Path(root), f"unknown dataset {name!r} (expected {', '.join(cv.DATASETS)})")
    if isinstance(mug_meta, (str, Path)):
        mug_meta = read_mug_meta(mug_meta)
    if name == "wild6d":
        return Wild6DDataset(root, split, categories=categories)
    return NocsDataset(SPECS[name], root, split, cache_dir=cache_dir, derive=derive, mug_meta=mug_meta,
                       labels_in_mug_frame=labels_in_mug_frame, seed=seed, verify_depth=verify_depth)


__all__ = ["open_dataset", "Dataset", "Frame", "Instance", "Skip", "DatasetError", "SPLITS", "NocsDataset",
           "Wild6DDataset"]


def require_outside(out, root) -> None:
    """DatasetError unless ``out`` lies outside the dataset folder ``root`` (compared resolved, symlinks
    followed): no command writes into a dataset."""
    out_r, root_r = Path(out).resolve(), Path(root).resolve()
    if out_r == root_r or root_r in out_r.parents:
        raise DatasetError(out, f"--out must lie outside the dataset directory {root}")
