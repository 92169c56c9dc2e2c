"""Pinhole geometry shared by generation and evaluation: projection (as ``cv2.projectPoints``, no distortion),
the image box of a projected object and of a mask.

Pixel convention (docs/design.md, Pixel and camera conventions): pixel (col i, row j) is centred at integer
coordinates (i, j).
"""

from __future__ import annotations

import numpy as np

__all__ = ["project_points", "bbox_obj", "mask_bbox", "vertex_normals"]


def project_points(pts_3d: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection, no distortion (as ``cv2.projectPoints``): pts_3d (N, 3) mm in the model frame,
    R_m2c (3, 3), t_m2c (3,) mm, K (3, 3) -> (N, 2) pixels (float64)."""
    pc = np.asarray(pts_3d, np.float64) @ np.asarray(R_m2c, np.float64).T + np.asarray(t_m2c, np.float64).reshape(1, 3)
    uv = pc @ np.asarray(K, np.float64).T
    return uv[:, :2] / uv[:, 2:3]


def bbox_obj(hull_pts: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> list:
    """[x, y, w, h] of the whole projected object (integer pixel bounds, may leave the image); ``hull_pts``
    (M, 3) mm bound its silhouette (its convex hull's vertices)."""
    uv = project_points(hull_pts, R, t, K)
    x0, y0 = np.floor(uv.min(0) + 0.5).astype(int)
    x1, y1 = np.floor(uv.max(0) + 0.5).astype(int)
    return [int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)]


def mask_bbox(mask: np.ndarray) -> list:
    """[x, y, w, h] of the set pixels of ``mask`` (H, W) bool; [-1, -1, -1, -1] when none is set."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if cols.size == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(cols[0]), int(rows[0])
    return [x0, y0, int(cols[-1]) - x0 + 1, int(rows[-1]) - y0 + 1]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, weld: bool = False, default=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) float32: the sum of the adjacent faces' cross products, normalised;
    ``default`` where a vertex has none. With ``weld``, vertices at the same position (to 1e-6 mm) share one
    normal (no shading seams where a mesh is split at UV seams)."""
    vertices = np.asarray(vertices, np.float64)
    if weld:
        _, inverse = np.unique(np.round(vertices, 6), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
    else:
        inverse = np.arange(len(vertices))
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # length = 2 * area
    acc = np.zeros((inverse.max() + 1 if len(inverse) else 0, 3))
    for k in range(3):
        np.add.at(acc, inverse[faces[:, k]], fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    acc = np.where(norm > 0, acc / np.where(norm > 0, norm, 1.0), np.asarray(default, np.float64))
    return acc[inverse].astype(np.float32)
