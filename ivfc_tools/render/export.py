"""``ivfc export --format givepose``: full-frame 8-bit map PNGs where GIVEPose's loader reads them.

For every instance: ``OUT/IVFC/<sub_path>_coor_<idx>.png`` (and ``NOCS/…``, ``Ball/…`` with ``--maps``), the map of
the object alone (amodal) rendered at the source frame's size through its K, encoded like ``_coord.png``
(conventions.encode_coord: RGB = (x + .5, y + .5, .5 - z) * 255, background 0). ``sub_path`` is the colour
file's path relative to the dataset root without its ``_color.png`` / ``.jpg`` suffix (e.g.
``Real/train/scene_1/0000``); ``idx`` is the instance's label index. GIVEPose treats R == 0 as background,
so covered pixels get R >= 1 (a change of at most 1/255 at x = -0.5).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from .. import conventions as cv
from ..fsutil import atomic_path
from .maps import ball_coords

MAP_DIRS = {"ivfc": "IVFC", "nocs": "NOCS", "ball": "Ball"}


def sub_path(frame, root) -> str:
    """Colour file relative to root, without the frame suffix (e.g. 'Real/train/scene_1/0000')."""
    rel = Path(os.path.relpath(frame.color_path, root)).as_posix()
    for suf in ("_color.png", ".jpg", ".png"):
        if rel.endswith(suf):
            return rel[: -len(suf)]
    return rel


def export_png_path(out, frame, root, idx: int, m: str) -> Path:
    return Path(out) / MAP_DIRS[m] / f"{sub_path(frame, root)}_coor_{int(idx)}.png"


def encode_givepose(coords: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(h, w, 3) NOCS + bool mask -> uint8 (h, w, 3) ``_coord.png`` encoding, covered pixels R >= 1."""
    img = cv.encode_coord(coords, mask)
    img[..., 0] = np.where(mask, np.maximum(img[..., 0], 1), 0)
    return img


def _save_png(path: Path, img: np.ndarray) -> None:
    """Write atomically (no temporary file left if it fails); an OSError names ``path``."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray(img).save(tmp, format="PNG", compress_level=1)
    except OSError as e:
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None


def export_givepose(frames, root, worker, out, maps=("ivfc",), ball_radius: float = 0.5, progress: bool = True):
    """Write the PNGs for every instance of ``frames``; ``worker`` is a render.worker.Worker (backend + mesh cache)
    whose backend will be resized per frame. Returns (written paths, skipped [(key, reason)])."""
    from tqdm import tqdm

    written, skipped = [], []
    n = sum(len(f.instances) for f in frames)
    with tqdm(total=n, unit="inst", desc="export givepose", disable=not progress) as bar:
        _export_frames(frames, root, worker, out, maps, ball_radius, bar, written, skipped)
    return written, skipped


def _export_frames(frames, root, worker, out, maps, ball_radius, bar, written: list, skipped: list) -> None:
    for f in frames:
        worker.backend.resize(f.width, f.height)
        for inst in f.instances:
            key = cv.sample_key(f.frame, inst.index)
            bar.update(1)
            s, R, t = float(inst.s), np.asarray(inst.R), np.asarray(inst.t).reshape(3)
            for m in maps:
                if m == "ball":
                    coords, mask = ball_coords(ball_radius, s, R, t, f.K, f.width, f.height)
                else:
                    mk, reason = worker.model_key(inst) if m == "nocs" else worker.consensus_key(inst.category)
                    if mk is None:
                        skipped.append((key, reason or "no instance model (has_nocs false)"))
                        continue
                    _, coords, mask = worker.backend.object_coords(mk, s, R, t, f.K)
                p = export_png_path(out, f, root, inst.index, m)
                _save_png(p, encode_givepose(coords, mask))
                written.append(p)
