"""Exact float object coordinates by open3d ray casting (no GL): the ``raycast`` backend.

Rays are cast in the object's NOCS frame: a camera ray X(λ) = λ d (d = K^-1 [u+.5, v+.5, 1], d_z = 1)
becomes p(λ) = R^T (λ d - t) / s, so the hit parameter λ is the metric depth Z directly. Each ray starts where
it enters the mesh's bounding sphere (λ0): open3d's float32 hit distance t then only spans the object, and the
hit is rebuilt in float64 on the exact pixel ray, λ = λ0 + t, p = p(λ): on the ray to float64 rounding, on the
surface to float32 rounding of t (~1e-7 NOCS units).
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
        radius = float(np.linalg.norm(v64, axis=1).max())
        self._scenes[key] = (scene, radius * (1.0 + 1e-4) + 1e-6)

    def resize(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)

    def object_coords(self, key: str, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                      rays: PosedRays | None = None):
        """Amodal depth (h, w) float32 m, coords (h, w, 3) float32 NOCS, mask (h, w) bool of mesh ``key``.

        ``rays``: the instance's PosedRays for (K, s, R, t) at this size, if already built (maps.py shares one
        between the maps of an instance).
        """
        scene, radius = self._scenes[key]
        h, w = self.height, self.width
        if rays is None:
            rays = PosedRays(K, w, h, s, R, t)
        # Only rays that meet the mesh's bounding sphere (centre t, radius r s in the camera) can hit it: cast
        # those (about a third of a crop grid), exactly the same hits as casting all.
        idx, lam0 = rays.sphere_entry(radius)
        coords = np.zeros((3, h * w), dtype=np.float32)  # component-major: returned as an (h, w, 3) view
        depth = np.zeros(h * w, dtype=np.float32)
        mask = np.zeros(h * w, dtype=bool)
        if len(idx):
            D, o = rays.obj_dirs, rays.obj_origin  # p(λ) = o + λ D, D = R^T d / s
            lam0 = np.maximum(lam0, 0.0)
            cast = np.empty((len(idx), 6), dtype=np.float32)  # origin p(λ0), direction D (t_hit in units of D)
            Ds = [D[k, idx] for k in range(3)]
            for k in range(3):
                cast[:, 3 + k] = Ds[k]
                cast[:, k] = lam0 * Ds[k] + o[k]
            t_hit = scene.cast_rays(self._o3d.core.Tensor.from_numpy(cast), nthreads=self.nthreads)["t_hit"].numpy()
            hit = np.isfinite(t_hit)
            sel = idx[hit]
            lam = lam0[hit] + t_hit[hit]  # float64 metric depth of the hit
            mask[sel] = True
            depth[sel] = lam
            for k in range(3):
                coords[k, sel] = Ds[k][hit] * lam + o[k]
        return depth.reshape(h, w), coords.reshape(3, h, w).transpose(1, 2, 0), mask.reshape(h, w)

    def close(self) -> None:
        self._scenes.clear()
