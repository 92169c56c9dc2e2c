"""PnP: exact recovery, uncertainty weighting beats plain LM under anisotropic noise, degenerate inputs."""
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from innovcnn.metrics import add
from innovcnn.pnp import PnPError, solve_pnp

K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _random_pose(rng):
    R = Rotation.random(random_state=rng).as_matrix()
    t = np.array([rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(500, 1000)])
    return R, t


def _project(X, R, t):
    """Independent projection through OpenCV."""
    uv, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K_LM, None)
    return uv.reshape(-1, 2)


def _object_keypoints(rng, n=9):
    return rng.uniform([-50, -40, -30], [50, 40, 30], size=(n, 3))


@pytest.mark.parametrize("method", ["uncertainty", "iterative"])
def test_exact_projections_recover_pose(method):
    rng = np.random.default_rng(0)
    for _ in range(10):
        X = _object_keypoints(rng)
        R, t = _random_pose(rng)
        R_est, t_est = solve_pnp(X, _project(X, R, t), K_LM, method=method)
        assert R_est.shape == (3, 3) and t_est.shape == (3,)
        np.testing.assert_allclose(R_est, R, atol=1e-6)
        np.testing.assert_allclose(t_est, t, atol=1e-4)
        np.testing.assert_allclose(R_est @ R_est.T, np.eye(3), atol=1e-10)


def test_exact_projections_with_covariance_and_epnp():
    rng = np.random.default_rng(1)
    X = _object_keypoints(rng)
    R, t = _random_pose(rng)
    x = _project(X, R, t)
    A = rng.normal(size=(9, 2, 2))
    cov = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    R_est, t_est = solve_pnp(X, x, K_LM, cov)
    np.testing.assert_allclose(R_est, R, atol=1e-6)
    np.testing.assert_allclose(t_est, t, atol=1e-4)
    R_ep, t_ep = solve_pnp(X, x, K_LM, method="epnp")
    np.testing.assert_allclose(R_ep, R, atol=1e-5)
    np.testing.assert_allclose(t_ep, t, atol=1e-2)


def test_isotropic_equal_covariance_is_plain_lm():
    """Whitening by the same sigma^2 I everywhere scales the cost, so the optimum is unchanged."""
    rng = np.random.default_rng(2)
    X = _object_keypoints(rng)
    R, t = _random_pose(rng)
    x = _project(X, R, t) + rng.normal(scale=2.0, size=(9, 2))
    R_a, t_a = solve_pnp(X, x, K_LM, np.tile(9.0 * np.eye(2), (9, 1, 1)))
    R_b, t_b = solve_pnp(X, x, K_LM, None)
    R_c, t_c = solve_pnp(X, x, K_LM, method="iterative")
    np.testing.assert_allclose(R_a, R_b, atol=1e-7)
    np.testing.assert_allclose(t_a, t_b, atol=1e-4)
    np.testing.assert_allclose(R_c, R_b, atol=1e-5)  # OpenCV's LM minimises the same cost
    np.testing.assert_allclose(t_c, t_b, atol=1e-2)


def test_uncertainty_weighting_beats_unweighted_on_add():
    rng = np.random.default_rng(3)
    model = rng.uniform([-50, -40, -30], [50, 40, 30], size=(300, 3))
    add_w, add_u = [], []
    for _ in range(200):
        X = _object_keypoints(rng)
        R, t = _random_pose(rng)
        # per keypoint a different anisotropic covariance: std 0.3..1 px one way, 1..12 px the other
        ang = rng.uniform(0, np.pi, 9)
        U = np.stack([np.stack([np.cos(ang), np.sin(ang)], 1), np.stack([-np.sin(ang), np.cos(ang)], 1)], 2)
        s = np.stack([rng.uniform(0.3, 1.0, 9), rng.uniform(1.0, 12.0, 9)], 1)
        cov = U @ (s[:, :, None] ** 2 * np.eye(2)) @ U.transpose(0, 2, 1)
        noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((9, 2)))
        x = _project(X, R, t) + noise
        add_w.append(add(*solve_pnp(X, x, K_LM, cov), R, t, model))
        add_u.append(add(*solve_pnp(X, x, K_LM, None), R, t, model))
    add_w, add_u = np.array(add_w), np.array(add_u)
    assert add_w.mean() < 0.6 * add_u.mean(), (add_w.mean(), add_u.mean())
    assert np.median(add_w) < np.median(add_u)


def test_nan_keypoints_are_left_out():
    rng = np.random.default_rng(4)
    X = _object_keypoints(rng)
    R, t = _random_pose(rng)
    x = _project(X, R, t)
    x[[1, 4, 7]] = np.nan
    cov = np.tile(np.eye(2), (9, 1, 1))
    cov[2] = [[1.0, 2.0], [2.0, 1.0]]  # not positive definite: left out as well
    R_est, t_est = solve_pnp(X, x, K_LM, cov)
    np.testing.assert_allclose(R_est, R, atol=1e-6)
    np.testing.assert_allclose(t_est, t, atol=1e-4)


def test_fewer_than_four_points_raise():
    rng = np.random.default_rng(5)
    X = _object_keypoints(rng)
    R, t = _random_pose(rng)
    x = _project(X, R, t)
    x[3:] = np.nan
    with pytest.raises(PnPError, match="at least 4"):
        solve_pnp(X, x, K_LM)
    with pytest.raises(ValueError):  # PnPError is a ValueError
        solve_pnp(X[:3], x[:3], K_LM, method="epnp")
    cov = np.tile(np.eye(2), (9, 1, 1))
    cov[:6] = np.nan
    with pytest.raises(PnPError):
        solve_pnp(X, _project(X, R, t), K_LM, cov)


def test_bad_arguments():
    X = np.zeros((9, 3))
    with pytest.raises(ValueError, match="method"):
        solve_pnp(X, np.zeros((9, 2)), K_LM, method="p3p")
    with pytest.raises(ValueError, match="kpts_2d"):
        solve_pnp(X, np.zeros((8, 2)), K_LM)
    with pytest.raises(ValueError, match="cov"):
        solve_pnp(X, np.zeros((9, 2)), K_LM, np.zeros((9, 2)))


def test_round_trip_field_voting_pnp():
    """Known pose -> projected keypoints -> exact field on the object's silhouette -> voting -> PnP -> pose."""
    import torch

    from datagen.targets import vector_field
    from innovcnn.voting import ransac_voting

    rng = np.random.default_rng(6)
    model = rng.uniform([-50, -40, -30], [50, 40, 30], size=(400, 3))
    X = np.vstack([model[:8], np.zeros((1, 3))])  # 8 surface-ish points and the centre
    R, t = _random_pose(rng)
    uv = _project(model, R, t)
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    field = vector_field(mask.astype(bool), _project(X, R, t))
    kpts, cov = ransac_voting(torch.from_numpy(mask.astype(bool))[None], torch.from_numpy(field)[None], seed=0)
    R_est, t_est = solve_pnp(X, kpts[0].double().numpy(), K_LM, cov[0].double().numpy())
    assert add(R_est, t_est, R, t, model) < 0.5  # mm, for a ~100 mm object
