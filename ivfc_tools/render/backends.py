"""Interchangeable map backends behind one factory: ``make_backend('egl'|'osmesa'|'raycast', w, h)``.

Every backend has ``add_mesh(key, trimesh)``, ``has(key)``, ``resize(w, h)``, ``close()`` and
``object_coords(key, s, R, t, K, rays=None)`` -> (depth (h, w) float32 m, coords (h, w, 3) float32 NOCS,
mask (h, w) bool):
the amodal surface of one cached mesh at pose X = s R p + t through the (3, 3) camera K, pixel centres at +0.5
(``rays``: an optional rays.PosedRays of the same K, size and pose, which the raycast backend reuses).
"""
from __future__ import annotations

import numpy as np

BACKENDS = ("egl", "osmesa", "raycast")


class GLBackend:
    """Depth rendering (MSAA off) + back-projection through the inverse pose, via gl.renderer.Renderer."""

    def __init__(self, width: int, height: int, platform: str):
        from ..gl.context import choose_platform
        from ..gl.renderer import Renderer

        got = choose_platform(platform)
        if got != platform:
            raise RuntimeError(f"GL platform {got!r} already in use in this process; cannot switch to {platform!r}")
        self.name = platform
        self.r = Renderer(width, height, platform=platform)

    def has(self, key: str) -> bool:
        return self.r.has(key)

    def add_mesh(self, key: str, mesh) -> None:
        self.r.add_mesh(key, mesh)

    def resize(self, width: int, height: int) -> None:
        self.r.resize(width, height)

    def object_coords(self, key: str, s: float, R: np.ndarray, t: np.ndarray, K: np.ndarray, rays=None):
        """See the module doc; ``rays`` (a rays.PosedRays) is accepted for interface parity and unused."""
        from ..gl.renderer import Posed

        return self.r.object_coords(Posed(key, float(s), np.asarray(R), np.asarray(t)), K)

    def close(self) -> None:
        self.r.close()


def make_backend(name: str, width: int, height: int, threads: int = 1):
    """A backend of the given name rendering (height, width) grids; ValueError for an unknown name.

    threads: CPU threads of one ray cast (raycast; 0 = all cores); GL backends render in the driver's threads.
    """
    if name in ("egl", "osmesa"):
        return GLBackend(width, height, name)
    if name == "raycast":
        from .raycast import RaycastBackend

        return RaycastBackend(width, height, nthreads=threads)
    raise ValueError(f"unknown backend {name!r} (expected one of {', '.join(BACKENDS)})")
