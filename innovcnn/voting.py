"""RANSAC voting for 2D keypoints from a unit vector field (PVNet), in plain torch.

Convention (docs/design.md, "Vector-field targets"): pixel p = (x = column, y = row) centred at integer
coordinates; inside the mask the field holds the unit vector (k - p) / ||k - p|| towards keypoint k, channels
[k0x, k0y, k1x, k1y, ...]. Keypoints come back in the same pixel coordinates and may lie outside the image.

Algorithm, per (image, keypoint), batched over both:

1. a hypothesis is the intersection of the lines through two random mask pixels along their vectors;
2. a pixel p is an inlier of hypothesis h when cos(angle(v_p, h - p)) > ``inlier_thresh``;
3. ``num_hyp`` hypotheses a round, at most ``max_rounds`` rounds; a keypoint stops once
   1 - (1 - w^2)^n > ``confidence``, w its best inlier ratio and n the hypotheses drawn so far (clean-pvnet);
4. the best hypothesis is refined by least squares over its inliers among the refit pixels: the point x
   minimising the squared perpendicular distances to the inlier lines, sum(I - v v^T) x = sum(I - v v^T) p;
   then up to ``refine_iters`` Gauss-Newton steps on the angular residuals of the inliers. The
   perpendicular least squares is biased towards the mask under angular noise (by tens of pixels for a
   keypoint far outside the object at 5 degrees); the angular residual is the maximum-likelihood cost and
   removes most of that bias;
5. the covariance (PVNet's uncertainty) is the inlier-count-weighted covariance of all hypotheses drawn that
   reach ``cov_min_ratio`` times the best count, plus ``cov_floor`` * I so that it is positive definite.

Inliers are counted on a random subset of at most ``max_pixels`` mask pixels per image; the refit runs on all
mask pixels, or on a random superset of the counting pixels of at most ``refit_pixels``.
Device and dtype come from ``field`` (float64 stays float64, anything else computes in float32).
Work is cut into blocks of at most ``chunk_elems`` (rows x hypotheses x pixels) elements written into two
reused buffers: small blocks stay in cache and, on CPU, avoid paying page faults for fresh large tensors.
"""

from __future__ import annotations

import logging
import math

import torch

log = logging.getLogger(__name__)

__all__ = ["ransac_voting", "voting_failures"]

_MIN_SIN = 1e-6  # |sin| of the angle between two lines below which their intersection is no hypothesis
_MIN_NORM = 1e-8  # field vectors shorter than this carry no direction and never vote
_CHUNK_CPU = 1 << 19
_CHUNK_GPU = 1 << 24


def _check_inputs(mask: torch.Tensor, field: torch.Tensor) -> tuple[int, int]:
    if not isinstance(mask, torch.Tensor) or not isinstance(field, torch.Tensor):
        raise TypeError(f"mask and field must be torch tensors, got {type(mask).__name__} and {type(field).__name__}")
    if mask.dim() != 3:
        raise ValueError(f"mask must be (B, H, W), got shape {tuple(mask.shape)}")
    if field.dim() != 4 or field.shape[1] % 2 or field.shape[1] == 0:
        raise ValueError(f"field must be (B, 2K, H, W) with K >= 1, got shape {tuple(field.shape)}")
    if field.shape[0] != mask.shape[0] or field.shape[2:] != mask.shape[1:]:
        raise ValueError(f"field shape {tuple(field.shape)} does not match mask shape {tuple(mask.shape)}")
    if not field.is_floating_point():
        raise TypeError(f"field must be a floating-point tensor, got {field.dtype}")
    return mask.shape[0], field.shape[1] // 2


def _mask_pixels(mask: torch.Tensor, field: torch.Tensor):
    """Mask pixels and their field values, per image.

    Returns: linear pixel indices (row * W + col) of each image's mask pixels in row-major order (list of B
    (n_b,) int64), their field values (list of B (2K, n_b), as ``field``), and per image (B,) the pixel count
    and the number of non-finite field values inside the mask.
    """
    B = mask.shape[0]
    inside = mask.to(field.device)
    if inside.dtype != torch.bool:
        inside = inside != 0
    nz = inside.reshape(B, -1).nonzero()
    counts = torch.bincount(nz[:, 0], minlength=B)
    lins = list(nz[:, 1].split(counts.tolist()))
    flat = field.reshape(B, field.shape[1], -1)
    vals = [flat[b].index_select(1, lins[b]) for b in range(B)]
    bad = torch.zeros(B, dtype=torch.long, device=field.device)
    if B:  # a finite sum means finite values (one pass); count exactly only where it is not
        for b in (~torch.isfinite(torch.stack([v.sum() for v in vals]))).nonzero().flatten().tolist():
            bad[b] = (~torch.isfinite(vals[b])).sum()
    return lins, vals, counts, bad


