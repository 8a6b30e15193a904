"""Chamfer distances and the network-free ``chamfer-mean`` prior (direct optimization).

All point sets are NOCS-frame (n, 3) float arrays; distances are in NOCS units.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

if TYPE_CHECKING:  # torch is imported where it is used (the [train] extra)
    import torch


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean Chamfer distance (not squared): 0.5 * (mean_a min_b |a-b| + mean_b min_a |a-b|)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    dab = cKDTree(b).query(a, 1)[0]
    dba = cKDTree(a).query(b, 1)[0]
    return float(0.5 * (dab.mean() + dba.mean()))


def mean_chamfer(prior: np.ndarray, clouds) -> float:
    """Mean over instances of :func:`chamfer_distance` (prior (n, 3), clouds: sequence of (m_i, 3))."""
    return float(np.mean([chamfer_distance(prior, c) for c in clouds]))


def chamfer_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SPD training loss: batch mean of mean squared NN distance both ways. pred (B, n, 3), target (B, m, 3)."""
    import torch

    with torch.no_grad():  # nearest neighbours only; the loss (and its gradient) is recomputed exactly below
        # two row-wise minima (a column-wise one over a (B, n, m) matrix is several times slower on CPU)
        i_pt = torch.cdist(pred, target).min(2).indices  # (B, n) nearest target of each predicted point
        i_tp = torch.cdist(target, pred).min(2).indices  # (B, m) nearest predicted point of each target point
    nn_t = torch.gather(target, 1, i_pt.unsqueeze(-1).expand(-1, -1, 3))
    nn_p = torch.gather(pred, 1, i_tp.unsqueeze(-1).expand(-1, -1, 3))
    return (pred - nn_t).pow(2).sum(-1).mean(1).mean() + (target - nn_p).pow(2).sum(-1).mean(1).mean()


def _unit(v: np.ndarray) -> np.ndarray:
    """Rows of v (..., 3) divided by their norm (0 where the norm is 0): the gradient of |v|."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def chamfer_mean_prior(clouds: np.ndarray, n_points: int = 1024, iters: int = 300, lr: float = 0.005,
                       seed: int = 0, batch: int = 16) -> np.ndarray:
    """Point set (n_points, 3) float64 minimizing the mean (non-squared) Chamfer distance to ``clouds``.

    clouds : (m, k, 3) NOCS point clouds of one category. Initialized by farthest-point sampling of the
    pooled clouds, then ``iters`` Adam steps (betas 0.9, 0.999; cosine learning rate from ``lr``) on
    minibatches of ``batch`` shapes (each step the next ``batch`` of a seeded per-epoch shuffle; the full set
    when m <= batch): stochastic optimisation of the mean over all shapes, a step costing
    O(batch * (n_points + k) log k) whatever m is. Nearest neighbours come from k-d trees (one per shape,
    built once; one of the prior per step); the gradient of the distance sum is exact given them (unit
    vectors). Deterministic for a seed.
    """
    from ..meshio import farthest_point_sampling

    clouds = np.asarray(clouds, dtype=np.float64)
    m, k = clouds.shape[:2]
    pool = clouds.reshape(-1, 3)
    rng = np.random.default_rng(seed)
    if len(pool) > 8 * n_points:
        pool = pool[rng.choice(len(pool), 8 * n_points, replace=False)]
    x = farthest_point_sampling(pool, n_points, seed=seed).astype(np.float64)
    trees = [cKDTree(c) for c in clouds]
    m1 = np.zeros_like(x)
    m2 = np.zeros_like(x)
    b1, b2, eps = 0.9, 0.999, 1e-8
    order = np.zeros(0, dtype=np.int64)
    for t in range(iters):
        if m <= batch:
            ids = np.arange(m)
        else:
            if len(order) < batch:
                order = np.concatenate([order, rng.permutation(m)])
            ids, order = order[:batch], order[batch:]
        xtree = cKDTree(x)
        g = np.zeros_like(x)
        for i in ids:
            nn = clouds[i][trees[i].query(x, 1)[1]]  # nearest shape point of each prior point
            g += _unit(x - nn) / (len(ids) * n_points)
            j = xtree.query(clouds[i], 1)[1]  # nearest prior point of each shape point
            u = _unit(x[j] - clouds[i]) / (len(ids) * k)
            for a in range(3):
                g[:, a] += np.bincount(j, weights=u[:, a], minlength=n_points)
        g *= 0.5
        m1 = b1 * m1 + (1 - b1) * g
        m2 = b2 * m2 + (1 - b2) * g * g
        step = lr * 0.5 * (1 + np.cos(np.pi * t / iters))
        x = x - step * (m1 / (1 - b1 ** (t + 1))) / (np.sqrt(m2 / (1 - b2 ** (t + 1))) + eps)
    return x
