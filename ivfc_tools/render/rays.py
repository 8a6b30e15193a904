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
        self._obj_dirs: np.ndarray | None = None

    @property
    def obj_dirs(self) -> np.ndarray:
        """(3, h * w) float64 ray directions in the object's NOCS frame, R^T d / s, component-major (row-major
        pixels; cached). Separable: R^T d / s = (x R_0 + y R_1 + R_2) / s, R_i the rows of R, x = xu - skew y.
        """
        if self._obj_dirs is None:
            R = self.R / self.s
            row = (R[1] - self.skew * R[0])[:, None] * self.y[None, :] + R[2][:, None]  # (3, h)
            col = R[0][:, None] * self.xu[None, :]  # (3, w)
            self._obj_dirs = (row[:, :, None] + col[:, None, :]).reshape(3, -1)
        return self._obj_dirs

    @property
    def obj_origin(self) -> np.ndarray:
        """(3,) float64 the camera centre in the object's NOCS frame, -R^T t / s: p(λ) = obj_origin + λ obj_dirs."""
        return -(self.R.T @ self.t) / self.s

    def sphere_entry(self, rho: float) -> tuple[np.ndarray, np.ndarray]:
        """(idx (n,) flat pixel indices whose ray meets the sphere |p| = rho in front of the camera, λ (n,)
        float64 of the nearer root, where the ray enters it; negative only if the camera is inside)."""
        disc = self.dt2 - self.dd * (self.tt - (rho * self.s) ** 2)
        idx = np.flatnonzero((disc >= 0) & (self.dt > 0))
        lam = (self.dt.reshape(-1)[idx] - np.sqrt(disc.reshape(-1)[idx])) / self.dd.reshape(-1)[idx]
        return idx, lam

    def sphere_coords(self, radius: float):
        """Amodal (coords (h, w, 3) float32 NOCS, mask (h, w) bool) of the sphere |p| = radius.

        Nearest root λ = (dt - sqrt(dt^2 - dd c)) / dd, c = tt - (radius s)^2, hit where real and λ > 0;
        p = R^T (λ d - t) / s = obj_origin + λ obj_dirs.
        """
        h, w = self.height, self.width
        disc = self.dt2 - self.dd * (self.tt - (radius * self.s) ** 2)
        lam = (self.dt - np.sqrt(np.maximum(disc, 0.0))) / self.dd
        mask = (disc >= 0) & (lam > 0)
        D, o = self.obj_dirs.reshape(3, h, w), self.obj_origin
        coords = np.zeros((3, h, w), dtype=np.float32)  # component-major: returned as an (h, w, 3) view
        for k in range(3):  # dense over the grid: cheaper than gathering the hit pixels
            np.copyto(coords[k], lam * D[k] + o[k], casting="same_kind", where=mask)
        return coords.transpose(1, 2, 0), mask