def _reasons(counts: torch.Tensor, bad: torch.Tensor, min_pixels: int) -> list[str | None]:
    reasons: list[str | None] = []
    for n, nb in zip(counts.tolist(), bad.tolist()):
        if n == 0:
            reasons.append("empty mask")
        elif n < min_pixels:
            reasons.append(f"mask has {n} pixel(s), fewer than {min_pixels}")
        elif nb:
            reasons.append(f"field has {nb} non-finite value(s) inside the mask")
        else:
            reasons.append(None)
    return reasons


def voting_failures(mask: torch.Tensor, field: torch.Tensor, min_pixels: int = 2) -> list[str | None]:
    """Why voting cannot run on each image of a batch.

    Args:
        mask: (B, H, W) bool or 0/1, nonzero inside the object.
        field: (B, 2K, H, W) float, the vector field.
        min_pixels: the fewest mask pixels voting accepts (at least 2).
    Returns:
        B entries: None where voting runs, else a one-line reason (that image's keypoints come back NaN).
    """
    _check_inputs(mask, field)
    *_, counts, bad = _mask_pixels(mask, field)
    return _reasons(counts, bad, min_pixels)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _wedge_coef(px, py, vx, vy, usable, tan_t: float) -> torch.Tensor:
    """Affine inlier test: pixel p with unit vector v is an inlier of h iff u(h) > 0 and w(h) > 0.

    cos(v, h - p) > t  <=>  tan(acos t) * dot(v, h - p) > |cross(v, h - p)|, and u, w = tan * dot -/+ cross
    are affine in h: dot = hx vx + hy vy - p.v, cross = -hx vy + hy vx + (vy px - vx py), so
    u = hx c0 + hy c1 + c2 and w = hx c3 + hy c4 + c5 (h inside the wedge of half-angle acos t about v at p).
    Unusable pixels get u = w = -1.
    Args: px, py, vx, vy (..., P) px and unit components, usable (..., P) bool, all broadcastable.
    Returns: (6, ..., P).
    """
    d_c = -tan_t * (px * vx + py * vy)
    c_c = vy * px - vx * py
    off = torch.full_like(d_c, -1.0)
    c0, c1, c3, c4 = tan_t * vx + vy, tan_t * vy - vx, tan_t * vx - vy, tan_t * vy + vx
    return torch.stack(torch.broadcast_tensors(
        c0, c1, torch.where(usable, d_c - c_c, off), c3, c4, torch.where(usable, d_c + c_c, off)), 0)


