"""The refit stage of RANSAC voting (:mod:`innovcnn.voting`): the affine inlier test of a hypothesis against
a pixel's unit vector, and the refinement of each best hypothesis over its inliers.

Pixels are centred at integer coordinates (x = column, y = row), as in :mod:`innovcnn.voting`. The refinement is
the least-squares point of the inlier lines, sum(I - v v^T) x = sum(I - v v^T) p, followed by Gauss-Newton steps
on the angular residuals of the inliers: the perpendicular least squares is biased towards the mask under
angular noise (by tens of pixels for a keypoint far outside the object at 5 degrees); the angular residual is
the maximum-likelihood cost and removes most of that bias.
"""

from __future__ import annotations

import torch

__all__ = ["refit_keypoints", "wedge_coef"]


def wedge_coef(px, py, vx, vy, usable, tan_t: float) -> torch.Tensor:
    """Affine inlier test: pixel p with unit vector v is an inlier of h iff u(h) > 0 and w(h) > 0.

    cos(v, h - p) > t  <=>  tan(acos t) * dot(v, h - p) > |cross(v, h - p)|, and u, w = tan * dot -/+ cross
    are affine in h: dot = hx vx + hy vy - p.v, cross = -hx vy + hy vx + (vy px - vx py), so
    u = hx c0 + hy c1 + c2 and w = hx c3 + hy c4 + c5 (h inside the wedge of half-angle acos t about v at p).
    Unusable pixels, whose v is 0 (as :mod:`innovcnn.voting` packs them), get u = w = -1.
    Args: px, py, vx, vy (..., P) px and unit components, usable (..., P) bool, all broadcastable.
    Returns: (6, ..., P).
    """
    d_c = -tan_t * (px * vx + py * vy)
    c_c = vy * px - vx * py
    off = torch.full_like(d_c, -1.0)
    c0, c1, c3, c4 = tan_t * vx + vy, tan_t * vy - vx, tan_t * vx - vy, tan_t * vy + vx
    return torch.stack(torch.broadcast_tensors(
        c0, c1, torch.where(usable, d_c - c_c, off), c3, c4, torch.where(usable, d_c + c_c, off)), 0)


