"""Training losses of PVNet and the Innovation CNN (docs/design.md, "Vector-field targets"; paper,
"Training Loss").

All field losses are smooth-L1 (beta = 1 by default) summed over the mask pixels and channels. ``norm="image"``
(the default) divides by (C x mask pixels) per image and averages over the batch, an image with an empty mask
contributing 0 (and still counting in the batch mean); ``norm="batch"`` divides the batch's sum by C x the batch's
mask pixels, as clean-pvnet does (an image then weighs in proportion to its mask).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LOSS_NORMS", "innovation_loss", "masked_smooth_l1", "pvnet_loss"]

LOSS_NORMS = ("image", "batch")


def _mask_as_weights(mask: Tensor, like: Tensor, name: str) -> Tensor:
    """(B, H, W) or (B, 1, H, W) bool / 0-1 mask -> (B, 1, H, W) weights in ``like``'s dtype."""
    if mask.ndim == 4 and mask.shape[1] == 1:
        mask = mask[:, 0]
    if mask.ndim != 3 or mask.shape[0] != like.shape[0] or mask.shape[-2:] != like.shape[-2:]:
        raise ValueError(f"{name}: mask shape {tuple(mask.shape)} does not match (B, H, W) of {tuple(like.shape)}")
    return mask.to(like.dtype).unsqueeze(1)


def masked_smooth_l1(pred: Tensor, target: Tensor, mask: Tensor, beta: float = 1.0, norm: str = "image") -> Tensor:
    """Masked smooth-L1, normalised per image (or over the batch).

    Args:
        pred: (B, C, H, W).
        target: (B, C, H, W), treated as a constant (no gradient flows into it).
        mask: (B, H, W) or (B, 1, H, W) bool or 0/1 float (fractional values act as pixel weights).
        beta: smooth-L1 transition point (PyTorch's ``beta``); 0 gives L1.
        norm: ``image``: mean over b of sum_{c, i, j} m_bij * smoothL1(pred - target)_bcij / (C * sum_ij m_bij),
            where an image with sum m = 0 contributes 0; ``batch``: sum_{b, c, i, j} m_bij * smoothL1(...) /
            (C * sum_{b, i, j} m_bij), 0 when the whole batch's mask is empty.
    """
    if norm not in LOSS_NORMS:
        raise ValueError(f"masked_smooth_l1: norm must be one of {', '.join(LOSS_NORMS)}, got {norm!r}")
    if pred.shape != target.shape or pred.ndim != 4:
        raise ValueError(f"masked_smooth_l1: pred {tuple(pred.shape)} and target {tuple(target.shape)} must be "
                         "equal (B, C, H, W) shapes")
    w = _mask_as_weights(mask, pred, "masked_smooth_l1")
    per_px = F.smooth_l1_loss(pred, target.detach(), reduction="none", beta=beta)
    num = (per_px * w).sum(dim=(1, 2, 3))
    den = w.sum(dim=(1, 2, 3)) * pred.shape[1]
    if norm == "batch":
        num, den = num.sum(), den.sum()
        return torch.where(den > 0, num / den.clamp_min(torch.finfo(den.dtype).tiny), torch.zeros_like(num))
    per_image = torch.where(den > 0, num / den.clamp_min(torch.finfo(den.dtype).tiny), torch.zeros_like(num))
    return per_image.mean()


def pvnet_loss(out: dict[str, Tensor], mask: Tensor, vertex_gt: Tensor, beta: float = 1.0,
               norm: str = "image") -> tuple[Tensor, dict[str, Tensor]]:
    """PVNet's loss: cross-entropy on the segmentation plus masked smooth-L1 on the field.

    Args:
        out: :class:`innovcnn.nets.pvnet.PVNet` output, ``seg`` (B, S, H, W) logits and ``vertex`` (B, 2K, H, W).
        mask: (B, H, W) the visible mask (bool, or integer class labels when S > 2); the segmentation target and
            the field-loss mask (pixels with label > 0).
        vertex_gt: (B, 2K, H, W) target unit vector field (zero outside the mask).
        beta, norm: of the field's :func:`masked_smooth_l1`.
    Returns:
        (total, dict ``seg``, ``vertex``): total = seg + vertex; the dict values are the terms (with graph).
    """
    seg, vertex = out["seg"], out["vertex"]
    if mask.ndim == 4 and mask.shape[1] == 1:
        mask = mask[:, 0]
    if mask.ndim != 3 or mask.shape != (seg.shape[0],) + tuple(seg.shape[-2:]):
        raise ValueError(f"pvnet_loss: mask shape {tuple(mask.shape)} does not match seg logits {tuple(seg.shape)}")
    labels = mask.long()
    l_seg = F.cross_entropy(seg, labels)
    l_vertex = masked_smooth_l1(vertex, vertex_gt, labels > 0, beta=beta, norm=norm)
    return l_seg + l_vertex, {"seg": l_seg, "vertex": l_vertex}


def innovation_loss(innov_pred: Tensor, state_rec: Tensor | None, state: Tensor, state_gt: Tensor, mask: Tensor,
                    gamma: float = 10.0, beta: float = 1.0, norm: str = "image") -> tuple[Tensor, dict[str, Tensor]]:
    """The Innovation CNN's loss L = L_innov + gamma * L_state (paper, Eq. "loss").

    Args:
        innov_pred: (B, 2K, H, W) estimated gradient F(I, X(t)).
        state_rec: (B, 2K, H, W) the autoencoder's reconstruction of X(t), or None (no-autoencoder ablation:
            L_state = 0).
        state: (B, 2K, H, W) X(t), the masked state fed to the net; a constant here (detached).
        state_gt: (B, 2K, H, W) X_true, the ground-truth field.
        mask: (B, H, W) the mask S the losses sum over (the ground-truth mask in training).
        gamma: weight of L_state.
        beta, norm: of both terms' :func:`masked_smooth_l1`.
    Returns:
        (total, dict ``l_innov``, ``l_state``): L_innov = masked_smooth_l1(innov_pred, X(t) - X_true, S),
        L_state = masked_smooth_l1(state_rec, X(t), S); the dict values are the terms (with graph).
    """
    target = (state - state_gt).detach()
    l_innov = masked_smooth_l1(innov_pred, target, mask, beta=beta, norm=norm)
    if state_rec is None:
        l_state = innov_pred.new_zeros(())
    else:
        l_state = masked_smooth_l1(state_rec, state, mask, beta=beta, norm=norm)
    return l_innov + gamma * l_state, {"l_innov": l_innov, "l_state": l_state}