def ransac_voting(
    mask: torch.Tensor,
    field: torch.Tensor,
    *,
    num_hyp: int = 128,
    inlier_thresh: float = 0.99,
    max_rounds: int = 20,
    confidence: float = 0.99,
    max_pixels: int = 3000,
    refit_pixels: int | None = None,
    min_pixels: int = 2,
    cov_min_ratio: float = 0.5,
    cov_floor: float = 1e-2,
    refine_iters: int = 5,
    refine_tol: float = 1e-2,
    chunk_elems: int | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
    hyp_pairs: torch.Tensor | None = None,
    return_info: bool = False,
):
    """Keypoints and their covariances by RANSAC voting.

    Args:
        mask: (B, H, W) bool or 0/1, nonzero inside the object (the predicted mask at test time).
        field: (B, 2K, H, W) float, vectors towards the keypoints (need not be unit length).
        num_hyp: hypotheses per round and keypoint.
        inlier_thresh: cosine above which a pixel's vector agrees with a hypothesis.
        max_rounds: most rounds per keypoint.
        confidence: RANSAC stop, 1 - (1 - w^2)^n > confidence.
        max_pixels: most mask pixels per image used to count inliers (a random subset).
        refit_pixels: most mask pixels per image for the refit, a random superset of the counting pixels;
            None (default): all. A cap trades accuracy for time on large masks (at 480x640 with iid noise,
            12000 of 46000 pixels doubles the mean error, to ~0.15 px, and halves the time).
        min_pixels: fewest mask pixels for an image to vote (at least 2).
        cov_min_ratio: hypotheses with at least this fraction of the best inlier count shape the covariance.
        cov_floor: px^2 added to the covariance diagonal.
        refine_iters: most Gauss-Newton steps on angular residuals after the least-squares refit (0: none).
        refine_tol: px; a keypoint's Gauss-Newton steps stop once it moves less than this.
        chunk_elems: most elements in one (rows, hypotheses, pixels) block; default 2^19 on CPU, 2^24 on GPU.
        generator: torch.Generator on the field's device; else ``seed``; else torch's global generator.
        seed: seed of a fresh generator when ``generator`` is None.
        hyp_pairs: optional (B, K, N, 2) int, explicit hypotheses as pairs of indices into each image's mask
            pixels in row-major order (``torch.nonzero`` order); then one round of these N hypotheses runs,
            counting on all pixels, with no random draws.
        return_info: also return a dict: ``inliers`` (B, K) int64 inliers among the refit pixels in the last
            refinement step, ``best_count`` (B, K) int64 inliers of the best hypothesis among the counting
            pixels, ``rounds`` (B, K) int64 rounds run, ``reasons`` (B entries, as :func:`voting_failures`).
    Returns:
        kpts: (B, K, 2) pixels (x, y); NaN for an image that cannot vote (see :func:`voting_failures`) and
            for a keypoint whose hypotheses no pixel agrees with.
        cov: (B, K, 2, 2) px^2, symmetric positive definite; NaN where kpts is NaN.
    """
    B, K = _check_inputs(mask, field)
    if min_pixels < 2:
        raise ValueError(f"min_pixels must be at least 2, got {min_pixels}")
    if num_hyp < 1 or max_rounds < 1 or max_pixels < 2 or (refit_pixels is not None and refit_pixels < 2):
        raise ValueError(f"need num_hyp >= 1, max_rounds >= 1, max_pixels >= 2, refit_pixels >= 2 or None; "
                         f"got {num_hyp}, {max_rounds}, {max_pixels}, {refit_pixels}")
    if not 0.0 < inlier_thresh < 1.0:
        raise ValueError(f"inlier_thresh must lie in (0, 1), got {inlier_thresh}")
    device = field.device
    dtype = torch.float64 if field.dtype == torch.float64 else torch.float32
    if chunk_elems is None:
        chunk_elems = _CHUNK_CPU if device.type == "cpu" else _CHUNK_GPU
    if hyp_pairs is not None:
        if hyp_pairs.dim() != 4 or hyp_pairs.shape[:2] != (B, K) or hyp_pairs.shape[3] != 2:
            raise ValueError(f"hyp_pairs must be (B={B}, K={K}, N, 2), got shape {tuple(hyp_pairs.shape)}")
    elif generator is None and seed is not None:
        generator = torch.Generator(device=device).manual_seed(int(seed))

    lins, vals, counts, bad = _mask_pixels(mask, field)
    ok = (counts >= min_pixels) & (bad == 0)
    good = ok.nonzero().squeeze(1)
    kpts = torch.full((B, K, 2), float("nan"), dtype=dtype, device=device)
    cov = torch.full((B, K, 2, 2), float("nan"), dtype=dtype, device=device)
    info = {name: torch.zeros((B, K), dtype=torch.long, device=device) for name in ("inliers", "best_count", "rounds")}
    if good.numel() < B:
        log.debug("voting skips %d of %d image(s); voting_failures() gives the reasons", B - good.numel(), B)
    if good.numel():
        g_list = good.tolist()
        pairs = None if hyp_pairs is None else hyp_pairs.to(device=device, dtype=torch.long)[good]
        out = _vote(
            [lins[b] for b in g_list], [vals[b].to(dtype) for b in g_list], mask.shape[2], K, pairs,
            num_hyp=num_hyp, thresh=inlier_thresh, max_rounds=max_rounds, confidence=confidence,
            max_pixels=max_pixels, refit_pixels=refit_pixels, cov_min_ratio=cov_min_ratio, cov_floor=cov_floor,
            refine_iters=refine_iters, refine_tol=refine_tol, chunk_elems=chunk_elems, generator=generator,
        )
        kpts[good], cov[good] = out[0], out[1]
        for name, value in zip(("inliers", "best_count", "rounds"), out[2:]):
            info[name][good] = value
    if not return_info:
        return kpts, cov
    return kpts, cov, {**info, "reasons": _reasons(counts, bad, min_pixels)}


