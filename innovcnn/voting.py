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

from .keypoint_refit import refit_keypoints, wedge_coef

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
    coef = wedge_coef(ps[:, None, 0], ps[:, None, 1], vs[:, :, 0], vs[:, :, 1], us, tan_t).reshape(6, R, 1, S)
    best_cnt, best_h, rounds, pool_h, pool_c = _ransac(
        ps, vs.reshape(R, 2, S), coef, n_sub, n, K, pairs, num_hyp=num_hyp, max_rounds=max_rounds,
        confidence=confidence, chunk_elems=chunk_elems, generator=generator)

    kpt, n_inl = refit_keypoints(best_h.view(G, K, 2), pts, vec, usable, tan_t, refine_iters, refine_tol, chunk_elems)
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

    ps: (G, 2, S) centred px; vs: (R, 2, S) unit vectors; coef: (6, R, 1, S) (:func:`~innovcnn.keypoint_refit.wedge_coef`); n_sub:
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
