"""Exact float object coordinates by open3d ray casting (no GL): the ``raycast`` backend.

Rays are cast in the object's NOCS frame: a camera ray X(λ) = λ d (d = K^-1 [u+.5, v+.5, 1], d_z = 1)
becomes p(λ) = R^T (λ d - t) / s, so the hit parameter λ is the metric depth Z directly. The hit point is
rebuilt from the triangle's vertices and the hit's barycentrics (float64), not from λ.
"""
from __future__ import annotations

import numpy as np

from .rays import PosedRays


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

    def object_coords(self, key: str, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                      rays: PosedRays | None = None):
        """Amodal depth (h, w) float32 m, coords (h, w, 3) float32 NOCS, mask (h, w) bool of mesh ``key``.

        ``rays``: the instance's PosedRays for (K, s, R, t) at this size, if already built (maps.py shares one
        between the maps of an instance).
        """
        scene, tri, radius = self._scenes[key]
        h, w = self.height, self.width
        if rays is None:
            rays = PosedRays(K, w, h, s, R, t)
        R, t, s = rays.R, rays.t, rays.s
        # Only rays that meet the mesh's bounding sphere (centre t, radius r s in the camera) can hit it: cast
        # those (about a third of a crop grid), exactly the same hits as casting all.
        idx = np.flatnonzero(rays.meets_sphere(radius))
        coords = np.zeros((h * w, 3), dtype=np.float32)
        depth = np.zeros(h * w, dtype=np.float32)
        mask = np.zeros(h * w, dtype=bool)
        if len(idx):
            # Each ray starts where it enters the bounding sphere (not at the camera, |p| ~ |t|/s away): open3d
            # intersects in float32, so a nearby origin keeps hits on their pixel's ray to ~1e-5 px.
            dt, dd = rays.dt.reshape(-1)[idx], rays.dd.reshape(-1)[idx]
            disc = np.maximum(dt * dt - dd * (rays.tt - (radius * s) ** 2), 0.0)
            lam0 = np.maximum((dt - np.sqrt(disc)) / dd, 0.0)[:, None]
            D = rays.dirs(idx) @ (R / s)  # row-wise R^T d / s
            cast = np.empty((len(idx), 6), dtype=np.float32)
            cast[:, :3] = lam0 * D - (R.T @ t) / s
            cast[:, 3:] = D
            ans = scene.cast_rays(self._o3d.core.Tensor.from_numpy(cast))
            hit = np.isfinite(ans["t_hit"].numpy())
            sel = idx[hit]
            mask[sel] = True
            pid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
            uv = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
            T = tri[pid]
            p = (1.0 - uv[:, :1] - uv[:, 1:]) * T[:, 0] + uv[:, :1] * T[:, 1] + uv[:, 1:] * T[:, 2]
            coords[sel] = p
            depth[sel] = s * (p @ R[2]) + t[2]
        return depth.reshape(h, w), coords.reshape(h, w, 3), mask.reshape(h, w)

    def close(self) -> None:
        self._scenes.clear()
