"""Where a cut-out goes: the camera rotation that moves it (exact, see :mod:`datagen.fusion.compose`), its warped
mask in the output image, the paste order (far to near) and the visible fractions that order leaves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..scene.poses import camera_rotation_to_pixel
from .source import Cutout, SourceInstance

__all__ = ["Placement", "place_cutout", "warp_rgb", "paste_order", "visible_fractions"]


def _translate(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


@dataclass
class Placement:
    """One instance placed in the output image.

    R (3, 3): camera rotation; H (3, 3): homography source px -> output px; R_m2c, t_m2c (mm): the new pose;
    x0, y0: output pixel of ``mask[0, 0]``; mask (h, w) bool: the warped cut-out mask, clipped to the image;
    n_total: pixels of the unclipped warped mask; truncation: share of them outside the image.
    """
    src: SourceInstance
    annotated: bool
    R: np.ndarray
    H: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    x0: int
    y0: int
    mask: np.ndarray
    n_total: int
    truncation: float

    @property
    def z(self) -> float:
        return float(self.t_m2c[2])

    @property
    def n_in(self) -> int:
        return int(np.count_nonzero(self.mask))


def place_cutout(src: SourceInstance, cut: Cutout, K_out: np.ndarray, width: int, height: int,
                 uv_to: Sequence[float], inplane_rad: float, annotated: bool = True) -> Placement | None:
    """Move a cut-out so that its model origin projects at ``uv_to`` (px), turned by ``inplane_rad`` about
    the viewing ray there; warp its mask into the output ROI (see the module docstring).

    Args: src, cut: the source instance and its decoded crop; K_out (3, 3) px and width, height: the output
    camera; uv_to (2,) px; inplane_rad: radians; annotated: carried into the placement.
    Returns: a :class:`Placement`, or None when the move would bring part of the crop behind the camera or no
    pixel of it lands in the image."""
    K_out = np.asarray(K_out, np.float64)
    uv_from = (K_out @ src.t_m2c)[:2] / src.t_m2c[2]          # origin's ray, in output-camera pixels
    R = camera_rotation_to_pixel(K_out, uv_from, uv_to, inplane_rad)
    H = K_out @ R @ np.linalg.inv(src.K)
    bx0, by0, bx1, by1 = cut.box
    corners = np.array([[bx0 - 0.5, by0 - 0.5, 1.0], [bx1 + 0.5, by0 - 0.5, 1.0],
                        [bx1 + 0.5, by1 + 0.5, 1.0], [bx0 - 0.5, by1 + 0.5, 1.0]]) @ H.T
    if np.any(corners[:, 2] <= 1e-9):
        return None
    uv = corners[:, :2] / corners[:, 2:3]
    ux0, uy0 = np.floor(uv.min(0)).astype(int)
    ux1, uy1 = np.ceil(uv.max(0)).astype(int)
    # the unclipped ROI gives the truncation; it is as large as the object's image
    w, h = ux1 - ux0 + 1, uy1 - uy0 + 1
    if w <= 0 or h <= 0 or w * h > 64 * width * height:
        return None
    H_roi = _translate(-ux0, -uy0) @ H @ _translate(cut.x0, cut.y0)
    m = cv2.warpPerspective(cut.mask, H_roi, (int(w), int(h)), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0) >= 128
    n_total = int(np.count_nonzero(m))
    cx0, cy0 = max(ux0, 0), max(uy0, 0)
    cx1, cy1 = min(ux1 + 1, width), min(uy1 + 1, height)
    if n_total == 0 or cx1 <= cx0 or cy1 <= cy0:
        return None
    mask = np.ascontiguousarray(m[cy0 - uy0:cy1 - uy0, cx0 - ux0:cx1 - ux0])
    n_in = int(np.count_nonzero(mask))
    if n_in == 0:
        return None
    return Placement(src=src, annotated=annotated, R=R, H=H, R_m2c=R @ src.R_m2c, t_m2c=R @ src.t_m2c,
                     x0=int(cx0), y0=int(cy0), mask=mask, n_total=n_total, truncation=1.0 - n_in / n_total)


def warp_rgb(p: Placement, cut: Cutout, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """The cut-out image warped into the output rect [x0, x0 + w) x [y0, y0 + h): (h, w, 3) uint8, linear
    interpolation (the source crop has a margin around the mask, so edge pixels interpolate real source
    pixels, not a border)."""
    H_roi = _translate(-x0, -y0) @ p.H @ _translate(cut.x0, cut.y0)
    return cv2.warpPerspective(cut.rgb, H_roi, (int(w), int(h)), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def paste_order(placements: list) -> list:
    """Indices far to near (largest t_z first; ties: the lower index first)."""
    return sorted(range(len(placements)), key=lambda i: (-placements[i].z, i))


def _overlap(a: Placement, b: Placement):
    """Slices of a's and b's masks over the intersection of their ROIs, or None."""
    x0, y0 = max(a.x0, b.x0), max(a.y0, b.y0)
    x1 = min(a.x0 + a.mask.shape[1], b.x0 + b.mask.shape[1])
    y1 = min(a.y0 + a.mask.shape[0], b.y0 + b.mask.shape[0])
    if x1 <= x0 or y1 <= y0:
        return None
    return ((slice(y0 - a.y0, y1 - a.y0), slice(x0 - a.x0, x1 - a.x0)),
            (slice(y0 - b.y0, y1 - b.y0), slice(x0 - b.x0, x1 - b.x0)))


def visible_fractions(placements: list) -> dict:
    """{index: visible pixels / full pixels} of the annotated placements (full = within the image)."""
    order = paste_order(placements)
    rank = {i: r for r, i in enumerate(order)}
    out = {}
    for i, p in enumerate(placements):
        if not p.annotated:
            continue
        vis = p.mask.copy()
        for j, q in enumerate(placements):
            if rank[j] > rank[i]:
                ov = _overlap(p, q)
                if ov is not None:
                    vis[ov[0]] &= ~q.mask[ov[1]]
        out[i] = int(np.count_nonzero(vis)) / p.n_in
    return out

