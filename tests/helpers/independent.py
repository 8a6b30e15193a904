"""Reference answers computed without the renderer: trimesh's own ray casting (float64, its triangle intersector)
and GIVEPose's ``_coord.png`` decoding rule, for tests that must not compare a backend with itself."""
from __future__ import annotations

import numpy as np
import trimesh


def trimesh_coords(mesh: trimesh.Trimesh, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int,
                   height: int):
    """First hits of the pixel-centre rays of camera K (width x height) with ``mesh`` (NOCS frame) at pose
    X = s R p + t, by trimesh's ray intersector -> (coords (h, w, 3) float64 NOCS, mask (h, w) bool).

    Rays go from the camera centre through (u + 0.5, v + 0.5); only pixels inside the projected bounding sphere
    are cast (the others cannot hit)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
    K = np.asarray(K, np.float64)
    r = s * np.linalg.norm(mesh.vertices, axis=1).max()
    c = K @ t / t[2]
    pad = r / (t[2] - r) * max(K[0, 0], K[1, 1]) + 2
    u0, u1 = int(max(0, np.floor(c[0] - pad))), int(min(width, np.ceil(c[0] + pad)))
    v0, v1 = int(max(0, np.floor(c[1] - pad))), int(min(height, np.ceil(c[1] + pad)))
    us, vs = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
    pix = np.stack([us.ravel() + 0.5, vs.ravel() + 0.5, np.ones(us.size)], 1)
    d_cam = pix @ np.linalg.inv(K).T
    origin = np.broadcast_to(-R.T @ t / s, d_cam.shape)       # camera centre in the NOCS frame
    d_obj = d_cam @ R / s
    d_obj = d_obj / np.linalg.norm(d_obj, axis=1, keepdims=True)
    loc, ray_idx, _ = mesh.ray.intersects_location(origin, d_obj, multiple_hits=True)
    coords, mask = np.zeros((height, width, 3)), np.zeros((height, width), bool)
    if len(ray_idx):
        dist = np.einsum("ij,ij->i", loc - origin[ray_idx], d_obj[ray_idx])
        order = np.lexsort((dist, ray_idx))
        first = order[np.r_[True, ray_idx[order][1:] != ray_idx[order][:-1]]]
        rows = ray_idx[first]
        vv, uu = vs.ravel()[rows], us.ravel()[rows]
        coords[vv, uu], mask[vv, uu] = loc[first], True
    return coords, mask


def givepose_decode(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GIVEPose ``datasets/load_data_nocs.py``: ``cv2.imread`` gives B, G, R; ``[:, :, (2, 1, 0)]`` back to file
    order; ``/ 255``; z = 1 - z; ``- 0.5``. Background where the file's R channel is 0. -> (coords, fg)."""
    c = np.asarray(bgr)[:, :, (2, 1, 0)].astype(np.float32) / 255
    fg = c[..., 0] != 0
    c[:, :, 2] = 1 - c[:, :, 2]
    return c - 0.5, fg


def read_like_givepose(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``_coord.png`` / export PNG read as GIVEPose reads it (``cv2.imread``) -> (coords, fg, file R channel)."""
    import cv2

    bgr = cv2.imread(str(path))
    assert bgr is not None, path
    coords, fg = givepose_decode(bgr)
    return coords, fg, bgr[..., 2]


def assert_export_png_exact(path, mesh, s, R, t, K, width, height, post=None, scale=1.0):
    """The PNG at ``path`` decodes (GIVEPose's rule) to trimesh's first hits of ``mesh`` at pose (s, R, t):
    same silhouette up to edge pixels, every covered pixel within half an 8-bit step (one and a half where R was
    raised from 0 to 1, x = -0.5). ``post``: c -> c' applied to the decoded coordinates (a mug's s0 (c + T0)),
    ``scale`` its scale (the step size in the output frame)."""
    got, fg, red = read_like_givepose(path)
    if post is not None:
        got = post(got)
    want, mask = trimesh_coords(mesh, s, R, t, K, width, height)
    assert got.shape[:2] == (height, width)
    assert mask.sum() > 200 and (fg != mask).mean() < 1e-4, (path, mask.sum(), (fg != mask).sum())
    both = fg & mask
    forced = red[both] == 1
    err = np.abs(got[both] - want[both]).max(-1)
    assert err[~forced].max() <= scale * 0.5 / 255 + 1e-5, (path, err.max())
    assert err[forced].max(initial=0) <= scale * 1.5 / 255 + 1e-5, path
    return int(both.sum())
