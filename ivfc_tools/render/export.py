"""``ivfc export --format givepose``: full-frame 8-bit map PNGs where GIVEPose's loader reads them.

For every instance: ``OUT/IVFC/<sub_path>_coor_<idx>.png`` (and ``NOCS/…``, ``Ball/…`` with ``--maps``), the map of
the object alone (amodal) rendered at the source frame's size through its K, encoded like ``_coord.png``
(conventions.encode_coord: RGB = (x + .5, y + .5, .5 - z) * 255, background 0). ``sub_path`` is the colour
file's path relative to the dataset root without its ``_color.png`` / ``.jpg`` suffix (e.g.
``Real/train/scene_1/0000``); ``idx`` is the instance's label index. GIVEPose treats R == 0 as background,
so covered pixels get R >= 1 (a change of at most 1/255 at x = -0.5).

Mugs. GIVEPose's loader (``datasets/load_data_nocs.py``) decodes a mug's PNG as NOCS-bbox-frame coordinates c
and itself applies the model's mug_meta, c' = s0 (c + T0), to reach SPD's re-centred mug frame of its
``_label.pkl`` poses. So the PNGs always hold NOCS-bbox-frame coordinates: a map rendered at a pose in the
mug_meta frame (``--mug-meta``; the instance's ``mug_shift`` / ``mug_scale`` set) is brought back by
c = c' / s0 - T0 before encoding, whatever frame the labels were read in.

Completeness. The loader picks a random label index of the frame and asserts its PNG exists, so an export that
would leave a label index of an exported frame without its PNG (an instance the dataset reader dropped, or one
without a model for ``nocs``) fails with an :class:`ExportError` naming the instances, before writing anything.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from .. import conventions as cv
from ..errors import IvfcError
from ..fsutil import atomic_path
from .maps import ball_coords

MAP_DIRS = {"ivfc": "IVFC", "nocs": "NOCS", "ball": "Ball"}


class ExportError(IvfcError, RuntimeError):
    """An export that would leave a label index without its PNG; the message names the instances."""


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


def to_nocs_frame(coords: np.ndarray, inst) -> np.ndarray:
    """Map coordinates (h, w, 3) in the frame of ``inst``'s pose -> the NOCS bbox frame: c = c' / scale - shift
    for a pose in the mug_meta frame (inverse of SPD's c' = scale (c + shift)), unchanged otherwise."""
    if inst.mug_shift is None:
        return coords
    return (coords / float(inst.mug_scale) - np.asarray(inst.mug_shift, np.float64).reshape(3)).astype(np.float32)


def missing_labels(frames, reader_skipped=()) -> list[str]:
    """Label indices of the frames that would get no PNG: gaps in a frame's label indices, and instances of a
    frame the dataset reader dropped (``reader_skipped`` entries ``'<mask path>#<instance id>'``). Instances the
    reader lists as not visible in the mask are meta-only objects, never label rows (SPD labels come from the
    mask), and are not counted."""
    out = []
    by_mask = {str(f.mask_path): f for f in frames}
    for f in frames:
        have = sorted(i.index for i in f.instances)
        out += [f"{f.frame} label index {i}: dropped by the reader" for i in
                sorted(set(range(have[-1] + 1 if have else 0)) - set(have))]
    for sk in reader_skipped:
        path, reason = sk[0], sk[1]
        mask, sep, inst_id = str(path).rpartition("#")
        if sep and mask in by_mask and "not visible in the mask" not in reason:
            out.append(f"{by_mask[mask].frame} instance {inst_id}: {reason}")
    return out


def _save_png(path: Path, img: np.ndarray) -> None:
    """Write atomically (no temporary file left if it fails); an OSError names ``path``."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray(img).save(tmp, format="PNG", compress_level=1)
    except OSError as e:
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None


def export_givepose(frames, root, worker, out, maps=("ivfc",), ball_radius: float = 0.5, progress: bool = True,
                    reader_skipped=()):
    """Write the PNGs for every instance of ``frames``; ``worker`` is a render.worker.Worker (backend + mesh cache)
    whose backend will be resized per frame; ``reader_skipped``: the dataset reader's skips (see
    :func:`missing_labels`). Returns the written paths; ExportError naming the instances if a label index would
    get no PNG (checked before anything is written)."""
    from tqdm import tqdm

    missing = missing_labels(frames, reader_skipped)
    if "nocs" in maps:
        for f in frames:
            for inst in f.instances:
                mk, reason = worker.model_key(inst)
                if mk is None:
                    missing.append(f"{f.frame} instance {inst.instance_id}: no NOCS map "
                                   f"({reason or 'no instance model'})")
    if missing:
        more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
        raise ExportError(f"{len(missing)} label index(es) would have no PNG, which GIVEPose's loader asserts: "
                          + "; ".join(missing[:5]) + more)
    written = []
    n = sum(len(f.instances) for f in frames)
    with tqdm(total=n, unit="inst", desc="export givepose", disable=not progress) as bar:
        _export_frames(frames, root, worker, out, maps, ball_radius, bar, written)
    return written


def _export_frames(frames, root, worker, out, maps, ball_radius, bar, written: list) -> None:
    for f in frames:
        worker.backend.resize(f.width, f.height)
        for inst in f.instances:
            bar.update(1)
            s, R, t = float(inst.s), np.asarray(inst.R), np.asarray(inst.t).reshape(3)
            for m in maps:
                if m == "ball":
                    coords, mask = ball_coords(ball_radius, s, R, t, f.K, f.width, f.height)
                else:
                    mk, reason = worker.model_key(inst) if m == "nocs" else worker.consensus_key(inst.category)
                    if mk is None:
                        raise ExportError(f"{f.frame} instance {inst.instance_id}: cannot render its {m} map "
                                          f"({reason})")
                    _, coords, mask = worker.backend.object_coords(mk, s, R, t, f.K)
                p = export_png_path(out, f, root, inst.index, m)
                _save_png(p, encode_givepose(to_nocs_frame(coords, inst), mask))
                written.append(p)
