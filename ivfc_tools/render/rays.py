"""The camera rays of one crop grid against one object pose, shared by every map of an instance.

Ray of pixel (u, v): X(λ) = λ d, d = K^-1 [u + .5, v + .5, 1] (d_z = 1, so λ is the metric depth Z). With the
pose X = s R p + t the ray meets the sphere |p| = ρ (NOCS units, around the object origin) where
|λ d - t|^2 = (ρ s)^2, i.e. dd λ^2 - 2 dt λ + tt - (ρ s)^2 = 0 with dd = |d|^2, dt = d·t, tt = |t|^2. The grids
dd and dt are outer sums of per-row and per-column terms (pixel_rays' formula), built once per instance in
float64; the Ball map and the ray casters' bounding-sphere culling both read them.
"""
from __future__ import annotations

import numpy as np


class PosedRays:
    """Rays of a (h, w) grid through K (3, 3; last row 0 0 1) against pose (s, R (3, 3), t (3,) m)."""

    def __init__(self, K: np.ndarray, width: int, height: int, s: float, R: np.ndarray, t: np.ndarray):
        K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.s = float(s)
        self.R = np.asarray(R, dtype=np.float64)
        self.t = np.asarray(t, dtype=np.float64).reshape(3)
        self.y = (np.arange(self.height) + 0.5 - K[1, 2]) / K[1, 1]  # (h,) d_y per row
        self.xu = (np.arange(self.width) + 0.5 - K[0, 2]) / K[0, 0]  # (w,) d_x per column (no skew)
        self.skew = K[0, 1] / K[0, 0]  # d_x = xu[col] - skew * y[row]  (conventions.pixel_rays)
        x = self.xu[None, :] - self.skew * self.y[:, None] if self.skew else self.xu[None, :]
        t0, t1, t2 = self.t
        self.dt = x * t0 + (self.y * t1 + t2)[:, None]  # (h, w) d·t
        self.dd = x * x + (self.y * self.y + 1.0)[:, None]  # (h, w) |d|^2
        self.dt2 = self.dt * self.dt
        self.tt = float(self.t @ self.t)

    def meets_sphere(self, rho: float) -> np.ndarray:
        """(h, w) bool: the ray meets the sphere |p| <= rho in front of the camera (centre at positive d·t)."""
        c = self.tt - (rho * self.s) ** 2
        return (self.dd * c <= self.dt2) & (self.dt > 0)

    def dirs(self, idx: np.ndarray) -> np.ndarray:
        """(n, 3) float64 camera directions d (z = 1) of the flat pixel indices idx (row-major)."""
        rows, cols = np.divmod(idx, self.width)
        d = np.empty((len(idx), 3))
        d[:, 1] = self.y[rows]
        d[:, 0] = self.xu[cols]
        if self.skew:
            d[:, 0] -= self.skew * d[:, 1]
        d[:, 2] = 1.0
        return d

    def sphere_coords(self, radius: float):
        """Amodal (coords (h, w, 3) float32 NOCS, mask (h, w) bool) of the sphere |p| = radius.

        Nearest root λ = (dt - sqrt(dt^2 - dd c)) / dd, c = tt - (radius s)^2, hit where real and λ > 0;
        p = R^T (λ d - t) / s.
        """
        h, w = self.height, self.width
        disc = self.dt2 - self.dd * (self.tt - (radius * self.s) ** 2)
        idx = np.flatnonzero(disc >= 0)
        lam = (self.dt.reshape(-1)[idx] - np.sqrt(disc.reshape(-1)[idx])) / self.dd.reshape(-1)[idx]
        front = lam > 0
        idx, lam = idx[front], lam[front]
        coords = np.zeros((h * w, 3), dtype=np.float32)
        mask = np.zeros(h * w, dtype=bool)
        mask[idx] = True
        coords[idx] = ((lam[:, None] * self.dirs(idx) - self.t) @ self.R) / self.s
        return coords.reshape(h, w, 3), mask.reshape(h, w)
