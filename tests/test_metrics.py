"""Metrics on hand-made cases and against plain per-point loops."""
import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from innovcnn.metrics import (
    UnitsError,
    add,
    add_correct,
    add_s_auto,
    adds,
    check_units,
    is_symmetric,
    proj,
    proj_correct,
    state_distance,
)

K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _cylinder(r=30.0, h=80.0, n_ang=24, n_h=5):
    ang = 2 * np.pi * np.arange(n_ang) / n_ang
    z = np.linspace(-h / 2, h / 2, n_h)
    a, zz = np.meshgrid(ang, z)
    return np.stack([r * np.cos(a).ravel(), r * np.sin(a).ravel(), zz.ravel()], 1)


def _box(size=(60.0, 40.0, 20.0), n=5):
    g = [np.linspace(-s / 2, s / 2, n) for s in size]
    return np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)


def _pose(rng):
    return Rotation.random(random_state=rng).as_matrix(), np.array([rng.uniform(-50, 50), rng.uniform(-50, 50),
                                                                    rng.uniform(400, 900)])


def test_pure_translation_gives_add_equal_to_offset():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (200, 3))
    R, t = _pose(rng)
    d = np.array([3.0, -4.0, 12.0])
    assert add(R, t + d, R, t, pts) == pytest.approx(13.0, abs=1e-9)
    assert adds(R, t + d, R, t, pts) <= 13.0 + 1e-9
    assert add(R, (t + d).reshape(3, 1), R, t.reshape(3, 1), pts) == pytest.approx(13.0, abs=1e-9)  # BOP shapes


@pytest.mark.parametrize("pts,axis", [(_cylinder(), [0, 0, 1]), (_box(), [1, 0, 0])])
def test_symmetry_rotation_has_zero_adds_but_positive_add(pts, axis):
    rng = np.random.default_rng(1)
    R, t = _pose(rng)
    S = Rotation.from_rotvec(np.pi * np.asarray(axis, float)).as_matrix()  # 180 deg about the symmetry axis
    R_est = R @ S
    assert adds(R_est, t, R, t, pts) < 1e-9
    assert add(R_est, t, R, t, pts) > 10.0
    assert add_s_auto(R_est, t, R, t, pts, symmetric=True) < 1e-9
    assert add_s_auto(R_est, t, R, t, pts, symmetric=False) > 10.0


def test_ground_truth_scores_zero():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-50, 50, (100, 3))
    R, t = _pose(rng)
    assert proj(R, t, R, t, K_LM, pts) == 0.0
    assert add(R, t, R, t, pts) == 0.0
    assert adds(R, t, R, t, pts) == 0.0


def test_against_per_point_loops():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-50, 50, (150, 3))
    for _ in range(5):
        R_gt, t_gt = _pose(rng)
        R_est = Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix() @ R_gt
        t_est = t_gt + rng.normal(scale=5.0, size=3)
        e_add = np.mean([np.linalg.norm((R_est @ p + t_est) - (R_gt @ p + t_gt)) for p in pts])
        est = [R_est @ p + t_est for p in pts]
        e_adds = np.mean([min(np.linalg.norm((R_gt @ p + t_gt) - q) for q in est) for p in pts])
        uv_est, _ = cv2.projectPoints(pts, cv2.Rodrigues(R_est)[0], t_est, K_LM, None)
        uv_gt, _ = cv2.projectPoints(pts, cv2.Rodrigues(R_gt)[0], t_gt, K_LM, None)
        e_proj = np.mean([np.linalg.norm(a - b) for a, b in zip(uv_est[:, 0], uv_gt[:, 0])])
        assert add(R_est, t_est, R_gt, t_gt, pts) == pytest.approx(e_add, rel=1e-12)
        assert adds(R_est, t_est, R_gt, t_gt, pts) == pytest.approx(e_adds, rel=1e-12)
        assert proj(R_est, t_est, R_gt, t_gt, K_LM, pts) == pytest.approx(e_proj, rel=1e-9)
        assert adds(R_est, t_est, R_gt, t_gt, pts) <= add(R_est, t_est, R_gt, t_gt, pts)


def test_failed_estimate_scores_inf_and_incorrect():
    pts = _box()
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    nan_R = np.full((3, 3), np.nan)
    for err in (add(nan_R, t, R, t, pts), adds(R, t * np.nan, R, t, pts), proj(nan_R, t, R, t, K_LM, pts)):
        assert err == math.inf
        assert not add_correct(err, 100.0) and not proj_correct(err)


