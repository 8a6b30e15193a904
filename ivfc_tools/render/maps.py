"""One instance -> its sample: NOCS, IVFC and Ball maps, depth, masks and RGB over its crop box.

All maps are rendered directly at map resolution through the crop camera K_map (crop.CropBox.K), amodal (the
object alone): NOCS = instance model, IVFC = category consensus mesh, both from a backend (backends.py);
Ball = analytic ray-sphere intersection with the sphere |p| = ball_radius in NOCS space. ``mask.visible`` is
the dataset's instance mask resampled (nearest, pixel centres) to the crop grid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import conventions as cv
from .crop import CropBox, crop_bilinear, crop_box, crop_nearest
from ..datasets.base import Frame, Instance
from .rays import PosedRays


@dataclass(frozen=True)
class MapParams:
    """Render parameters of every sample (the CLI defaults)."""

    map_size: int = 128
    rgb_size: int = 256
    pad: float = 2.0
    ball_radius: float = 0.5
    half: bool = False

    def as_dict(self) -> dict:
        return {"map_size": self.map_size, "rgb_size": self.rgb_size, "pad": self.pad,
                "ball_radius": self.ball_radius, "half": self.half}


@dataclass
class Sample:
    """A rendered instance. channels: name -> (map, map) array (conventions channel names; float32 maps and
    depth, bool masks);
    rgb (rgb, rgb, 3) uint8; meta: the sample JSON (README "Shard format" fields + has_nocs)."""

    key: str
    channels: dict
    rgb: np.ndarray
    meta: dict


def ball_coords(radius: float, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                height: int | None = None, rays: PosedRays | None = None):
    """Amodal (coords (h, w, 3) float32 NOCS, mask bool) of the sphere |p| = radius at pose (s, R, t); h = w if
    height is None. ``rays``: the grid's PosedRays for this K and pose if already built.

    Ray X = λ d (d_z = 1); the hit solves |λ d - t|^2 = (r s)^2 (nearest root, λ > 0); p = R^T (λ d - t) / s.
    """
    if rays is None:
        rays = PosedRays(K, width, width if height is None else height, s, R, t)
    return rays.sphere_coords(radius)


def _mat(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def sample_meta(frame: Frame, inst: Instance, box: CropBox, params: MapParams, has_nocs: bool,
                visib_fract: float | None) -> dict:
    """The sample JSON (key, dataset, split, frame, index, instance_id, class_id, category, model, R, t, s, size,
    K, bbox_xyxy, crop{box_xyxy, map_size, rgb_size, K_map, K_rgb}, handle_visible, visib_fract, has_nocs)."""
    return {
        "key": cv.sample_key(frame.frame, inst.index),
        "dataset": frame.dataset,
        "split": frame.split,
        "frame": frame.frame,
        "index": int(inst.index),
        "instance_id": int(inst.instance_id),
        "class_id": int(inst.class_id),
        "category": inst.category,
        "model": inst.model,
        "R": _mat(inst.R),
        "t": _mat(np.asarray(inst.t).reshape(3)),
        "s": float(inst.s),
        "size": _mat(np.asarray(inst.size).reshape(3)),
        "K": _mat(frame.K),
        "bbox_xyxy": [int(v) for v in inst.bbox_xyxy],
        "crop": {
            "box_xyxy": [float(v) for v in box.xyxy],
            "map_size": params.map_size,
            "rgb_size": params.rgb_size,
            "K_map": _mat(box.K(frame.K, params.map_size)),
            "K_rgb": _mat(box.K(frame.K, params.rgb_size)),
        },
        "handle_visible": bool(inst.handle_visible),
        "visib_fract": visib_fract,
        "has_nocs": bool(has_nocs),
    }


def render_instance(backend, frame: Frame, inst: Instance, color: np.ndarray, ids: np.ndarray,
                    params: MapParams, model_key: str | None, consensus_key: str) -> Sample:
    """Render one instance.

    backend   : a backends.py backend sized (map_size, map_size) holding ``model_key`` and ``consensus_key``
    color     : (H, W, 3) uint8 source frame
    ids       : (H, W) int, the frame's instance-id mask (datasets.io.read_mask); the instance is where == instance_id
    model_key : cached instance model, or None (no model, e.g. Wild6D): zero NOCS channels, mask.nocs 0,
                depth.Z 0, ``has_nocs: false``
    """
    box = crop_box(inst.bbox_xyxy, params.pad)
    n = params.map_size
    Km = box.K(frame.K, n)
    s, R, t = float(inst.s), np.asarray(inst.R, np.float64), np.asarray(inst.t, np.float64).reshape(3)
    ch: dict[str, np.ndarray] = {}
    rays = PosedRays(Km, n, n, s, R, t)  # shared by the three maps
    if model_key is not None:
        depth, nocs, m_nocs = backend.object_coords(model_key, s, R, t, Km, rays=rays)
    else:
        depth = np.zeros((n, n), np.float32)
        nocs = np.zeros((n, n, 3), np.float32)
        m_nocs = np.zeros((n, n), bool)
    _, ivfc, m_ivfc = backend.object_coords(consensus_key, s, R, t, Km, rays=rays)
    ball, m_ball = rays.sphere_coords(params.ball_radius)
    for name, arr in (("nocs", nocs), ("ivfc", ivfc), ("ball", ball)):
        for c, cname in enumerate(cv.COORD_CHANNELS[name]):
            ch[cname] = arr[..., c]
    vis = crop_nearest(ids, box, n, fill=cv.MASK_BACKGROUND) == inst.instance_id
    for cname, m in zip(cv.MASK_CHANNELS, (m_nocs, m_ivfc, m_ball, vis)):
        ch[cname] = m  # bool (the EXR writer stores it as half 0/1)
    ch[cv.DEPTH_CHANNEL] = depth
    rgb = crop_bilinear(color, box, params.rgb_size)
    visib = float((vis & m_nocs).sum() / m_nocs.sum()) if model_key is not None and m_nocs.any() else None
    meta = sample_meta(frame, inst, box, params, model_key is not None, visib)
    return Sample(meta["key"], ch, rgb, meta)
