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
        d2 = (pred.pow(2).sum(-1, keepdim=True) + target.pow(2).sum(-1).unsqueeze(1)
              - 2 * torch.bmm(pred, target.transpose(1, 2)))
        i_pt = d2.argmin(2)  # (B, n) nearest target of each predicted point
        i_tp = d2.argmin(1)  # (B, m) nearest predicted point of each target point
    nn_t = torch.gather(target, 1, i_pt.unsqueeze(-1).expand(-1, -1, 3))
    nn_p = torch.gather(pred, 1, i_tp.unsqueeze(-1).expand(-1, -1, 3))
    return (pred - nn_t).pow(2).sum(-1).mean(1).mean() + (target - nn_p).pow(2).sum(-1).mean(1).mean()


def chamfer_mean_prior(clouds: np.ndarray, n_points: int = 1024, iters: int = 300, lr: float = 0.005,
                       seed: int = 0) -> np.ndarray:
    """Point set (n_points, 3) float64 minimizing the mean (non-squared) Chamfer distance to ``clouds``.

    clouds : (m, k, 3) NOCS point clouds of one category. Initialized by farthest-point sampling of the
    pooled clouds, then optimized with Adam on the full batch (deterministic on CPU).
    """
    import torch

    from ..meshio import farthest_point_sampling

    clouds = np.asarray(clouds, dtype=np.float64)
    pool = clouds.reshape(-1, 3)
    rng = np.random.default_rng(seed)
    if len(pool) > 8 * n_points:
        pool = pool[rng.choice(len(pool), 8 * n_points, replace=False)]
    init = farthest_point_sampling(pool, n_points, seed=seed)
    target = torch.as_tensor(clouds, dtype=torch.float32)
    x = torch.nn.Parameter(torch.as_tensor(init, dtype=torch.float32))
    opt = torch.optim.Adam([x], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for _ in range(iters):
        opt.zero_grad()
        d = torch.cdist(x.unsqueeze(0).expand(len(target), -1, -1), target)
        loss = 0.5 * (d.min(2).values.mean() + d.min(1).values.mean())
        loss.backward()
        opt.step()
        sched.step()
    return x.detach().double().numpy()