def _vote(lins, vals, W, K, pairs, *, num_hyp, thresh, max_rounds, confidence, max_pixels, refit_pixels,
          cov_min_ratio, cov_floor, refine_iters, refine_tol, chunk_elems, generator):
    """Voting on G images that all have >= 2 mask pixels and a finite field there.

    lins: G (n_g,) linear pixel indices, row-major; vals: G (2K, n_g) field values; W: image width.
    Returns kpts (G, K, 2), cov (G, K, 2, 2), refit inliers, best counts and rounds (G, K).
    Layout inside: components first, pixels last ((G, 2, P) points, (G, K, 2, P) vectors).
    """
    G = len(lins)
    R = G * K
    tan_t = math.sqrt(1.0 - thresh * thresh) / thresh
    if pairs is None:  # with pairs: all pixels, in order
        _subsample(lins, vals, max_pixels, refit_pixels, generator)
    pts, vec, usable, centre, n = _pack(lins, vals, W, K)

    # Counting pixels: the first S slots (all pixels with pairs, else a random max_pixels).
    P = pts.shape[-1]
    S = P if pairs is not None else min(P, max_pixels)
    n_sub = torch.clamp_max(n, S)
    ps, vs, us = pts[..., :S], vec[..., :S], usable[..., :S]
    coef = _wedge_coef(ps[:, None, 0], ps[:, None, 1], vs[:, :, 0], vs[:, :, 1], us, tan_t).reshape(6, R, 1, S)
    best_cnt, best_h, rounds, pool_h, pool_c = _ransac(
        ps, vs.reshape(R, 2, S), coef, n_sub, n, K, pairs, num_hyp=num_hyp, max_rounds=max_rounds,
        confidence=confidence, chunk_elems=chunk_elems, generator=generator)

    kpt, n_inl = _refit(best_h.view(G, K, 2), pts, vec, usable, tan_t, refine_iters, refine_tol, chunk_elems)
    cov = _hypothesis_cov(pool_h, pool_c, best_cnt, R, cov_min_ratio, cov_floor).view(G, K, 2, 2)
    kpt = kpt + centre[:, None]
    lost = (best_cnt <= 0).view(G, K)
    kpt = torch.where(lost[..., None], torch.full_like(kpt, float("nan")), kpt)
    cov = torch.where(lost[..., None, None], torch.full_like(cov, float("nan")), cov)
    return kpt, cov, n_inl, best_cnt.clamp_min(0).view(G, K), rounds.view(G, K)


def _subsample(lins, vals, max_pixels, refit_pixels, generator) -> None:
    """In place: images with more than max_pixels mask pixels keep a random subset of refit_pixels of them
    (all of them where refit_pixels is None), in random order: the first max_pixels count inliers, all of them
    serve the refit."""
    device = vals[0].device
    for g in range(len(lins)):
        n_g = lins[g].numel()
        if n_g > max_pixels:
            keep = torch.randperm(n_g, generator=generator, device=device)
            if refit_pixels is not None:
                keep = keep[:max(refit_pixels, max_pixels)]
            lins[g], vals[g] = lins[g][keep], vals[g][:, keep]


def _pack(lins, vals, W, K):
    """Each image's pixels packed into P slots; padding slots have v = 0 and are never usable.

    Returns pts (G, 2, P) px centred on each image's pixel mean (for float32 precision; 0 in padding), vec
    (G, K, 2, P) unit vectors (0 where unusable), usable (G, K, P) bool, the centres (G, 2) px and the pixel
    counts n (G,).
    """
    G = len(lins)
    dtype, device = vals[0].dtype, vals[0].device
    n_list = [int(lin.numel()) for lin in lins]
    n = torch.tensor(n_list, device=device)
    P = max(n_list)
    pts = torch.zeros((G, 2, P), dtype=dtype, device=device)
    vec = torch.zeros((G, K, 2, P), dtype=dtype, device=device)
    for g, (lin, val) in enumerate(zip(lins, vals)):
        pts[g, 0, :n_list[g]] = lin % W
        pts[g, 1, :n_list[g]] = torch.div(lin, W, rounding_mode="floor")
        vec[g, :, :, :n_list[g]] = val.view(K, 2, -1)
    valid = torch.arange(P, device=device)[None] < n[:, None]  # (G, P)
    centre = pts.sum(-1) / n[:, None].to(dtype)  # (G, 2)
    pts = (pts - centre[..., None]) * valid[:, None]  # centred coordinates, for float32 precision
    norm = torch.hypot(vec[:, :, 0], vec[:, :, 1])  # (G, K, P)
    usable = norm > _MIN_NORM
    vec = vec * (usable / norm.clamp_min(_MIN_NORM))[:, :, None]
    return pts, vec, usable, centre, n


