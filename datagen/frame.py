"""The data model every producer of images shares: a :class:`Frame` (one image, its camera, its depth) and its
annotated :class:`Instance` objects, in the units and frames of docs/design.md (Units and frames: mm, the BOP/OpenCV
camera frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Instance", "Frame"]


@dataclass
class Instance:
    """One annotated instance. Masks (H, W) bool; R_m2c (3, 3); t_m2c (3,) mm; kpts_2d (K, 2) px."""
    obj_id: int
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    mask: np.ndarray
    mask_visib: np.ndarray
    kpts_2d: np.ndarray
    bbox_obj: list                     # [x, y, w, h] of the whole projected object (may leave the image)


@dataclass
class Frame:
    """One image: rgb (H, W, 3) uint8 RGB, depth (H, W) float32 mm (0: none) or None, K (3, 3). An image with a
    world frame (a physics scene) has its camera pose ``R_w2c`` (3, 3), ``t_w2c`` (3,) mm (``X_c = R_w2c @ X_w +
    t_w2c``; the world has z up, the ground plane at z = 0) and its scene's record (``scene_physics.json``)."""
    rgb: np.ndarray
    K: np.ndarray
    instances: list = field(default_factory=list)
    depth: np.ndarray | None = None
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None
    scene_record: dict | None = None
