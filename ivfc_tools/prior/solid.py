"""A closed solid from a sparse prior point set: morphological closing on a voxel grid.

points : (n, 3) float, NOCS frame; all lengths in NOCS units. With d(x) the distance to the nearest point,
the solid is the closing of the points by a ball of radius ``r`` followed by an extra erosion that leaves a
skin of ``delta``::

    C      = exterior-connected part of {x : d(x) >= r}        (space a ball of radius r can reach)
    solid  = {x : dist(x, C) > r - delta}

So gaps narrower than ~2r between samples close, a zero-thickness sheet (laptop screen, bowl wall) becomes a
slab ~2*delta thick, a closed surface becomes a solid whose boundary is ~delta outside the points, and
cavities a ball of radius r cannot reach (a bottle's inside) are filled. The field
``f = (r - delta) - dist(x, C)`` (< 0 inside, ~1-Lipschitz) is sampled on a grid of spacing ``h``: d exactly
in a band around the points, dist(x, C) by an exact Euclidean distance transform to the nearest voxel of C
with a first-order sub-voxel correction. Everything is deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass
class SolidField:
    """f (nx, ny, nz) float64 on the grid ``lo + h * index``; f < 0 inside the solid."""

    f: np.ndarray
    lo: np.ndarray
    h: float
    r: float
    delta: float

    def sample(self, q: np.ndarray, array: np.ndarray | None = None) -> np.ndarray:
        """Trilinear value of ``array`` (default f) at points q (m, 3)."""
        a = self.f if array is None else array
        return ndimage.map_coordinates(a, ((np.asarray(q) - self.lo) / self.h).T, order=1, mode="nearest")


def denoise(points: np.ndarray, k: int = 10, iterations: int = 2) -> np.ndarray:
    """Points (n, 3) moved onto the PCA plane of their k nearest neighbours (Gaussian-weighted), repeated."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    for _ in range(iterations):
        dist, idx = cKDTree(p).query(p, k)
        w = np.exp(-(dist / (dist[:, -1:] + 1e-12)) ** 2 * 2.0)
        w /= w.sum(1, keepdims=True)
        nb = p[idx]
        c = np.einsum("nk,nki->ni", w, nb)
        rel = nb - c[:, None]
        cov = np.einsum("nk,nki,nkj->nij", w, rel, rel)
        n = np.linalg.eigh(cov)[1][:, :, 0]
        p = p - np.einsum("ni,ni->n", p - c, n)[:, None] * n
    return p


def tangent_discs(points: np.ndarray, k: int = 12, k_radius: int = 4, scale: float = 0.75):
    """Local surface elements of a point set: (unit normals (n, 3) by PCA of k neighbours, radii (n,)).

    The radius is ``scale`` times the distance to the ``k_radius``-th neighbour (clipped to 0.5-2x its
    median), so the discs of a sheet overlap and leave no gaps for the closing to bridge.
    """
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(points).query(points, max(k, k_radius) + 1)
    nb = points[idx[:, 1:k + 1]] - points[:, None]
    cov = np.einsum("nki,nkj->nij", nb, nb)
    normals = np.linalg.eigh(cov)[1][:, :, 0]
    rad = dist[:, k_radius]
    med = float(np.median(rad))
    return normals, scale * np.clip(rad, 0.5 * med, 2.0 * med)


def disc_distance(points, normals, radii, lo: np.ndarray, shape, h: float, band: float) -> np.ndarray:
    """Exact distance (shape grid, spacing h from lo) to the union of discs (centre, normal, radius) within
    ``band`` of a centre; ``band`` beyond."""
    d = np.full(int(np.prod(shape)), band, dtype=np.float64)
    shape = np.asarray(shape)
    base = np.rint((points - lo) / h).astype(np.int64)
    k = int(np.ceil(band / h))
    ax = np.arange(-k, k + 1)
    offs = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    offs = offs[np.linalg.norm(offs, axis=1) * h <= band + h * np.sqrt(3)]
    # groups of points with distinct base voxels, so a fancy-indexed minimum never sees duplicate indices
    flat_base = np.ravel_multi_index(base.T, shape)
    order = np.argsort(flat_base, kind="stable")
    rank = np.zeros(len(points), dtype=np.int64)
    sb = flat_base[order]
    for i in range(1, len(sb)):
        if sb[i] == sb[i - 1]:
            rank[order[i]] = rank[order[i - 1]] + 1
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    for g in range(int(rank.max()) + 1):
        sel = rank == g
        b, nrm, rho = base[sel], normals[sel], radii[sel]
        fb = b @ strides
        rel = (b * h + lo) - points[sel]  # base voxel centre minus the disc centre
        reln = np.einsum("ij,ij->i", rel, nrm)
        rel2 = (rel ** 2).sum(1)
        offn = (offs * h) @ nrm.T  # (n_offs, m)
        offr = (offs * h) @ rel.T
        off2 = ((offs * h) ** 2).sum(1)
        for j in range(len(offs)):
            dz = reln + offn[j]
            rad2 = np.maximum(rel2 + 2 * offr[j] + off2[j] - dz ** 2, 0.0)
            dist = np.sqrt(dz ** 2 + np.maximum(np.sqrt(rad2) - rho, 0.0) ** 2)
            idx = fb + offs[j] @ strides
            d[idx] = np.minimum(d[idx], dist)
    return d.reshape(tuple(shape))


def closing_field(points: np.ndarray, r: float = 0.03, delta: float = 0.0045, h: float = 0.004,
                  smooth: int = 2, pad: float | None = None) -> SolidField:
    """Signed field of the closed solid of ``points`` (see the module docstring); ``smooth`` denoising passes.
    The grid spans the points' bounding box plus ``pad`` (default ``r + 4 h``, at least that) on every side."""
    p = denoise(points, iterations=smooth) if smooth else np.asarray(points, dtype=np.float64)
    pad = max(r + 4 * h, pad or 0.0)
    lo = p.min(0) - pad
    shape = tuple(int(n) for n in np.ceil((p.max(0) + pad - lo) / h).astype(int) + 1)
    band = r + 3 * h
    normals, radii = tangent_discs(p)
    d = disc_distance(p, normals, radii, lo, shape, h, band)
    far = d >= r
    labels, _ = ndimage.label(far)
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    border = np.unique(np.concatenate([x.ravel() for x in faces]))
    ext = np.isin(labels, border[border > 0])
    dist, idx = ndimage.distance_transform_edt(~ext, sampling=h, return_indices=True)
    # sub-voxel: the nearest C voxel v lies d(v) - r beyond C's boundary (|grad d| = 1 there)
    dv = d[idx[0], idx[1], idx[2]]
    dist_c = np.maximum(dist - (dv - r), 0.0)
    f = np.where(ext, (r - delta) + (d - r), (r - delta) - dist_c)
    return SolidField(f, lo, h, r, delta)
