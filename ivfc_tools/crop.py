"""Square crop boxes around a 2D bbox and the crop cameras that render/resample straight into them.

A crop box (x0, y0, side) is a square in continuous source-pixel coordinates (pixel (u, v) spans [u, u+1), its
centre at u + 0.5). A crop grid of ``size`` pixels maps crop pixel centre j + 0.5 to source x = x0 + (j + 0.5)/sc
with sc = size / side; its camera is K' = S K with fx' = fx sc, cx' = (cx - x0) sc (same for y).

The stored RGB crop (:func:`crop_rgb`) is the source's own pixels over the smallest pixel-aligned square holding
the box when that square is at most ``size`` px wide (no resampling), else the box resampled down to ``size``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CropBox:
    """Square crop in source pixels: [x0, x0 + side) x [y0, y0 + side) (floats, may leave the image)."""

    x0: float
    y0: float
    side: float

    @property
    def xyxy(self) -> tuple[float, float, float, float]:
        return (self.x0, self.y0, self.x0 + self.side, self.y0 + self.side)

    def scale(self, size: int) -> float:
        """Crop pixels per source pixel at crop resolution ``size``."""
        return size / self.side

    def K(self, K: np.ndarray, size: int) -> np.ndarray:
        """(3, 3) camera of the size x size crop grid given the source camera K (3, 3)."""
        sc = self.scale(size)
        A = np.array([[sc, 0.0, -self.x0 * sc], [0.0, sc, -self.y0 * sc], [0.0, 0.0, 1.0]])
        return A @ np.asarray(K, dtype=np.float64)

    def source_coords(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Continuous source coordinates (size,), (size,) of the crop grid's pixel centres along x and y."""
        j = (np.arange(size) + 0.5) / self.scale(size)
        return self.x0 + j, self.y0 + j


def crop_box(bbox_xyxy, pad: float) -> CropBox:
    """Square box centred on bbox (x1, y1, x2, y2; x2/y2 exclusive) with side = pad * max(w, h).

    ValueError for an empty box (w or h <= 0) or pad <= 0.
    """
    x1, y1, x2, y2 = (float(v) for v in bbox_xyxy)
    w, h = x2 - x1, y2 - y1
    if w <= 0 or h <= 0:
        raise ValueError(f"empty bbox {tuple(bbox_xyxy)}")
    if pad <= 0:
        raise ValueError(f"pad must be > 0, got {pad}")
    side = pad * max(w, h)
    cx, cy = (x1 + x2) / 2.0, (y1 + y2) / 2.0
    return CropBox(cx - side / 2.0, cy - side / 2.0, side)


def pixel_box(box: CropBox) -> CropBox:
    """The smallest square of whole source pixels holding ``box``: x0 = floor(box.x0), y0 = floor(box.y0), side
    the larger of ceil(x0 + side) - x0 along x and y (an integer)."""
    x0, y0 = math.floor(box.x0), math.floor(box.y0)
    side = max(math.ceil(box.x0 + box.side) - x0, math.ceil(box.y0 + box.side) - y0)
    return CropBox(float(x0), float(y0), float(side))


def crop_window(img: np.ndarray, box: CropBox) -> np.ndarray:
    """The source pixels of a pixel-aligned box (:func:`pixel_box`) -> (side, side[, c]) copy, 0 outside the
    image: the box's crop grid at scale 1 sampled at its pixel centres (what :func:`crop_nearest` and
    :func:`crop_bilinear_reference` give there), without resampling."""
    H, W = img.shape[:2]
    x0, y0, n = int(box.x0), int(box.y0), int(box.side)
    if (x0, y0, n) != (box.x0, box.y0, box.side):
        raise ValueError(f"crop_window needs a pixel-aligned box, got {box}")
    out = np.zeros((n, n) + img.shape[2:], img.dtype)
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + n, W), min(y0 + n, H)
    if xa < xb and ya < yb:
        out[ya - y0:yb - y0, xa - x0:xb - x0] = img[ya:yb, xa:xb]
    return out