def _ransac(ps, vs, coef, n_sub, n, K, pairs, *, num_hyp, max_rounds, confidence, chunk_elems, generator):
    """The RANSAC rounds of R = G * K rows (image, keypoint) on the counting pixels.

    ps: (G, 2, S) centred px; vs: (R, 2, S) unit vectors; coef: (6, R, 1, S) (:func:`_wedge_coef`); n_sub:
    (G,) counting pixels of each image; n: (G,) all its pixels (named where ``pairs`` is out of range).
    Returns the best counts (R,) int64 (-1: no valid hypothesis), best hypotheses (R, 2), rounds run (R,),
    and every round's (rows, hypotheses) and counts (for :func:`_hypothesis_cov`).
    """
    R, _, S = vs.shape
    dtype, device = vs.dtype, vs.device
    img_of_row = torch.arange(R, device=device) // K
    M = pairs.shape[2] if pairs is not None else num_hyp
    m_blk = max(1, min(M, chunk_elems // S))
    r_blk = max(1, chunk_elems // (m_blk * S))
    buf_u = torch.empty(r_blk * m_blk * S, dtype=dtype, device=device)
    buf_w = torch.empty_like(buf_u)

    best_cnt = torch.full((R,), -1, dtype=torch.long, device=device)
    best_h = torch.zeros((R, 2), dtype=dtype, device=device)
    rounds = torch.zeros((R,), dtype=torch.long, device=device)
    pool_h, pool_c = [], []
    active = torch.ones((R,), dtype=torch.bool, device=device)
    n_drawn = 0
    for _ in range(1 if pairs is not None else max_rounds):
        rows = active.nonzero().squeeze(1)
        if rows.numel() == 0:
            break
        A = rows.numel()
        m_r = n_sub[img_of_row[rows]][:, None]  # (A, 1) pixels to draw from, >= 2
        if pairs is not None:
            ii, jj = pairs.view(R, M, 2).unbind(-1)
            if bool(((ii < 0) | (jj < 0) | (ii >= m_r) | (jj >= m_r)).any()):
                raise ValueError(f"hyp_pairs holds an index outside the images' mask pixels (counts {n.tolist()})")
        else:
            ii, jj = _draw_pairs(m_r, M, generator, dtype)
        hyp, ok_h = _intersections(ps, vs, rows, img_of_row[rows][:, None], ii, jj)
        cnt = _count(hyp, coef, rows, buf_u, buf_w, r_blk, m_blk)
        cnt = torch.where(ok_h, cnt, torch.full_like(cnt, -1))
        pool_h.append((rows, hyp))
        pool_c.append(cnt)
        top = cnt.argmax(dim=1)  # first of the best
        top_cnt = cnt.gather(1, top[:, None]).squeeze(1)
        better = top_cnt > best_cnt[rows]  # ties keep the earlier round
        best_cnt[rows] = torch.where(better, top_cnt, best_cnt[rows])
        best_h[rows] = torch.where(better[:, None], hyp[torch.arange(A, device=device), top], best_h[rows])
        rounds[rows] += 1
        n_drawn += M
        w = best_cnt[rows].clamp_min(0).to(torch.float64) / m_r[:, 0].to(torch.float64)
        active[rows[1.0 - (1.0 - w * w) ** n_drawn > confidence]] = False
    return best_cnt, best_h, rounds, pool_h, pool_c


def _draw_pairs(m_r, M, generator, dtype):
    """M random pairs (ii, jj), each (A, M) int64, of distinct pixel indices below each row's count m_r (A, 1)."""
    A, device = m_r.shape[0], m_r.device
    ii = (torch.rand((A, M), generator=generator, device=device, dtype=dtype) * m_r).long()
    ii = torch.minimum(ii, m_r - 1)
    jj = (torch.rand((A, M), generator=generator, device=device, dtype=dtype) * (m_r - 1)).long()
    jj = (ii + 1 + torch.minimum(jj, m_r - 2)) % m_r
    return ii, jj


def _intersections(ps, vs, rows, img, ii, jj):
    """Hypotheses (A, M, 2): where the lines of the pixel pairs (ii, jj) (A, M) of rows ``rows`` (A,), images
    ``img`` (A, 1), cross; and (A, M) whether they do (else the hypothesis is (0, 0))."""
    pi, pj = ps[img, :, ii], ps[img, :, jj]  # (A, M, 2)
    vi, vj = vs[rows[:, None], :, ii], vs[rows[:, None], :, jj]
    den = _cross(vi, vj)
    ok_h = den.abs() > _MIN_SIN  # the two lines intersect
    s = _cross(pj - pi, vj) / torch.where(ok_h, den, torch.ones_like(den))
    return torch.where(ok_h[..., None], pi + s[..., None] * vi, torch.zeros_like(pi)), ok_h


def _count(hyp, coef, rows, buf_u, buf_w, r_blk, m_blk):
    """Inlier counts (A, M) int64 of hypotheses hyp (A, M, 2) for rows ``rows`` of coef (6, R, 1, S)."""
    A, M, _ = hyp.shape
    S = coef.shape[-1]
    cnt = torch.empty((A, M), dtype=torch.long, device=hyp.device)
    for r0 in range(0, A, r_blk):
        c = coef[:, rows[r0:r0 + r_blk]]
        a = c.shape[1]
        for m0 in range(0, M, m_blk):
            h = hyp[r0:r0 + a, m0:m0 + m_blk]
            m = h.shape[1]
            hx, hy = h[..., 0:1].contiguous(), h[..., 1:2].contiguous()
            u = torch.addcmul(c[2], hx, c[0], out=buf_u[:a * m * S].view(a, m, S)).addcmul_(hy, c[1])
            w = torch.addcmul(c[5], hx, c[3], out=buf_w[:a * m * S].view(a, m, S)).addcmul_(hy, c[4])
            cnt[r0:r0 + a, m0:m0 + m] = torch.minimum(u, w, out=u).gt_(0).sum(-1).to(torch.long)
    return cnt


def _refit(hyp, pts, vec, usable, tan_t, refine_iters, refine_tol, chunk_elems, early_exit=None):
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
    """:func:`_refit` of one block of k rows: x (k, 2) the hypotheses, cnt_out (k,) the counts kept where no
    step runs; px, py, vx, vy, usable (k, P) each row's pixels and vectors. Returns (k, 2) and (k,)."""
    k, P = vx.shape
    device = vx.device
    coef = _wedge_coef(px, py, vx, vy, usable, tan_t)  # (6, k, P)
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


def _hypothesis_cov(pool_h, pool_c, best_cnt, R, cov_min_ratio, cov_floor):
    """Inlier-count-weighted covariance (R, 2, 2) px^2 of the hypotheses of all rounds.

    pool_h: per round (rows (A,), hypotheses (A, M, 2)); pool_c: per round counts (A, M), -1 where invalid.
    Hypotheses with count > 0 and >= cov_min_ratio * best count weigh in with their count.
    """
    rows = torch.cat([r.repeat_interleave(h.shape[1]) for r, h in pool_h])
    h = torch.cat([h.reshape(-1, 2) for _, h in pool_h])
    c = torch.cat([c.reshape(-1) for c in pool_c])
    keep = (c > 0) & (c.to(torch.float64) >= cov_min_ratio * best_cnt[rows].to(torch.float64))
    rows, h, w = rows[keep], h[keep], c[keep].to(h.dtype)
    sw = torch.zeros(R, dtype=h.dtype, device=h.device).index_add_(0, rows, w)
    mu = torch.zeros((R, 2), dtype=h.dtype, device=h.device).index_add_(0, rows, w[:, None] * h)
    mu = mu / sw.clamp_min(1e-12)[:, None]
    d = h - mu[rows]
    cov = torch.zeros((R, 2, 2), dtype=h.dtype, device=h.device)
    cov.index_add_(0, rows, w[:, None, None] * d[:, :, None] * d[:, None, :])
    cov = cov / sw.clamp_min(1e-12)[:, None, None]
    return cov + cov_floor * torch.eye(2, dtype=h.dtype, device=h.device)
