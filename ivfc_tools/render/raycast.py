"""Exact float object coordinates by open3d ray casting (no GL): the ``raycast`` backend.

Rays are cast in the object's NOCS frame: a camera ray X(λ) = λ d (d = K^-1 [u+.5, v+.5, 1], d_z = 1)
becomes p(λ) = R^T (λ d - t) / s, so the hit parameter λ is the metric depth Z directly. The hit point is
rebuilt from the triangle's vertices and the hit's barycentrics (float32, ~1e-7 NOCS), not from λ.
"""
from __future__ import annotations

import numpy as np

from .rays import PosedRays


def import_open3d():
    """The open3d module (importing it costs ~1 s; done lazily, once per process)."""
    import open3d

    return open3d


class RaycastBackend:
    """Per-mesh RaycastingScene cache; ``object_coords`` gives amodal (depth, coords, mask) of one object."""

    name = "raycast"

    def __init__(self, width: int, height: int, nthreads: int = 1):
        """nthreads: ray-casting threads (0 = open3d's automatic: all cores, which oversubscribes a machine
        whose cores already run one render worker each)."""
        self._o3d = import_open3d()
        self.nthreads = int(nthreads)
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
        v64 = np.asarray(mesh.vertices, dtype=np.float64)
        tri = v64[np.asarray(mesh.faces)]  # (m, 3, 3)
        # (3 [A, B - A, C - A], 3 [x, y, z], m) float32: a hit is A + u (B - A) + v (C - A) (~1e-7 NOCS rounding)
        edges = np.stack([tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]]).transpose(0, 2, 1)
        edges = np.ascontiguousarray(edges, dtype=np.float32)
        radius = float(np.linalg.norm(v64, axis=1).max())
        self._scenes[key] = (scene, edges, radius * (1.0 + 1e-4) + 1e-6)

    def resize(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)

    def object_coords(self, key: str, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                      rays: PosedRays | None = None):
        """Amodal depth (h, w) float32 m, coords (h, w, 3) float32 NOCS, mask (h, w) bool of mesh ``key``.

        ``rays``: the instance's PosedRays for (K, s, R, t) at this size, if already built (maps.py shares one
        between the maps of an instance).
        """
        scene, edges, radius = self._scenes[key]
        h, w = self.height, self.width
        if rays is None:
            rays = PosedRays(K, w, h, s, R, t)
        R, t, s = rays.R, rays.t, rays.s
        # Only rays that meet the mesh's bounding sphere (centre t, radius r s in the camera) can hit it: cast
        # those (about a third of a crop grid), exactly the same hits as casting all.
        idx, lam0 = rays.sphere_entry(radius)
        coords = np.zeros((3, h * w), dtype=np.float32)  # component-major: returned as an (h, w, 3) view
        depth = np.zeros(h * w, dtype=np.float32)
        mask = np.zeros(h * w, dtype=bool)
        if len(idx):
            # Each ray starts where it enters the bounding sphere (not at the camera, |p| ~ |t|/s away): open3d
            # intersects in float32, so a nearby origin keeps hits on their pixel's ray to ~1e-5 px.
            D, o = rays.obj_dirs, rays.obj_origin  # p(λ) = o + λ D, D = R^T d / s
            lam0 = np.maximum(lam0, 0.0)
            cast = np.empty((len(idx), 6), dtype=np.float32)
            for k in range(3):
                d = D[k, idx]
                cast[:, 3 + k] = d
                cast[:, k] = lam0 * d + o[k]
            ans = scene.cast_rays(self._o3d.core.Tensor.from_numpy(cast), nthreads=self.nthreads)
            hit = np.isfinite(ans["t_hit"].numpy())
            sel = idx[hit]
            mask[sel] = True
            pid = ans["primitive_ids"].numpy()[hit].astype(np.intp)
            uv = ans["primitive_uvs"].numpy()[hit]
            u, v = uv[:, 0], uv[:, 1]
            z = np.full(len(sel), t[2])
            for k in range(3):
                p = edges[0, k, pid] + u * edges[1, k, pid] + v * edges[2, k, pid]
                coords[k, sel] = p
                z += (s * R[2, k]) * p
            depth[sel] = z
        return depth.reshape(h, w), coords.reshape(3, h, w).transpose(1, 2, 0), mask.reshape(h, w)

    def close(self) -> None:
        self._scenes.clear()
