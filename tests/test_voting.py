"""RANSAC voting: exact and noisy fields, a plain numpy reference, degenerate inputs."""
import math

import cv2
import numpy as np
import pytest
import torch

from datagen.targets import vector_field
from innovcnn.voting import ransac_voting, voting_failures

H, W = 120, 160


def _disk(cx, cy, r, h=H, w=W):
    yy, xx = np.mgrid[:h, :w]
    return (xx - cx) ** 2 + (yy - cy) ** 2 < r * r


def _polygon(points, h=H, w=W):
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [np.asarray(points, np.int32)], 1)
    return m.astype(bool)


def _noisy(field, mask, rng, sigma_deg=5.0, outlier_frac=0.3):
    """Rotate every vector by N(0, sigma) and replace a fraction of the mask pixels by random unit vectors."""
    K2, h, w = field.shape
    f = field.reshape(-1, 2, h, w).astype(np.float64)
    ang = np.deg2rad(sigma_deg) * rng.standard_normal((K2 // 2, h, w))
    c, s = np.cos(ang), np.sin(ang)
    fx, fy = c * f[:, 0] - s * f[:, 1], s * f[:, 0] + c * f[:, 1]
    out = rng.random((h, w)) < outlier_frac
    th = rng.uniform(0, 2 * np.pi, (K2 // 2, h, w))
    fx, fy = np.where(out, np.cos(th), fx), np.where(out, np.sin(th), fy)
    return (np.stack([fx, fy], 1).reshape(K2, h, w) * mask).astype(np.float32)


def _batch(masks, fields):
    return torch.from_numpy(np.stack(masks)), torch.from_numpy(np.stack(fields))


def _assert_spd(cov):
    c = cov.reshape(-1, 2, 2).double()
    assert torch.allclose(c, c.transpose(1, 2), atol=1e-6)
    assert bool((torch.linalg.eigvalsh(c) > 0).all())


MASKS = [
    _disk(80, 60, 30),
    _polygon([[30, 20], [120, 35], [135, 100], [60, 90], [40, 60]]),
    _polygon([[90, 10], [150, 70], [140, 80], [80, 20]]),  # thin slanted bar
]
KPTS = np.array([
    [80.0, 60.0],  # a pixel centre inside
    [71.3, 52.8],  # inside, sub-pixel
    [118.4, 61.7],  # just outside the disk
    [-40.0, 30.0],  # outside the image
    [190.5, 130.2],  # outside the image
    [80.0, -25.0],  # outside the image
])


def test_exact_field_recovers_keypoints():
    masks = MASKS
    fields = [vector_field(m, KPTS) for m in masks]
    mask, field = _batch(masks, fields)
    kpts, cov = ransac_voting(mask, field, seed=0)
    assert kpts.shape == (3, len(KPTS), 2) and cov.shape == (3, len(KPTS), 2, 2)
    assert kpts.dtype == torch.float32
    err = (kpts - torch.from_numpy(KPTS).float()).norm(dim=-1)
    assert float(err.max()) < 0.1, err
    _assert_spd(cov)


def test_exact_field_float64_keeps_dtype_and_is_tighter():
    mask, field = _batch([MASKS[1]], [vector_field(MASKS[1], KPTS).astype(np.float64)])
    kpts, cov = ransac_voting(mask, field, seed=1)
    assert kpts.dtype == torch.float64 and cov.dtype == torch.float64
    assert float((kpts[0] - torch.from_numpy(KPTS)).norm(dim=-1).max()) < 1e-6


def test_noisy_field_with_outliers_within_one_pixel():
    rng = np.random.default_rng(7)
    kpts_near = np.array([[80.0, 60.0], [95.5, 70.2], [62.0, 45.0], [115.0, 60.0], [80.0, 95.0], [52.0, 72.0]])
    masks = [MASKS[0], MASKS[1]]
    fields = [_noisy(vector_field(m, kpts_near), m, rng) for m in masks]
    mask, field = _batch(masks, fields)
    kpts, cov = ransac_voting(mask, field, seed=3)
    err = (kpts - torch.from_numpy(kpts_near).float()).norm(dim=-1)
    assert float(err.max()) < 1.0, err
    _assert_spd(cov)


def test_far_keypoint_angular_refinement_removes_bias_and_cov_is_radial():
    """Perpendicular least squares is pulled towards the mask under angle noise; Gauss-Newton is not."""
    rng = np.random.default_rng(1)
    m = _disk(80, 60, 30)
    far = np.array([[-30.0, 50.0], [190.0, -10.0]])
    mask, field = _batch([m], [_noisy(vector_field(m, far), m, rng)])
    ls_only, _ = ransac_voting(mask, field, seed=0, refine_iters=0)
    kpts, cov = ransac_voting(mask, field, seed=0)
    truth = torch.from_numpy(far).float()
    err_ls = (ls_only[0] - truth).norm(dim=-1)
    err = (kpts[0] - truth).norm(dim=-1)
    assert bool((err_ls > 10).all()), err_ls
    assert bool((err < 3).all()), err
    # the hypotheses spread along the line of sight from the object to the keypoint
    for k in range(2):
        evals, evecs = torch.linalg.eigh(cov[0, k].double())
        radial = torch.from_numpy(far[k] - [80.0, 60.0])
        radial = radial / radial.norm()
        assert float(evals[1] / evals[0]) > 10
        assert abs(float(evecs[:, 1] @ radial)) > math.cos(math.radians(10))


# ---------------------------------------------------------------------------------------------------------
# plain numpy reference, same hypotheses (explicit pixel pairs)


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _ref_inliers(x, p, v, usable, thresh):
    d = x[None] - p
    r = np.linalg.norm(d, axis=1)
    cos = np.divide((d * v).sum(1), r, out=np.zeros_like(r), where=r > 0)
    return usable & (cos > thresh)


def _ref_hypotheses(p, v, usable, pairs_k, thresh):
    """The hypotheses (N, 2) of one keypoint's pixel pairs and their inlier counts (N,), -1 where degenerate."""
    hyps, counts = [], []
    for i, j in pairs_k:
        den = _cross(v[i], v[j])
        if abs(den) <= 1e-6:
            hyps.append(np.zeros(2))
            counts.append(-1)
            continue
        s = _cross(p[j] - p[i], v[j]) / den
        h = p[i] + s * v[i]
        hyps.append(h)
        counts.append(int(_ref_inliers(h, p, v, usable, thresh).sum()))
    return np.array(hyps), np.array(counts)


def _ref_refit(x, p, v, usable, thresh, refine_iters, refine_tol):
    """Least squares over the inlier lines of hypothesis x, then Gauss-Newton on the angular residuals;
    returns the point and the inliers of the last refinement step."""
    inl = _ref_inliers(x, p, v, usable, thresh)
    A = np.zeros((2, 2))
    b = np.zeros(2)
    for q in np.nonzero(inl)[0]:
        Pq = np.eye(2) - np.outer(v[q], v[q])
        A += Pq
        b += Pq @ p[q]
    if np.linalg.det(A) > 1e-8 * np.trace(A) ** 2 and inl.sum() >= 2:
        x = np.linalg.solve(A, b)
    for _ in range(refine_iters):
        inl = _ref_inliers(x, p, v, usable, thresh)
        Hm = np.zeros((2, 2))
        g = np.zeros(2)
        for q in np.nonzero(inl)[0]:
            d = x - p[q]
            e = _cross(v[q], d) / (v[q] @ d)  # tan of the angle from v to d
            J = np.array([-d[1], d[0]]) / (d @ d)
            Hm += np.outer(J, J)
            g += J * e
        if np.linalg.det(Hm) > 1e-8 * np.trace(Hm) ** 2 and inl.sum() >= 2:
            step = np.linalg.solve(Hm, g)
            x = x - step
            if np.abs(step).max() < refine_tol:
                break
        else:
            break
    return x, inl


def _ref_cov(hyps, counts, best, cov_min_ratio, cov_floor):
    keep = (counts > 0) & (counts >= cov_min_ratio * counts[best])
    w = counts[keep].astype(np.float64)
    mu = (w[:, None] * hyps[keep]).sum(0) / w.sum()
    d = hyps[keep] - mu
    return (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w.sum() + cov_floor * np.eye(2)


def _reference(mask, field, pairs, thresh=0.99, cov_min_ratio=0.5, cov_floor=1e-2, refine_iters=5, refine_tol=1e-2):
    """One image: loops over keypoints and hypotheses; cosines computed directly."""
    ys, xs = np.nonzero(mask)
    p = np.stack([xs, ys], 1).astype(np.float64)
    K = field.shape[0] // 2
    kpts = np.full((K, 2), np.nan)
    covs = np.full((K, 2, 2), np.nan)
    best_counts = np.zeros(K, np.int64)
    n_inliers = np.zeros(K, np.int64)
    for k in range(K):
        v = np.stack([field[2 * k][ys, xs], field[2 * k + 1][ys, xs]], 1).astype(np.float64)
        nrm = np.linalg.norm(v, axis=1)
        usable = nrm > 1e-8
        v = np.where(usable[:, None], v / np.maximum(nrm, 1e-8)[:, None], 0.0)
        hyps, counts = _ref_hypotheses(p, v, usable, pairs[k], thresh)
        best = int(np.argmax(counts))
        best_counts[k] = max(counts[best], 0)
        if counts[best] <= 0:
            continue
        kpts[k], inl = _ref_refit(hyps[best].copy(), p, v, usable, thresh, refine_iters, refine_tol)
        n_inliers[k] = inl.sum()  # the inliers of the last refinement step
        covs[k] = _ref_cov(hyps, counts, best, cov_min_ratio, cov_floor)
    return kpts, covs, best_counts, n_inliers


def test_batched_voting_matches_numpy_reference():
    rng = np.random.default_rng(11)
    masks = [
        _polygon([[3, 2], [15, 4], [17, 12], [6, 13]], h=16, w=20),
        _disk(9.5, 8, 6.5, h=16, w=20),
    ]
    kp = np.array([[9.2, 7.7], [25.0, -4.0], [5.0, 12.5]])
    fields = [_noisy(vector_field(m, kp), m, rng, sigma_deg=4.0, outlier_frac=0.25) for m in masks]
    N = 40
    pairs = np.stack([rng.integers(0, m.sum(), size=(3, N, 2)) for m in masks])
    pairs[:, :, :3, 1] = pairs[:, :, :3, 0]  # a few degenerate (same pixel) hypotheses
    mask, field = _batch(masks, fields)
    kpts, cov, info = ransac_voting(mask, field.double(), hyp_pairs=torch.from_numpy(pairs), return_info=True)
    kpts32, cov32 = ransac_voting(mask, field, hyp_pairs=torch.from_numpy(pairs))
    for b in range(2):
        ref_k, ref_c, ref_best, ref_inl = _reference(masks[b], fields[b], pairs[b])
        np.testing.assert_array_equal(info["best_count"][b].numpy(), ref_best)
        np.testing.assert_array_equal(info["inliers"][b].numpy(), ref_inl)
        np.testing.assert_allclose(kpts[b].numpy(), ref_k, atol=1e-8)
        np.testing.assert_allclose(cov[b].numpy(), ref_c, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(kpts32[b].numpy(), ref_k, atol=1e-2)
        np.testing.assert_allclose(cov32[b].numpy(), ref_c, rtol=1e-3, atol=1e-3)
    assert info["rounds"].eq(1).all()


def test_hyp_pairs_out_of_range_is_an_error():
    mask, field = _batch([MASKS[0]], [vector_field(MASKS[0], KPTS[:1])])
    pairs = torch.tensor([[[[0, int(mask.sum())]]]])
    with pytest.raises(ValueError, match="hyp_pairs"):
        ransac_voting(mask, field, hyp_pairs=pairs)


# ---------------------------------------------------------------------------------------------------------
# rounds, sub-sampling, determinism


def test_confidence_stop_rule_and_max_rounds():
    rng = np.random.default_rng(5)
    m = MASKS[0]
    kp = KPTS[:3]
    clean = vector_field(m, kp)
    heavy = _noisy(clean, m, rng, sigma_deg=1.0, outlier_frac=0.9)
    mask, field = _batch([m, m], [clean, heavy])
    kpts, _, info = ransac_voting(mask, field, seed=0, return_info=True)
    assert info["rounds"][0].eq(1).all()
    assert info["rounds"][1].ge(2).all()
    n = int(m.sum())
    for b in range(2):
        for k in range(3):
            r = int(info["rounds"][b, k])
            w = int(info["best_count"][b, k]) / n
            assert 1 - (1 - w * w) ** (128 * r) > 0.99
    assert float((kpts[1] - torch.from_numpy(kp).float()).norm(dim=-1).max()) < 1.0
    _, _, capped = ransac_voting(mask, field, seed=0, max_rounds=1, return_info=True)
    assert capped["rounds"].eq(1).all()


def test_subsampled_counting_and_refit():
    m = _disk(100, 90, 70, h=180, w=200)
    n = int(m.sum())
    assert n > 15000
    mask, field = _batch([m], [vector_field(m, KPTS)])
    truth = torch.from_numpy(KPTS).float()
    kpts, _, info = ransac_voting(mask, field, seed=0, max_pixels=500, refit_pixels=None, return_info=True)
    assert float((kpts[0] - truth).norm(dim=-1).max()) < 0.1
    assert info["best_count"].le(500).all()
    assert info["inliers"].gt(0.9 * n).all()  # the refit saw all pixels
    kpts, _, info = ransac_voting(mask, field, seed=0, max_pixels=500, refit_pixels=2000, return_info=True)
    assert float((kpts[0] - truth).norm(dim=-1).max()) < 0.1
    assert info["inliers"].le(2000).all() and info["inliers"].gt(1800).all()


def test_seed_and_generator_are_deterministic():
    rng = np.random.default_rng(2)
    m = MASKS[1]
    mask, field = _batch([m], [_noisy(vector_field(m, KPTS), m, rng)])
    a = ransac_voting(mask, field, seed=4)
    b = ransac_voting(mask, field, seed=4)
    c = ransac_voting(mask, field, generator=torch.Generator().manual_seed(4))
    for x, y, z in zip(a, b, c):
        assert torch.equal(x, y) and torch.equal(x, z)


# ---------------------------------------------------------------------------------------------------------
# degenerate inputs


def test_empty_tiny_and_nan_images_give_nan_with_reason():
    good = MASKS[0]
    f_good = vector_field(good, KPTS)
    f_good[:, 0, 0] = np.nan  # outside the mask: ignored
    one = np.zeros((H, W), bool)
    one[10, 10] = True
    f_nan = vector_field(good, KPTS)
    f_nan[3, 60, 80] = np.nan
    masks = [good, np.zeros((H, W), bool), one, good]
    fields = [f_good, np.zeros_like(f_good), vector_field(one, KPTS), f_nan]
    mask, field = _batch(masks, fields)
    kpts, cov, info = ransac_voting(mask, field, seed=0, return_info=True)
    assert float((kpts[0] - torch.from_numpy(KPTS).float()).norm(dim=-1).max()) < 0.1
    assert torch.isnan(kpts[1:]).all() and torch.isnan(cov[1:]).all()
    reasons = voting_failures(mask, field)
    assert reasons == info["reasons"]
    assert reasons[0] is None
    assert reasons[1] == "empty mask"
    assert "1 pixel" in reasons[2]
    assert "non-finite" in reasons[3]


def test_two_pixel_mask_and_parallel_field():
    m = np.zeros((H, W), bool)
    m[50, 40] = m[70, 44] = True
    kp = np.array([[60.0, 60.0], [90.0, 10.0]])
    f = vector_field(m, kp)
    mask, field = _batch([m], [f])
    kpts, cov = ransac_voting(mask, field, seed=0)
    assert float((kpts[0] - torch.from_numpy(kp).float()).norm(dim=-1).max()) < 1e-3
    # keypoint 1 of the second image: every vector parallel, no intersection exists
    par = vector_field(MASKS[0], kp)
    par[2], par[3] = MASKS[0] * 1.0, 0.0
    mask, field = _batch([MASKS[0]], [par])
    kpts, cov = ransac_voting(mask, field, seed=0)
    assert float((kpts[0, 0] - torch.tensor([60.0, 60.0])).norm()) < 0.1
    assert torch.isnan(kpts[0, 1]).all() and torch.isnan(cov[0, 1]).all()


def test_bad_shapes_are_errors():
    m = torch.zeros(1, H, W, dtype=torch.bool)
    with pytest.raises(ValueError, match="mask"):
        ransac_voting(m[0], torch.zeros(1, 2, H, W))
    with pytest.raises(ValueError, match="2K"):
        ransac_voting(m, torch.zeros(1, 3, H, W))
    with pytest.raises(ValueError, match="does not match"):
        ransac_voting(m, torch.zeros(1, 2, H, W + 1))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_truth():
    mask, field = _batch(MASKS, [vector_field(m, KPTS) for m in MASKS])
    kpts, cov = ransac_voting(mask.cuda(), field.cuda(), seed=0)
    assert kpts.device.type == "cuda"
    assert float((kpts.cpu() - torch.from_numpy(KPTS).float()).norm(dim=-1).max()) < 0.1
    _assert_spd(cov.cpu())
