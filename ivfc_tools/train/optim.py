"""Optimizer and learning-rate schedule of GIVEPose training.

``Ranger`` is Ranger2020 (lessw2020's Ranger-Deep-Learning-Optimizer ``ranger2020.py``, the optimizer GDR-Net and
GIVEPose build in ``tools/solver_utils.py``): RAdam (Liu et al. 2020) + Lookahead (Zhang et al. 2019) + gradient
centralisation (Yong et al. 2020), all in one ``torch.optim.Optimizer`` whose per-parameter state (step, moments,
Lookahead slow weights) is in ``state_dict()``, so a checkpoint resumes it exactly.

Per parameter p with gradient g, step t = 1, 2, ...:
  GC        g <- g - mean(g over all dims but the first)            (only for p.dim() > 1: conv / linear weights)
  moments   m <- b1 m + (1 - b1) g ;  v <- b2 v + (1 - b2) g^2
  RAdam     rho_inf = 2 / (1 - b2) - 1 ;  rho_t = rho_inf - 2 t b2^t / (1 - b2^t)
            rho_t > 5:  u = m / (sqrt(v) + eps),  step = sqrt((1 - b2^t) (rho_t - 4)(rho_t - 2) rho_inf
                                                            / ((rho_inf - 4)(rho_inf - 2) rho_t)) / (1 - b1^t)
            else:       u = m,                    step = 1 / (1 - b1^t)           (momentum SGD while rho_t <= 5)
  decay     u <- u + weight_decay p                                  (Ranger2020's form; GIVEPose passes 0)
  update    p <- p - lr step u
  Lookahead every k steps: slow <- slow + alpha (p - slow);  p <- slow   (slow starts at p's initial value)
Defaults are Ranger2020's and GIVEPose's: betas (0.95, 0.999), eps 1e-5, k 6, alpha 0.5, weight decay 0.
"""
from __future__ import annotations

import math

import torch

__all__ = ["Ranger", "FlatCosine", "centralize"]

RHO_THRESHOLD = 5.0     # Ranger2020's N_sma_threshhold: below it the step is un-normalised momentum SGD


def centralize(grad: torch.Tensor) -> torch.Tensor:
    """Gradient centralisation: subtract the mean over every dim but the first (each output unit's mean);
    tensors of dim <= 1 (biases, norm scales) are returned unchanged."""
    if grad.dim() <= 1:
        return grad
    return grad - grad.mean(dim=tuple(range(1, grad.dim())), keepdim=True)


class Ranger(torch.optim.Optimizer):
    """RAdam + Lookahead + gradient centralisation (see the module docstring for the exact update)."""

    def __init__(self, params, lr: float = 1e-3, betas=(0.95, 0.999), eps: float = 1e-5, weight_decay: float = 0.0,
                 k: int = 6, alpha: float = 0.5, use_gc: bool = True):
        if lr <= 0 or eps <= 0 or not 0 <= alpha <= 1 or int(k) < 1:
            raise ValueError(f"Ranger: invalid lr={lr}, eps={eps}, alpha={alpha} or k={k}")
        defaults = dict(lr=lr, betas=tuple(betas), eps=eps, weight_decay=weight_decay, k=int(k), alpha=alpha,
                        use_gc=use_gc)
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            b1, b2 = group["betas"]
            rho_inf = 2.0 / (1.0 - b2) - 1.0
            for p in group["params"]:
                if p.grad is None:
                    continue
                if p.grad.is_sparse:
                    raise RuntimeError("Ranger does not support sparse gradients")
                dt = torch.float32 if p.dtype in (torch.float16, torch.bfloat16) else p.dtype   # fp32 state at least
                g = p.grad.to(dt)
                if group["use_gc"]:
                    g = centralize(g)
                st = self.state[p]
                if not st:
                    st["step"] = 0
                    st["exp_avg"] = torch.zeros_like(p, dtype=dt)
                    st["exp_avg_sq"] = torch.zeros_like(p, dtype=dt)
                    st["slow_buffer"] = p.detach().clone()
                st["step"] += 1
                t = st["step"]
                m, v = st["exp_avg"], st["exp_avg_sq"]
                m.mul_(b1).add_(g, alpha=1.0 - b1)
                v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                b2t = b2 ** t
                rho = rho_inf - 2.0 * t * b2t / (1.0 - b2t)
                if rho > RHO_THRESHOLD:
                    step = math.sqrt((1.0 - b2t) * (rho - 4.0) * (rho - 2.0) * rho_inf
                                     / ((rho_inf - 4.0) * (rho_inf - 2.0) * rho)) / (1.0 - b1 ** t)
                    u = m / (v.sqrt() + group["eps"])
                else:
                    step = 1.0 / (1.0 - b1 ** t)
                    u = m.clone()
                if group["weight_decay"]:
                    u.add_(p.to(dt), alpha=group["weight_decay"])
                p.add_(u.to(p.dtype), alpha=-step * group["lr"])
                if t % group["k"] == 0:
                    slow = st["slow_buffer"]
                    slow.add_(p - slow, alpha=group["alpha"])
                    p.copy_(slow)
        return loss


class FlatCosine:
    """LR factor at iteration i: linear warm-up from 0.001 over ``warmup`` its, flat, cosine to 0 from
    ``anneal_from`` x total (GDR-Net's 'flat_and_anneal', used by GIVEPose ``tools/solver_utils.py``)."""

    def __init__(self, total: int, warmup: int, anneal_from: float):
        self.total, self.warmup, self.anneal_from = int(total), int(warmup), float(anneal_from)

    def __call__(self, i: int) -> float:
        f = 1.0
        if i < self.warmup:
            a = i / self.warmup
            f = 0.001 * (1 - a) + a
        start = self.anneal_from * self.total
        if i >= start and self.total > start:
            f *= 0.5 * (1 + math.cos(math.pi * (i - start) / (self.total - start)))
        return f
