"""Small, exact ivfc shards for the train tests: analytic ray casting of boxes (NOCS maps), ellipsoids (a stand-in
consensus shape, IVFC maps) and the NOCS-space ball, written by the shard writer of ``ivfc render``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ivfc_tools import conventions as cv
from ivfc_tools.crop import crop_box
from ivfc_tools.shards.sample import CropMeta, Sample, SampleMeta
from ivfc_tools.shards.writer import ShardWriter, encode_sample

K = cv.REAL275_K
MAP_SIZE, RGB_SIZE, PAD = 128, 256, 2.0
# per class: box extents (before unit-diagonal normalization)
EXTENTS = {1: (0.3, 0.9, 0.3), 2: (0.8, 0.35, 0.8), 3: (0.6, 0.45, 0.35), 4: (0.4, 0.6, 0.4),
           5: (0.9, 0.5, 0.7), 6: (0.55, 0.5, 0.45)}
COLORS = {1: (200, 60, 60), 2: (60, 200, 60), 3: (60, 60, 200), 4: (200, 200, 60), 5: (200, 60, 200),
          6: (60, 200, 200)}


def half_extents(cid, extents=None):
    """Unit-diagonal half extents of class cid's box (``extents``: box extents overriding the class's)."""
    e = np.asarray(EXTENTS[cid] if extents is None else extents, dtype=np.float64)
    return e / np.linalg.norm(e) / 2


def _ray_box(o, d, h):
    """Slab test: rays o + l d (n, 3) against the box |p| <= h -> (hit (n,), l (n,), normal axis (n,))."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        l1, l2 = (-h - o) * inv, (h - o) * inv
    lo, hi = np.minimum(l1, l2), np.maximum(l1, l2)
    lnear, lfar = lo.max(1), hi.min(1)
    return (lnear <= lfar) & (lnear > 0), lnear, lo.argmax(1)


def _ray_ellipsoid(o, d, radii):
    o, d = o / radii, d / radii
    a, b, c = (d * d).sum(1), 2 * (o * d).sum(1), (o * o).sum(1) - 1
    disc = b * b - 4 * a * c
    lam = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return (disc >= 0) & (lam > 0), lam


def _cast(K_crop, n, s, R, t, shape, cid, extents=None):
    """Amodal map of one shape through crop camera K_crop (n x n): coords (n, n, 3), mask (n, n), depth, axis."""
    rays = cv.pixel_rays(K_crop, n, n).reshape(-1, 3)
    o = np.broadcast_to(-R.T @ t / s, rays.shape)
    d = rays @ R / s                      # object-frame direction per unit camera z
    if shape == "box":
        hit, lam, axis = _ray_box(o, d, half_extents(cid, extents))
    elif shape == "ellipsoid":
        hit, lam = _ray_ellipsoid(o, d, half_extents(cid, extents) * 1.1)
        axis = np.zeros(len(lam), int)
    else:
        hit, lam = _ray_ellipsoid(o, d, np.full(3, 0.5))
        axis = np.zeros(len(lam), int)
    p = o + lam[:, None] * d
    p[~hit] = 0
    depth = np.where(hit, lam, 0.0)       # camera z = lam since rays have z = 1
    return (p.reshape(n, n, 3).astype(np.float32), hit.reshape(n, n), depth.reshape(n, n).astype(np.float32),
            axis.reshape(n, n))


def make_sample(key, frame, index, cid, s, R, t, dataset="real275", split="test", occlude=False, extents=None):
    """One :class:`Sample` (SampleMeta, exact maps, RGB of the box in its class colour); ``extents`` : the box's
    extents (default: the class's EXTENTS)."""
    h = half_extents(cid, extents)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h
    uv = cv.project(cv.to_camera(corners, s, R, t), K)
    x1, y1 = np.floor(uv.min(0)).astype(int)
    x2, y2 = np.ceil(uv.max(0)).astype(int)
    crop = crop_box((x1, y1, x2, y2), PAD)              # the renderer's crop box and crop cameras
    box = list(crop.xyxy)
    K_map, K_rgb = crop.K(K, MAP_SIZE), crop.K(K, RGB_SIZE)
    ch = {}
    masks = {}
    for m, shape in (("nocs", "box"), ("ivfc", "ellipsoid"), ("ball", "ball")):
        p, mask, depth, _ = _cast(K_map, MAP_SIZE, s, R, t, shape, cid, extents)
        for c, name in enumerate(cv.COORD_CHANNELS[m]):
            ch[name] = p[..., c]
        masks[m] = mask
        if m == "nocs":
            ch[cv.DEPTH_CHANNEL] = depth
    vis = masks["nocs"].copy()
    if occlude:
        vis[:, : MAP_SIZE // 2] = False
    ch["mask.nocs"], ch["mask.ivfc"], ch["mask.ball"] = masks["nocs"], masks["ivfc"], masks["ball"]
    ch["mask.visible"] = vis
    # RGB: the box in its class colour, shaded by face, on a grey background
    _, hit, _, axis = _cast(K_rgb, RGB_SIZE, s, R, t, "box", cid, extents)
    shade = np.array([0.6, 1.0, 0.8])[axis]
    rgb = np.full((RGB_SIZE, RGB_SIZE, 3), 90, np.float64)
    rgb[hit] = np.asarray(COLORS[cid])[None] * shade[hit][:, None]
    meta = SampleMeta(key=key, dataset=dataset, split=split, frame=frame, index=index, instance_id=index + 1,
                      class_id=cid, category=cv.category_of(cid), model=f"box{cid}", R=R, t=t, s=s,
                      size=2 * h / np.linalg.norm(2 * h), K=K, bbox_xyxy=(int(x1), int(y1), int(x2), int(y2)),
                      crop=CropMeta(tuple(box), MAP_SIZE, RGB_SIZE, K_map, K_rgb), handle_visible=True,
                      visib_fract=float(vis.sum() / max(1, masks["nocs"].sum())), has_nocs=True)
    return Sample(meta, ch, rgb.astype(np.uint8))


def random_pose(rng):
    R = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    t = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.6, 1.0)])
    return float(rng.uniform(0.15, 0.3)), R, t


def write_shards(out, n_samples, per_shard, seed=0, split="test", per_frame=2, size_jitter=0.0):
    """Write n_samples samples (class ids cycling 1..6, per_frame instances per frame) to shards of per_shard;
    size_jitter > 0 scales each box extent by U(1 - j, 1 + j) (sizes then vary within a class)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths, w = [], None
    for i in range(n_samples):
        if i % per_shard == 0:
            if w is not None:
                w.close()
            paths.append(out / cv.SHARD_PATTERN.format(dataset="real275", split=split, index=len(paths)))
            w = ShardWriter(paths[-1])
        frame, index = f"scene_1/{i // per_frame:04d}", i % per_frame
        key = cv.sample_key(frame, index)
        s, R, t = random_pose(rng)
        cid = i % 6 + 1
        ext = None
        if size_jitter:
            jitter = np.random.default_rng([seed, i]).uniform(1 - size_jitter, 1 + size_jitter, 3)
            ext = np.asarray(EXTENTS[cid]) * jitter
        smp = make_sample(key, frame, index, cid, s, R, t, split=split, occlude=i % 3 == 0, extents=ext)
        w.add(key, encode_sample(smp, half=False))
    w.close()
    return [str(p) for p in paths]
