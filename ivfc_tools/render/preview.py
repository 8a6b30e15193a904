"""``ivfc preview``: a contact sheet, one row per sample: RGB | NOCS | IVFC | Ball | masks, labelled.

Coordinate maps are shown as colours (x, y, z) + 0.5; the mask panel shows mask.nocs in red, mask.visible in
green and mask.ivfc in blue (so visible-inside-amodal is yellow).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import conventions as cv
from ..fsutil import atomic_path
from ..shards.exr import read_exr
from ..shards.reader import decode_members, iter_shard
from ..shards.sample import SampleMeta


SHOWN = (*(c for m in cv.COORD_MAPS for c in cv.COORD_CHANNELS[m]), *cv.MASK_CHANNELS)
"""The channels a row shows."""


def _checked(ch: dict, where: str) -> dict:
    """``ch`` if it has every shown channel, else ValueError naming the sample."""
    lacking = [c for c in SHOWN if c not in ch]
    if lacking:
        raise ValueError(f"{where}: lacks channel(s) {', '.join(lacking)}")
    return ch


def iter_samples(path, n: int):
    """Up to n (channels, SampleMeta | None, rgb | None) from an EXR (meta from its header), a shard or a render
    folder (shards in name order)."""
    path = Path(path)
    if path.is_file() and path.suffix != ".tar":
        ch, meta = read_exr(path)
        yield _checked(ch, str(path)), (SampleMeta.from_dict(meta, str(path)) if meta else None), None
        return
    tars = sorted(path.glob("*.tar")) if path.is_dir() else [path]
    if not tars:
        raise ValueError(f"{path}: no shards (*.tar) found")
    k = 0
    for tar in tars:
        for key, members in iter_shard(tar):
            if k >= n:
                return
            where = f"{tar}: sample {key}"
            smp = decode_members(members, where)
            yield _checked(smp.channels, f"{where}: {cv.MEMBER_MAPS}"), smp.meta, smp.rgb
            k += 1


def coord_image(ch: dict, m: str) -> np.ndarray:
    c = np.stack([ch[x] for x in cv.COORD_CHANNELS[m]], -1) + 0.5
    return np.clip(c * (ch[f"mask.{m}"][..., None] > 0.5), 0, 1)


def mask_image(ch: dict) -> np.ndarray:
    return np.stack([ch["mask.nocs"], ch["mask.visible"], ch["mask.ivfc"]], -1).clip(0, 1)


def contact_sheet(path, out, n: int = 16) -> int:
    """Write the sheet PNG to ``out`` (atomically: nothing, not even a temporary file, is left if it fails); returns
    the number of rows. ValueError naming ``out`` if it cannot be written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(iter_samples(path, n))
    if not rows:
        raise ValueError(f"{path}: no samples")
    titles = ["RGB", "NOCS", "IVFC", "Ball", "masks n/v/i"]
    fig, axes = plt.subplots(len(rows), 5, figsize=(10, 2.1 * len(rows)), squeeze=False)
    for r, (ch, meta, rgb) in enumerate(rows):
        size = ch["mask.nocs"].shape[0]
        panels = [rgb if rgb is not None else np.zeros((size, size, 3)), coord_image(ch, "nocs"),
                  coord_image(ch, "ivfc"), coord_image(ch, "ball"), mask_image(ch)]
        for c, img in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=9)
        label = f"{meta.category}\n{meta.key}" if meta is not None else "?\n?"
        axes[r, 0].set_ylabel(label, fontsize=7)
    fig.tight_layout()
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=80, format="png")
    except OSError as e:
        raise ValueError(f"{out}: cannot write ({e.strerror or e})") from None
    finally:
        plt.close(fig)
    return len(rows)
