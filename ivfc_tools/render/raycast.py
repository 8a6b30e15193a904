"""Exact float object coordinates by open3d ray casting (no GL): the ``raycast`` backend.

Rays are cast in the object's NOCS frame: a camera ray X(λ) = λ d (d = K^-1 [u+.5, v+.5, 1], d_z = 1)
becomes p(λ) = R^T (λ d - t) / s, so the hit parameter λ is the metric depth Z directly. The hit point is
rebuilt from the triangle's vertices and the hit's barycentrics (float64), not from λ.
"""
from __future__ import annotations

import numpy as np

from .. import conventions as cv


class RaycastBackend:
    """Per-mesh RaycastingScene cache; ``object_coords`` gives amodal (depth, coords, mask) of one object."""

    name = "raycast"

    def __init__(self, width: int, height: int):
        import open3d as o3d  # imported lazily: importing open3d costs ~1 s

        self._o3d = o3d
        self.width, self.height = int(width), int(height)
        self._scenes: dict[str, tuple[object, np.ndarray]] = {}

    def has(self, key: str) -> bool:
        return key in self._scenes

    def add_mesh(self, key: str, mesh) -> None:
        """Cache a trimesh (NOCS frame) under ``key``."""
        if key in self._scenes:
            return
        o3d = self._o3d
        v = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
        f = np.ascontiguousarray(mesh.faces, dtype=np.uint32)
        scene = o3d.t.geometry.RaycastingScene(nthreads=1)
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]  # (m, 3, 3)
        radius = float(np.linalg.norm(np.asarray(mesh.vertices, dtype=np.float64), axis=1).max())
        self._scenes[key] = (scene, tri, radius * (1.0 + 1e-4) + 1e-6)

    def resize(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)
        self._ray_cache = None

    def _rays(self, K: np.ndarray) -> np.ndarray:
        """(h*w, 3) float32 camera rays (z = 1) through pixel centres, reused while K is unchanged."""
        K = np.asarray(K, dtype=np.float64)
        c = getattr(self, "_ray_cache", None)
        if c is None or c[0].shape != K.shape or not np.array_equal(c[0], K):
            d = cv.pixel_rays(K, self.width, self.height).reshape(-1, 3).astype(np.float32)
            self._ray_cache = c = (K.copy(), d)
        return c[1]

    def object_coords(self, key: str, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray):
        """Amodal depth (h, w) float32 m, coords (h, w, 3) float32 NOCS, mask (h, w) bool of mesh ``key``."""
        scene, tri, radius = self._scenes[key]
        h, w = self.height, self.width
        d = self._rays(K)
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        # Only rays that meet the mesh's bounding sphere (centre t, radius r s in the camera) can hit it: cast
        # those (about a third of a crop grid), exactly the same hits as casting all.
        dt = d @ t.astype(np.float32)
        near = (d * d).sum(1) * (float(t @ t) - (radius * s) ** 2) <= dt * dt
        near &= dt > 0
        idx = np.flatnonzero(near)
        coords = np.zeros((h * w, 3), dtype=np.float32)
        depth = np.zeros(h * w, dtype=np.float32)
        mask = np.zeros(h * w, dtype=bool)
        if len(idx):
            rays = np.empty((len(idx), 6), dtype=np.float32)
            rays[:, :3] = -(R.T @ t) / s
            np.matmul(d[idx], (R / s).astype(np.float32), out=rays[:, 3:])  # row-wise R^T d / s
            ans = scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
            hit = np.isfinite(ans["t_hit"].numpy())
            sel = idx[hit]
            mask[sel] = True
            pid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
            uv = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
            T = tri[pid]
            p = (1.0 - uv[:, :1] - uv[:, 1:]) * T[:, 0] + uv[:, :1] * T[:, 1] + uv[:, 1:] * T[:, 2]
            coords[sel] = p
            depth[sel] = (p @ R.T * s + t)[:, 2]
        return depth.reshape(h, w), coords.reshape(h, w, 3), mask.reshape(h, w)

    def close(self) -> None:
        self._scenes.clear()