def refit_keypoints(hyp, pts, vec, usable, tan_t, refine_iters, refine_tol, chunk_elems, early_exit=None):
    """Refine each best hypothesis over the refit pixels.

    First the least-squares point of the hypothesis' inlier lines, sum(I - v v^T) x = sum(I - v v^T) p; then
    up to ``refine_iters`` Gauss-Newton steps on the angular residuals of the inliers (inliers taken afresh
    at each step): e = tan(angle from v to x - p), with the Jacobian of the angle, (-dy, dx) / r^2 (tan and
    angle differ by < 1% inside the inlier cone); a keypoint stops once its step is below ``refine_tol`` px.
    The angular residual is the maximum-likelihood cost for angular noise and, unlike the perpendicular
    distance, is not biased towards the mask for keypoints far outside it.

    All (image, keypoint) rows are refined together, in blocks of rows that may span images, with no host
    synchronisation on a GPU (every block runs all ``refine_iters`` steps, a stopped row no longer moving); on
    the CPU a block stops as soon as none of its rows moves (the same result, sooner; ``early_exit`` forces
    either).

    hyp: (G, K, 2) centred px; pts: (G, 2, P); vec: (G, K, 2, P) unit; usable: (G, K, P).
    Returns (G, K, 2) centred px and (G, K) inlier counts of the last step. Where the inlier lines fix no
    point, the previous estimate (at first the hypothesis) is kept.
    """
    G, K, _, P = vec.shape
    R = G * K
    device = hyp.device
    early_exit = device.type == "cpu" if early_exit is None else bool(early_exit)
    hyp = hyp.reshape(R, 2)
    out = hyp.clone()
    n_inl = torch.zeros(R, dtype=torch.long, device=device)
    vec = vec.reshape(R, 2, P)
    usable = usable.reshape(R, P)
    img_of_row = torch.arange(R, device=device) // K
    r_blk = max(1, chunk_elems // (4 * P))
    for r0 in range(0, R, r_blk):
        rs = slice(r0, r0 + r_blk)
        p_rows = pts.index_select(0, img_of_row[rs])  # (k, 2, P): each row's image pixels
        out[rs], n_inl[rs] = _refit_rows(hyp[rs], n_inl[rs], p_rows[:, 0], p_rows[:, 1], vec[rs, 0], vec[rs, 1],
                                         usable[rs], tan_t, refine_iters, refine_tol, early_exit)
    return out.view(G, K, 2), n_inl.view(G, K)


def _refit_rows(x, cnt_out, px, py, vx, vy, usable, tan_t, refine_iters, refine_tol, early_exit):
    """:func:`refit_keypoints` of one block of k rows: x (k, 2) the hypotheses, cnt_out (k,) the counts kept where no
    step runs; px, py, vx, vy, usable (k, P) each row's pixels and vectors. Returns (k, 2) and (k,)."""
    k, P = vx.shape
    device = vx.device
    coef = wedge_coef(px, py, vx, vy, usable, tan_t)  # (6, k, P)
    # rows of sum(w n n^T) and sum(w n (n . p)), n = (-vy, vx) the normal: I - v v^T = n n^T
    nrm = torch.stack([-vy, vx, torch.addcmul(vx * py, vy, px, value=-1.0)], 1)  # (k, 3, P)
    lhs = torch.empty((k, 3, P), dtype=vx.dtype, device=device)
    live = torch.ones(k, dtype=torch.bool, device=device)
    for it in range(refine_iters + 1):
        hx, hy = x[:, 0:1], x[:, 1:2]
        u = torch.addcmul(coef[2], coef[0], hx).addcmul_(coef[1], hy)  # inlier iff u > 0 and w > 0
        w = torch.addcmul(coef[5], coef[3], hx).addcmul_(coef[4], hy)
        wgt = torch.minimum(u, w).gt_(0)  # 1.0 on inliers, 0.0 elsewhere
        cnt = wgt.sum(-1)
        if it == 0:  # perpendicular least squares
            torch.mul(nrm[:, :2], wgt[:, None], out=lhs[:, :2])
            m = torch.bmm(lhs[:, :2], nrm.transpose(1, 2))  # (k, 2, 3): [A | b]
            a11, a12, a22, b1, b2 = m[:, 0, 0], m[:, 0, 1], m[:, 1, 1], m[:, 0, 2], m[:, 1, 2]
        else:  # Gauss-Newton on the angular residuals
            a11, a12, a22, b1, b2 = _gauss_newton_system(x, u, w, wgt, px, py, lhs, tan_t)
        det = a11 * a22 - a12 * a12
        ok = (det > 1e-8 * (a11 + a22) ** 2) & (cnt >= 2)
        safe = torch.where(ok, det, torch.ones_like(det))
        x_new = torch.stack([(a22 * b1 - a12 * b2) / safe, (a11 * b2 - a12 * b1) / safe], -1)
        move = ok & torch.isfinite(x_new).all(-1) & live
        x_new = torch.where(move[:, None], x_new, x)
        cnt_out = torch.where(live, cnt.to(torch.long), cnt_out)
        if it:  # a keypoint stops once its step is below refine_tol
            live = live & ((x_new - x).abs().amax(-1) >= refine_tol)
        x = x_new
        if early_exit and not bool(live.any()):
            break
    return x, cnt_out


def _gauss_newton_system(x, u, w, wgt, px, py, lhs, tan_t):
    """One Gauss-Newton step's system on e = tan(angle from v to x - p) = cross / dot, de/dx ~ (-dy, dx) / r^2,
    as (a11, a12, a22, b1, b2) of H x_new = H x - g; overwrites u, wgt and lhs (the workspace)."""
    # u + w = 2 tan_t dot(v, x - p) > 0 on inliers, w - u = 2 cross(v, x - p)
    hx, hy = x[:, 0:1], x[:, 1:2]
    torch.div((w - u).mul_(tan_t), u.add_(w).clamp_min_(1e-30), out=lhs[:, 2])
    dx, dy = hx - px, hy - py
    q = wgt.div_(torch.addcmul(dx * dx, dy, dy).clamp_min_(1e-12))  # inlier / r^2
    torch.mul(dy, q, out=lhs[:, 0]).neg_()
    torch.mul(dx, q, out=lhs[:, 1])
    m = torch.bmm(lhs[:, :2], lhs.transpose(1, 2))  # (k, 2, 3): [J^T J | J^T e]
    a11, a12, a22 = m[:, 0, 0], m[:, 0, 1], m[:, 1, 1]
    # x_new = x - H^-1 g, written as H x_new = H x - g to share the least squares' solve
    b1 = a11 * x[:, 0] + a12 * x[:, 1] - m[:, 0, 2]
    b2 = a12 * x[:, 0] + a22 * x[:, 1] - m[:, 1, 2]
    return a11, a12, a22, b1, b2
