"""The refit stage of RANSAC voting: the affine inlier test against a direct cosine, the least-squares point of
exact lines, and the Gauss-Newton steps that remove the perpendicular least squares' bias under angular noise."""
import math

import numpy as np
import torch

from innovcnn.keypoint_refit import refit_keypoints, wedge_coef


def _disk_pixels(radius: int = 20) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    inside = xx ** 2 + yy ** 2 <= radius ** 2
    return xx[inside].astype(np.float64), yy[inside].astype(np.float64)


def _towards(px, py, k, sigma_deg: float, rng) -> np.ndarray:
    """(2, P) unit vectors from each pixel to ``k``, each turned by N(0, sigma_deg)."""
    d = np.stack([k[0] - px, k[1] - py])
    d /= np.linalg.norm(d, axis=0)
    ang = np.deg2rad(sigma_deg) * rng.standard_normal(px.size)
    c, s = np.cos(ang), np.sin(ang)
    return np.stack([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def _refit(k_start, px, py, v, thresh, iters):
    hyp = torch.tensor([[k_start]], dtype=torch.float64)
    pts = torch.from_numpy(np.stack([px, py]))[None]
    vec = torch.from_numpy(v)[None, None]
    usable = torch.ones(1, 1, px.size, dtype=torch.bool)
    x, n = refit_keypoints(hyp, pts, vec, usable, math.tan(math.acos(thresh)), iters, 1e-6, 1 << 19)
    return x.numpy().reshape(2), int(n)


def test_wedge_test_is_the_cosine_test():
    """u > 0 and w > 0 exactly where cos(v, h - p) > t (points near the cone's edge left out); unusable pixels
    (v = 0) are never inliers."""
    rng = np.random.default_rng(3)
    n, t = 4000, 0.95
    p = rng.uniform(-50, 50, (n, 2))
    th = rng.uniform(0, 2 * np.pi, n)
    v = np.stack([np.cos(th), np.sin(th)], 1)
    h = rng.uniform(-60, 60, (n, 2))
    usable = rng.random(n) < 0.9
    v[~usable] = 0.0                                     # the voting's unusable pixels carry no vector
    d = h - p
    cos = (d * v).sum(1) / np.linalg.norm(d, axis=1)
    cos[~usable] = -1.0
    coef = wedge_coef(*(torch.from_numpy(a) for a in (p[:, 0], p[:, 1], v[:, 0], v[:, 1])),
                      torch.from_numpy(usable), math.tan(math.acos(t))).numpy()
    u = coef[0] * h[:, 0] + coef[1] * h[:, 1] + coef[2]
    w = coef[3] * h[:, 0] + coef[4] * h[:, 1] + coef[5]
    inlier = (u > 0) & (w > 0)
    clear = np.abs(cos - t) > 1e-6
    assert (cos > t).sum() > 50                          # the cone is hit often enough to test
    np.testing.assert_array_equal(inlier[clear], (cos > t)[clear])
    assert not inlier[~usable].any()


def test_exact_lines_give_the_keypoint_with_and_without_gauss_newton():
    px, py = _disk_pixels()
    k = np.array([200.0, 30.0])                          # far outside the mask
    v = _towards(px, py, k, 0.0, np.random.default_rng(0))
    for iters in (0, 10):
        x, n = _refit([k[0] + 4.0, k[1] - 3.0], px, py, v, 0.99, iters)
        np.testing.assert_allclose(x, k, atol=1e-8)
        assert n == px.size                              # every pixel's line is an inlier of the result


def test_gauss_newton_removes_most_of_the_least_squares_bias():
    """Angular noise of 5 degrees on a keypoint 200 px from a 20 px disk: the perpendicular least squares is
    pulled towards the mask by more than 100 px, the angular Gauss-Newton steps end within a fifth of that."""
    px, py = _disk_pixels()
    k = np.array([200.0, 30.0])
    v = _towards(px, py, k, 5.0, np.random.default_rng(0))
    x_ls, _ = _refit([k[0] + 4.0, k[1] - 3.0], px, py, v, 0.95, 0)
    x_gn, _ = _refit([k[0] + 4.0, k[1] - 3.0], px, py, v, 0.95, 10)
    err_ls, err_gn = np.linalg.norm(x_ls - k), np.linalg.norm(x_gn - k)
    assert err_ls > 100.0
    assert x_ls[0] < k[0]                                # towards the mask (at x = 0)
    assert err_gn < err_ls / 5