def crop_rgb(rgb: np.ndarray, box: CropBox, size: int) -> tuple[np.ndarray, CropBox]:
    """The stored RGB crop of ``box`` (H, W, 3) uint8 -> (crop (n, n, 3) uint8, the box its n x n grid covers).

    If the pixel-aligned square holding the box (:func:`pixel_box`) is at most ``size`` px wide: the source
    pixels themselves (:func:`crop_window`, n = its side, black outside the image), so a later crop of the
    stored RGB samples the frame as a crop of the frame would; else ``box`` resampled down to n = ``size``
    (:func:`crop_bilinear`). Either way the crop camera is ``grid_box.K(K, n)``.
    """
    pb = pixel_box(box)
    if pb.side <= size:
        return crop_window(rgb, pb), pb
    return crop_bilinear(rgb, box, size), box


def crop_nearest(img: np.ndarray, box: CropBox, size: int, fill=0) -> np.ndarray:
    """Nearest resampling of img (H, W[, c]) at the crop grid's pixel centres -> (size, size[, c]).

    The source pixel of a centre at continuous x is floor(x); centres outside the image get ``fill``.
    """
    H, W = img.shape[:2]
    xs, ys = box.source_coords(size)
    ix, iy = np.floor(xs).astype(np.int64), np.floor(ys).astype(np.int64)
    okx, oky = (ix >= 0) & (ix < W), (iy >= 0) & (iy < H)
    out = img[np.clip(iy, 0, H - 1)][:, np.clip(ix, 0, W - 1)]
    out = np.array(out, copy=True)
    out[~oky] = fill
    out[:, ~okx] = fill
    return out


def crop_bilinear(rgb: np.ndarray, box: CropBox, size: int) -> np.ndarray:
    """Bilinear resampling of an (H, W, 3) uint8 image over the crop box -> (size, size, 3) uint8.

    Samples at the crop pixel centres (pixel-centre convention on both grids; point sampling, no
    anti-aliasing, as GIVEPose's own crops); outside the image is black. OpenCV's warpAffine (1/32-pixel fixed
    point, faster than Pillow's resampling); :func:`crop_bilinear_reference` is the numpy definition
    it is tested against (|diff| <= 1).
    """
    import cv2

    sc = box.scale(size)
    # OpenCV puts pixel centres at integers: crop centre j maps to source x0 + (j + 0.5) / sc - 0.5
    M = np.array([[1.0 / sc, 0.0, box.x0 + 0.5 / sc - 0.5], [0.0, 1.0 / sc, box.y0 + 0.5 / sc - 0.5]])
    return cv2.warpAffine(np.ascontiguousarray(rgb, dtype=np.uint8), M, (size, size),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=(0, 0, 0))


def single_threaded() -> None:
    """One OpenCV thread in this process (a render worker: the machine's cores already run one each)."""
    import cv2

    cv2.setNumThreads(1)


def crop_bilinear_reference(rgb: np.ndarray, box: CropBox, size: int) -> np.ndarray:
    """Numpy bilinear resampling (slow, exact definition): value at continuous x interpolates pixel centres."""
    H, W = rgb.shape[:2]
    xs, ys = box.source_coords(size)
    fx, fy = xs - 0.5, ys - 0.5
    x0, y0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    ax, ay = (fx - x0)[None, :, None], (fy - y0)[:, None, None]
    img = rgb.astype(np.float64)

    def at(iy, ix):
        v = img[np.clip(iy, 0, H - 1)][:, np.clip(ix, 0, W - 1)]
        inside = ((iy >= 0) & (iy < H))[:, None] & ((ix >= 0) & (ix < W))[None, :]
        return v * inside[..., None]

    out = ((1 - ay) * ((1 - ax) * at(y0, x0) + ax * at(y0, x0 + 1))
           + ay * ((1 - ax) * at(y0 + 1, x0) + ax * at(y0 + 1, x0 + 1)))
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
