"""Vector fields in torch: the true field of keypoints for a batch (the numpy field of one sample is
:func:`datagen.targets.vector_field`, the entry point users call), normalisation of a predicted field.

Convention (docs/design.md, "Vector-field targets"): pixel p = (x = column, y = row) centred at integer
coordinates; for p inside the mask and keypoint k the target is (k - p) / ||k - p||, zero outside the mask and
on the keypoint itself; channels [k0x, k0y, k1x, ...]. Never stored per image: computed from the visible mask
and the 2D keypoints after augmentation.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["vector_field_torch", "normalize_field"]


def vector_field_torch(mask: Tensor, kpts_2d: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """Unit vectors from mask pixels to keypoints, for a batch (:func:`datagen.targets.vector_field` of each
    sample, in torch).

    Args:
        mask: (B, H, W) bool or 0/1.
        kpts_2d: (B, K, 2) pixels (x, y).
    Returns:
        (B, 2K, H, W) in ``dtype`` on the inputs' device; zero outside the mask and on a keypoint.
    """
    B, H, W = mask.shape
    K = kpts_2d.shape[1]
    ys = torch.arange(H, device=mask.device, dtype=dtype).view(1, 1, H, 1)
    xs = torch.arange(W, device=mask.device, dtype=dtype).view(1, 1, 1, W)
    dx = kpts_2d[..., 0].to(device=mask.device, dtype=dtype).view(B, K, 1, 1) - xs
    dy = kpts_2d[..., 1].to(device=mask.device, dtype=dtype).view(B, K, 1, 1) - ys
    n = torch.sqrt(dx * dx + dy * dy)
    inv = torch.where(n > 0, 1.0 / n.clamp_min(1e-12), torch.zeros_like(n))
    m = (mask > 0).to(dtype).view(B, 1, H, W)
    return torch.stack([dx * inv * m, dy * inv * m], dim=2).reshape(B, 2 * K, H, W)


def normalize_field(field: Tensor, eps: float = 1e-8) -> Tensor:
    """Scale each keypoint's 2-vector of a (B, 2K, H, W) field to unit length (zero stays zero)."""
    B, C, H, W = field.shape
    f = field.view(B, C // 2, 2, H, W)
    n = f.norm(dim=2, keepdim=True)
    return (f / n.clamp_min(eps) * (n > eps)).view(B, C, H, W)
