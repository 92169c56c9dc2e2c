"""Independent geometry for checking physics scenes from the written poses and the meshes alone (numpy, no
simulator, no spatial index): which points lie inside a closed mesh (the generalised winding number) and how deep
(the exact distance to the nearest triangle)."""
from __future__ import annotations

import numpy as np

__all__ = ["winding_number", "point_triangle_distance", "penetration_depth", "transform"]


def transform(vertices: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) points ``R @ v + t``."""
    return np.asarray(vertices, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)


def winding_number(points: np.ndarray, tris: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(P,) winding numbers of ``points`` (P, 3) w.r.t. the closed triangle soup ``tris`` (F, 3, 3): about 1
    inside, 0 outside (Jacobson et al. 2013: the sum of the signed solid angles / 4 pi)."""
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None, None, :]                      # (p, 1, 1, 3)
        a = tris[None] - p                                           # (p, F, 3, 3)
        n = np.linalg.norm(a, axis=-1)
        A, B, C = a[..., 0, :], a[..., 1, :], a[..., 2, :]
        la, lb, lc = n[..., 0], n[..., 1], n[..., 2]
        det = np.einsum("pfi,pfi->pf", A, np.cross(B, C))
        den = la * lb * lc + np.einsum("pfi,pfi->pf", A, B) * lc + np.einsum("pfi,pfi->pf", B, C) * la \
            + np.einsum("pfi,pfi->pf", C, A) * lb
        out[s:s + chunk] = 2 * np.arctan2(det, den).sum(1) / (4 * np.pi)
    return out


def point_triangle_distance(p: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the nearest of the triangles (F, 3, 3): the exact point-triangle distance
    (the projection inside the triangle, else the nearest point on its three edges)."""
    best = np.full(len(p), np.inf)
    A, B, C = tris[:, 0], tris[:, 1], tris[:, 2]
    nrm = np.cross(B - A, C - A)
    nn = np.linalg.norm(nrm, axis=1)
    ok = nn > 1e-12
    A, B, C, nrm, nn = A[ok], B[ok], C[ok], nrm[ok], nn[ok]
    u = nrm / nn[:, None]
    for i, x in enumerate(p):
        d_plane = np.einsum("fi,fi->f", x - A, u)
        q = x - d_plane[:, None] * u                                 # projection onto each triangle's plane
        inside = np.ones(len(A), bool)
        for P0, P1 in ((A, B), (B, C), (C, A)):
            inside &= np.einsum("fi,fi->f", np.cross(P1 - P0, q - P0), u) >= 0
        d = np.where(inside, np.abs(d_plane), np.inf)
        for P0, P1 in ((A, B), (B, C), (C, A)):                      # the nearest point on each edge
            e = P1 - P0
            s_ = np.clip(np.einsum("fi,fi->f", x - P0, e) / np.maximum(np.einsum("fi,fi->f", e, e), 1e-12), 0, 1)
            d = np.minimum(d, np.linalg.norm(x - (P0 + s_[:, None] * e), axis=1))
        best[i] = d.min()
    return best


def penetration_depth(verts_a, faces_a, pose_a, verts_b, pose_b, sample: int = 800) -> float:
    """How deep (mm, >= 0) vertices of mesh B at ``pose_b`` lie inside mesh A at ``pose_a`` (both closed);
    up to ``sample`` of B's vertices (evenly spaced in file order) near A's bounding sphere are tested."""
    centre = np.asarray(pose_a[1], np.float64)
    reach = np.linalg.norm(np.asarray(verts_a), axis=1).max()
    if np.linalg.norm(np.asarray(pose_b[1]) - centre) > reach + np.linalg.norm(np.asarray(verts_b), axis=1).max():
        return 0.0                                                   # bounding spheres apart
    tris = transform(verts_a, *pose_a)[np.asarray(faces_a)]
    pts = transform(verts_b, *pose_b)
    pts = pts[:: max(1, len(pts) // sample)]
    pts = pts[np.linalg.norm(pts - centre, axis=1) <= reach]
    if not len(pts):
        return 0.0
    inside = winding_number(pts, tris) > 0.5
    if not inside.any():
        return 0.0
    return float(point_triangle_distance(pts[inside], tris).max())