def test_thresholds():
    assert add_correct(9.99, 100.0) and not add_correct(10.0, 100.0)
    assert add_correct(19.0, 100.0, frac=0.2)
    np.testing.assert_array_equal(add_correct(np.array([1.0, 11.0, np.nan]), 100.0), [True, False, False])
    assert proj_correct(4.9) and not proj_correct(5.0) and proj_correct(9.0, px=10.0)
    with pytest.raises(ValueError, match="diameter"):
        add_correct(1.0, 0.0)


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match="pts"):
        add(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="estimate"):
        add(np.eye(2), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((5, 3)))


# ---------------------------------------------------------------------------------------------------------


def test_state_distance_by_hand_and_loop():
    rng = np.random.default_rng(4)
    X_gt = rng.normal(size=(4, 5, 6))
    X_est = X_gt.copy()
    mask = np.zeros((5, 6), bool)
    mask[1, 2] = mask[3, 4] = True
    X_est[:, 1, 2] += [1.0, 0.0, 2.0, 0.0]  # ||.||^2 = 5
    X_est[:, 3, 4] += [0.0, 1.0, 0.0, 0.0]  # 1
    X_est[:, 0, 0] += 100.0  # outside the mask: ignored
    assert state_distance(X_est, X_gt, mask) == pytest.approx(3.0)
    # random batch against a loop, numpy and torch
    Xe, Xg = rng.normal(size=(3, 6, 7, 8)), rng.normal(size=(3, 6, 7, 8))
    m = rng.random((3, 7, 8)) < 0.4
    loop = [np.mean([np.sum((Xe[b, :, i, j] - Xg[b, :, i, j]) ** 2) for i, j in zip(*np.nonzero(m[b]))])
            for b in range(3)]
    np.testing.assert_allclose(state_distance(Xe, Xg, m), loop, rtol=1e-12)
    sd_t = state_distance(torch.from_numpy(Xe).float(), torch.from_numpy(Xg).float(), torch.from_numpy(m))
    assert isinstance(sd_t, torch.Tensor) and sd_t.shape == (3,)
    np.testing.assert_allclose(sd_t.numpy(), loop, rtol=1e-5)
    assert math.isnan(state_distance(Xe[0], Xg[0], np.zeros((7, 8), bool)))
    with pytest.raises(ValueError, match="state_distance"):
        state_distance(Xe, Xg, m[0])


def test_is_symmetric_from_models_info():
    assert not is_symmetric({"diameter": 102.1})
    assert not is_symmetric({"diameter": 102.1, "symmetries_discrete": [], "symmetries_continuous": []})
    flip = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
    assert is_symmetric({"symmetries_discrete": [flip]})
    assert is_symmetric({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    with pytest.raises(ValueError, match="symmetries_discrete"):
        is_symmetric({"symmetries_discrete": [[1, 0, 0]]})
    with pytest.raises(ValueError, match="symmetries_continuous"):
        is_symmetric({"symmetries_continuous": {"axis": [0, 0, 1]}})


def test_check_units_catches_mm_m_mismatch():
    pts_mm = _box((60.0, 40.0, 20.0))
    diam = float(np.linalg.norm([60.0, 40.0, 20.0]))
    t_mm = np.array([10.0, -20.0, 700.0])
    check_units(pts_mm, t_mm, diam)
    check_units(pts_mm, None, diam)
    check_units(pts_mm / 1000, t_mm / 1000, diam / 1000)  # metres throughout are consistent
    with pytest.raises(UnitsError, match="diameter"):
        check_units(pts_mm / 1000, t_mm, diam)  # metre mesh, mm models_info
    with pytest.raises(UnitsError, match="translation"):
        check_units(pts_mm / 1000, t_mm, diam / 1000)  # metre model, mm pose
    with pytest.raises(UnitsError, match="translation"):
        check_units(pts_mm, t_mm / 1000, diam)  # mm model, metre pose
    with pytest.raises(UnitsError, match="translation"):
        check_units(pts_mm, np.stack([t_mm, t_mm / 1000]), diam)
    assert issubclass(UnitsError, ValueError)


def test_check_units_on_the_real_ape_mesh(shared_data):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(shared_data / "lm_models" / "ape" / "textured.obj", process=False, maintain_order=True,
                        force="mesh")
    pts_m = np.asarray(mesh.vertices, dtype=np.float64)
    assert len(pts_m) == 5841
    diameter_mm = 102.0987
    with pytest.raises(UnitsError):
        check_units(pts_m, np.array([0.0, 0.0, 800.0]), diameter_mm)
    check_units(pts_m * 1000.0, np.array([0.0, 0.0, 800.0]), diameter_mm)
