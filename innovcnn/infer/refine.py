"""Test-time refinement, the paper's Algorithm 1: X(t+1) = X(t) - alpha * F(I, X(t)).

X(0) is PVNet's field (unit vectors) inside PVNet's *predicted* mask; the state stays zero outside that mask.
Iterations stop, per image, when the mean norm of F over the mask falls below ``tol`` or after ``t_max``.
A callback sees every iteration (for SD and ADD(-S) against rho = alpha * t).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["refine", "RefineResult", "innovation_norm", "network_innovation"]


def innovation_norm(F: Tensor, mask: Tensor) -> Tensor:
    """Mean over mask pixels of the per-keypoint 2-vector norm of F. F (B, 2K, H, W), mask (B, H, W) -> (B,)."""
    B, C, H, W = F.shape
    n = F.view(B, C // 2, 2, H, W).norm(dim=2).mean(1)          # (B, H, W)
    m = (mask > 0).to(n.dtype)
    return (n * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1.0)


@dataclass
class RefineResult:
    X: Tensor                              # (B, 2K, H, W) final state
    iterations: Tensor                     # (B,) iterations run per image
    converged: Tensor                      # (B,) bool: stopped by the tolerance
    innov_norm: list = field(default_factory=list)   # per iteration, (B,) mean |F| over the mask


def network_innovation(net: torch.nn.Module, img: Tensor, precision=None) -> Callable[[Tensor], Tensor]:
    """F(X) = net(img, X)["innov"] for a fixed image batch, in fp32 (the net runs under ``precision``'s
    autocast, an :class:`innovcnn.nets.precision.Precision`, when given)."""
    def F(X: Tensor) -> Tensor:
        if precision is None:
            return net(img, X)["innov"].float()
        with precision.autocast():
            return net(img, precision.input(X))["innov"].float()
    return F


@torch.no_grad()
def refine(X0: Tensor, mask: Tensor, F: Callable[[Tensor], Tensor], alpha: float = 0.01, t_max: int = 120,
           tol: float = 1e-3, callback: Callable[[int, Tensor, Tensor], None] | None = None) -> RefineResult:
    """Iterate X <- X - alpha * F(X) inside ``mask``.

    Args:
        X0: (B, 2K, H, W) initial state (PVNet's field), any values outside the mask are zeroed.
        mask: (B, H, W) the mask the state lives in (PVNet's predicted mask at test time).
        F: the innovation, called on the current state (B, 2K, H, W) -> (B, 2K, H, W).
        alpha: step size (the paper: 0.01 at test time).
        t_max: maximum iterations.
        tol: an image stops when the mean |F| over its mask is below this (its state is then frozen).
        callback: called as callback(t, X(t), active) for t = 0 (before any update) and after every update.
    """
    m = (mask > 0).to(X0.dtype).unsqueeze(1)
    X = X0 * m
    B = X.shape[0]
    active = torch.ones(B, dtype=torch.bool, device=X.device)
    iters = torch.zeros(B, dtype=torch.long, device=X.device)
    converged = torch.zeros(B, dtype=torch.bool, device=X.device)
    norms = []
    if callback is not None:
        callback(0, X, active)
    for t in range(1, t_max + 1):
        if not bool(active.any()):
            break
        f = F(X)
        nrm = innovation_norm(f, mask)
        norms.append(nrm)
        stop = active & (nrm < tol)
        converged |= stop
        active &= ~stop
        if not bool(active.any()):
            break
        step = (alpha * f * m) * active.view(B, 1, 1, 1).to(X.dtype)
        X = X - step
        iters += active.long()
        if callback is not None:
            callback(t, X, active)
    return RefineResult(X=X, iterations=iters, converged=converged, innov_norm=norms)
