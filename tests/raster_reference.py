"""A small reference rasteriser for tests, independent of OpenGL and of datagen.render.

Pixel (col i, row j) is covered by a triangle when the point (i, j) (integer coordinates: the pixel centre in
the convention of cv2.projectPoints) lies inside the triangle projected with ``K @ (R X + t)``. Inside is
decided with edge functions; a centre exactly on an edge belongs to one of the two triangles sharing that
edge (tie rule below), so closed meshes have no cracks and no double coverage. Depth is camera z in mm,
interpolated perspective-correctly (1/z is affine in the image), the nearest triangle winning.

Vectorised numpy over the pixels of every triangle's bounding box; meant for meshes of a few thousand faces.
"""

from __future__ import annotations

import numpy as np


def project(vertices: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray):
    """Model points (V, 3) mm -> pixel coordinates (V, 2) float64 and camera z (V,) mm."""
    X = np.asarray(vertices, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)
    uvw = X @ np.asarray(K, np.float64).T
    return uvw[:, :2] / uvw[:, 2:3], X[:, 2]


def rasterize(vertices: np.ndarray, faces: np.ndarray, R, t, K, width: int, height: int):
    """Silhouette and depth of a mesh at pose (R, t) seen by camera K.

    vertices: (V, 3) mm, model frame; faces: (F, 3) int; R (3, 3), t (3,) mm model-to-camera; K (3, 3) px.
    Returns mask (H, W) bool and depth (H, W) float64 mm (0 outside the mask). Both faces of every triangle
    are drawn (no culling). All vertices must lie in front of the camera (z > 0).
    """
    uv, z = project(vertices, R, t, K)
    if np.any(z <= 0):
        raise ValueError("rasterize: every vertex must have z > 0 in the camera frame")
    faces = np.asarray(faces, np.int64)
    p = uv[faces]                        # (F, 3, 2)
    zf = z[faces]                        # (F, 3)
    # orient every triangle counter-clockwise in (x, y) so that inside means all edge functions > 0
    area = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
            - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    keep = area != 0
    p, zf, area = p[keep], zf[keep], area[keep]
    flip = area < 0
    p[flip] = p[flip][:, [0, 2, 1]]
    zf[flip] = zf[flip][:, [0, 2, 1]]
    area = np.abs(area)

    x0 = np.clip(np.ceil(p[:, :, 0].min(1)), 0, width - 1).astype(np.int64)
    x1 = np.clip(np.floor(p[:, :, 0].max(1)), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(p[:, :, 1].min(1)), 0, height - 1).astype(np.int64)
    y1 = np.clip(np.floor(p[:, :, 1].max(1)), 0, height - 1).astype(np.int64)
    nx = np.maximum(x1 - x0 + 1, 0)
    ny = np.maximum(y1 - y0 + 1, 0)
    # empty boxes (outside the image or between pixel centres)
    nx[(p[:, :, 0].max(1) < 0) | (p[:, :, 0].min(1) > width - 1)] = 0
    ny[(p[:, :, 1].max(1) < 0) | (p[:, :, 1].min(1) > height - 1)] = 0
    count = nx * ny
    tri = np.repeat(np.arange(len(p)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    px = (x0[tri] + local % nx[tri]).astype(np.float64)
    py = (y0[tri] + local // nx[tri]).astype(np.float64)

    inside = np.ones(len(tri), bool)
    bary = []
    for k in range(3):
        a, b = p[tri, k], p[tri, (k + 1) % 3]      # edge a -> b, opposite vertex (k + 2) % 3
        dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        e = dx * (py - a[:, 1]) - dy * (px - a[:, 0])
        # tie rule: a centre on an edge counts for the triangle where the (oriented) edge has dy > 0, or
        # dy == 0 and dx < 0; the neighbour across the edge sees it reversed, so exactly one of them takes it
        owns = (dy > 0) | ((dy == 0) & (dx < 0))
        inside &= (e > 0) | ((e == 0) & owns)
        bary.append(e)
    tri, px, py = tri[inside], px[inside].astype(np.int64), py[inside].astype(np.int64)
    # barycentric weight of vertex (k + 2) % 3 is e_k / area
    lam = np.stack([bary[1][inside], bary[2][inside], bary[0][inside]], axis=1) / area[tri, None]
    zpix = 1.0 / np.sum(lam / zf[tri], axis=1)

    flat = py * width + px
    order = np.lexsort((zpix, flat))               # by pixel, then nearest first
    flat, zpix = flat[order], zpix[order]
    first = np.ones(len(flat), bool)
    first[1:] = flat[1:] != flat[:-1]
    depth = np.zeros(height * width)
    depth[flat[first]] = zpix[first]
    mask = np.zeros(height * width, bool)
    mask[flat[first]] = True
    return mask.reshape(height, width), depth.reshape(height, width)
