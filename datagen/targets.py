"""Training targets computed from masks and 2D keypoints (never stored per image).

Convention (docs/design.md, "Vector-field targets"): pixel (x=col, y=row) centred at integer coordinates; for
pixel p inside the mask and keypoint k the target is (k - p) / ||k - p||, zero outside the mask; channels
[k0x, k0y, k1x, ...]. ``vector_field`` is an entry point users call (docs/design.md, "Python entry points"):
its name and arguments stay; innovcnn computes the same field in torch per batch (innovcnn.fields).
"""

from __future__ import annotations

import numpy as np

__all__ = ["vector_field"]


def vector_field(mask: np.ndarray, kpts_2d: np.ndarray) -> np.ndarray:
    """Unit vector field from mask pixels to keypoints.

    Args:
        mask: (H, W) bool (or 0/1), the visible mask.
        kpts_2d: (K, 2) float, keypoints in pixels (x, y); may lie outside the image.
    Returns:
        (2K, H, W) float32; zero outside the mask. A pixel exactly on a keypoint gets (0, 0).
    """
    mask = np.asarray(mask).astype(bool)
    kpts = np.asarray(kpts_2d, dtype=np.float64).reshape(-1, 2)
    H, W = mask.shape
    K = kpts.shape[0]
    out = np.zeros((K, 2, H, W), dtype=np.float32)
    ys, xs = np.nonzero(mask)
    if ys.size:
        d = kpts[:, None, :] - np.stack([xs, ys], axis=1)[None, :, :].astype(np.float64)  # (K, P, 2)
        n = np.linalg.norm(d, axis=2, keepdims=True)
        d = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
        out[:, 0, ys, xs] = d[:, :, 0]
        out[:, 1, ys, xs] = d[:, :, 1]
    return out.reshape(2 * K, H, W)
