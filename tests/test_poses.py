"""Pose samplers and fusion rotations: distributions, placement, visibility, exactness of the homography."""
import json

import cv2
import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from datagen.config.pipeline import LINEMOD_K, PoseConfig
from datagen.scene.poses import (
    PoseSamplingError,
    SceneGtPoseSampler,
    SpherePoseSampler,
    camera_rotation_to_pixel,
    homography_from_rotation,
    inplane_rotation,
    load_scene_gt_poses,
    look_at_rotation,
    pose_sampler_from_config,
    rotation_between,
    viewpoint_direction,
    visible_fraction,
)

K = np.array(LINEMOD_K)
W, H = 640, 480


def box_points(size=(100.0, 80.0, 60.0), n=3000, seed=0):
    """Points on the surface of a box centred on the origin, mm."""
    rng = np.random.default_rng(seed)
    half = np.asarray(size) / 2
    p = rng.uniform(-half, half, size=(n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -1, 1) * half[axis]
    return p


PTS = box_points()


def project(R, t, pts):
    uv, _ = cv2.projectPoints(np.asarray(pts, np.float64), cv2.Rodrigues(np.asarray(R))[0],
                              np.asarray(t, np.float64), K, None)
    return uv.reshape(-1, 2)


def ref_visible(R, t, pts):
    pc = pts @ R.T + t
    uv = project(R, t, pts)
    inside = (pc[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    return inside.mean()


def is_rotation(R):
    return np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_look_at_rotation_views_origin_from_viewpoint():
    rng = np.random.default_rng(1)
    for _ in range(50):
        v = rng.normal(size=3)
        R = look_at_rotation(v)
        assert is_rotation(R)
        t = np.array([0.0, 0.0, 700.0])
        np.testing.assert_allclose(viewpoint_direction(R, t), v / np.linalg.norm(v), atol=1e-12)
        # model z (up) appears pointing up in the image: camera coords have x = 0 and y < 0
        up_cam = R @ np.array([0.0, 0.0, 1.0])
        assert abs(up_cam[0]) < 1e-9 and up_cam[1] < 0
    R = look_at_rotation([0.0, 0.0, 5.0])  # straight down on the up axis: fallback, still a rotation
    assert is_rotation(R)
    np.testing.assert_allclose(R @ np.array([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0], atol=1e-12)


def test_rotation_helpers_against_scipy():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = rotation_between(a, b)
        assert is_rotation(R)
        np.testing.assert_allclose(R @ a / np.linalg.norm(a), b / np.linalg.norm(b), atol=1e-12)
        axis = np.cross(a, b) / np.linalg.norm(np.cross(a, b))
        ang = np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))
        np.testing.assert_allclose(R, Rotation.from_rotvec(axis * ang).as_matrix(), atol=1e-12)
    R = rotation_between([0, 0, 1], [0, 0, -1])
    assert is_rotation(R) and np.allclose(R @ [0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(inplane_rotation(0.3), Rotation.from_euler("z", 0.3).as_matrix(), atol=1e-15)


def sphere(**kw):
    return SpherePoseSampler(K, W, H, PTS, **kw)


def samples(sampler, n, seed=0):
    rng = np.random.default_rng(seed)
    return [sampler.sample_detailed(rng) for _ in range(n)]


@pytest.fixture(scope="module")
def full_sphere():
    return samples(sphere(), 5000)


def test_viewpoints_uniform_on_sphere(full_sphere):
    views = np.array([viewpoint_direction(s.R_m2c, s.t_m2c) for s in full_sphere])
    elev = np.arcsin(np.clip(views[:, 2], -1, 1))
    azim = np.arctan2(views[:, 1], views[:, 0])
    # recovered from the pose alone, the viewpoint is the sampled one
    np.testing.assert_allclose(elev, [s.elevation_rad for s in full_sphere], atol=1e-7)
    np.testing.assert_allclose(np.cos(azim - [s.azimuth_rad for s in full_sphere]), 1.0, atol=1e-9)
    # uniform on the sphere: z = sin(elevation) ~ U[-1, 1], azimuth ~ U[-pi, pi]
    assert stats.kstest(views[:, 2], stats.uniform(-1, 2).cdf).pvalue > 1e-3
    assert stats.kstest(azim, stats.uniform(-np.pi, 2 * np.pi).cdf).pvalue > 1e-3
    # chi-square over 20 equal-area cells (5 z bands x 4 azimuth quadrants)
    zi = np.clip(((views[:, 2] + 1) / 2 * 5).astype(int), 0, 4)
    ai = np.clip(((azim + np.pi) / (2 * np.pi) * 4).astype(int), 0, 3)
    counts = np.bincount(zi * 4 + ai, minlength=20)
    assert stats.chisquare(counts).pvalue > 1e-3
    # moments of a uniform direction: mean 0, covariance I / 3
    assert np.abs(views.mean(0)).max() < 0.04
    np.testing.assert_allclose(np.cov(views.T), np.eye(3) / 3, atol=0.03)


def test_elevation_band_uniform_in_sin():
    s = samples(sphere(elevation_deg=(10.0, 60.0)), 3000, seed=3)
    views = np.array([viewpoint_direction(p.R_m2c, p.t_m2c) for p in s])
    elev = np.degrees(np.arcsin(views[:, 2]))
    assert elev.min() >= 10.0 - 1e-6 and elev.max() <= 60.0 + 1e-6
    lo, hi = np.sin(np.radians(10.0)), np.sin(np.radians(60.0))
    assert stats.kstest(views[:, 2], stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    # uniform in the elevation angle itself would fail this test (band much wider in angle than in sin)
    assert stats.kstest(elev, stats.uniform(10.0, 50.0).cdf).pvalue < 1e-3


def test_azimuth_band_uniform_and_the_full_turn_unchanged():
    s = samples(sphere(azimuth_deg=(-60.0, 30.0)), 2000, seed=4)
    views = np.array([viewpoint_direction(p.R_m2c, p.t_m2c) for p in s])
    azim = np.degrees(np.arctan2(views[:, 1], views[:, 0]))         # recovered from the pose alone
    assert azim.min() >= -60.0 - 1e-6 and azim.max() <= 30.0 + 1e-6
    assert stats.kstest(azim, stats.uniform(-60.0, 90.0).cdf).pvalue > 1e-3
    # the default band is the full turn, drawn exactly as before the band existed: the same poses, bit for bit
    a, b = samples(sphere(), 50, seed=5), samples(sphere(azimuth_deg=(-180.0, 180.0)), 50, seed=5)
    rng = np.random.default_rng(5)
    s0, s1 = np.sin(np.deg2rad((-90.0, 90.0)))
    rng.uniform(s0, s1)
    assert a[0].azimuth_rad == rng.uniform(-np.pi, np.pi)         # the first draw's azimuth, by hand
    assert all(np.array_equal(x.R_m2c, y.R_m2c) and np.array_equal(x.t_m2c, y.t_m2c) for x, y in zip(a, b))
    with pytest.raises(PoseSamplingError):
        sphere(azimuth_deg=(30.0, -30.0))


def test_center_distance_and_visibility(full_sphere):
    sampler = sphere()
    u0, v0, u1, v1 = 0.15 * W - 0.5, 0.15 * H - 0.5, 0.85 * W - 0.5, 0.85 * H - 0.5
    for s in full_sphere[:1000]:
        assert is_rotation(s.R_m2c)
        uv = project(s.R_m2c, s.t_m2c, np.zeros((1, 3)))[0]
        np.testing.assert_allclose(uv, s.uv, atol=1e-7)
        assert u0 <= uv[0] <= u1 and v0 <= uv[1] <= v1
        assert 500.0 <= np.linalg.norm(s.t_m2c) <= 1100.0
        np.testing.assert_allclose(np.linalg.norm(s.t_m2c), s.distance_mm, rtol=1e-12)
        assert s.visible_fraction >= sampler.min_visible_fraction
    d = np.array([s.distance_mm for s in full_sphere])
    assert stats.kstest(d, stats.uniform(500.0, 600.0).cdf).pvalue > 1e-3
    uv = np.array([s.uv for s in full_sphere])
    assert stats.kstest(uv[:, 0], stats.uniform(u0, u1 - u0).cdf).pvalue > 1e-3


def test_inplane_is_about_the_ray_and_in_range():
    s = samples(sphere(elevation_deg=(-60.0, 60.0), inplane_deg=(-30.0, 45.0)), 2000, seed=4)
    angles = []
    for p in s:
        ray = p.t_m2c / np.linalg.norm(p.t_m2c)
        # undo the ray alignment with an independent implementation, then read the angle of the model's up axis
        axis = np.cross([0, 0, 1], ray)
        R_ray = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.arccos(ray[2])).as_matrix()
        up = R_ray.T @ p.R_m2c @ np.array([0.0, 0.0, 1.0])
        # with no in-plane rotation model z points to image -y; a rotation by theta turns (0, -1) to
        # (sin theta, -cos theta)
        angles.append(np.arctan2(up[0], -up[1]))
    angles = np.degrees(angles)
    np.testing.assert_allclose(angles, np.degrees([p.inplane_rad for p in s]), atol=1e-6)
    assert angles.min() >= -30.0 - 1e-6 and angles.max() <= 45.0 + 1e-6
    assert stats.kstest(angles, stats.uniform(-30.0, 75.0).cdf).pvalue > 1e-3


def test_visibility_threshold_with_truncation():
    big = box_points((400.0, 300.0, 200.0))
    sampler = SpherePoseSampler(K, W, H, big, distance_mm=(400.0, 600.0), center_window=(0, 0, 1, 1),
                                min_visible_fraction=0.7)
    rng = np.random.default_rng(5)
    fr, tries = [], []
    for _ in range(300):
        s = sampler.sample_detailed(rng)
        ref = ref_visible(s.R_m2c, s.t_m2c, sampler.points)
        assert ref == pytest.approx(s.visible_fraction, abs=1e-12)
        fr.append(ref)
        tries.append(s.tries)
    fr = np.array(fr)
    assert fr.min() >= 0.7
    assert (fr < 1.0).mean() > 0.2  # truncated objects are kept
    assert max(tries) > 1  # some draws were rejected


def test_visible_fraction_reference_random_poses():
    rng = np.random.default_rng(6)
    for _ in range(50):
        R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        t = np.array([rng.uniform(-400, 400), rng.uniform(-300, 300), rng.uniform(100, 900)])
        assert visible_fraction(R, t, K, W, H, PTS) == pytest.approx(ref_visible(R, t, PTS), abs=1e-12)
    # behind the camera: nothing visible
    assert visible_fraction(np.eye(3), np.array([0.0, 0.0, -500.0]), K, W, H, PTS) == 0.0


def test_impossible_settings_raise_naming_them():
    huge = box_points((5000.0, 5000.0, 5000.0))
    sampler = SpherePoseSampler(K, W, H, huge, distance_mm=(3000.0, 3000.0), min_visible_fraction=0.99,
                                max_tries=5)
    with pytest.raises(PoseSamplingError, match=r"min_visible_fraction.*distance_mm"):
        sampler.sample(np.random.default_rng(0))
    with pytest.raises(PoseSamplingError, match="elevation_deg"):
        sphere(elevation_deg=(-100.0, 0.0))
    with pytest.raises(PoseSamplingError, match="center_window"):
        sphere(center_window=(0.5, 0.2, 0.4, 0.8))
    with pytest.raises(PoseSamplingError, match="distance_mm"):
        sphere(distance_mm=(0.0, 10.0))
    with pytest.raises(ValueError, match="model_points"):
        SpherePoseSampler(K, W, H, np.zeros((5, 2)))


def test_deterministic_given_seed():
    a, b = sphere(), sphere()
    ra, rb = np.random.default_rng(11), np.random.default_rng(11)
    for _ in range(20):
        Ra, ta = a.sample(ra)
        Rb, tb = b.sample(rb)
        assert np.array_equal(Ra, Rb) and np.array_equal(ta, tb)
    Rc, _ = a.sample(np.random.default_rng(12))
    assert not np.allclose(Rc, a.sample(np.random.default_rng(11))[0])


def test_from_config_and_subsampling():
    cfg = PoseConfig(elevation_deg=[0.0, 30.0], distance_mm=[800.0, 900.0], center_window=[0.4, 0.4, 0.6, 0.6])
    many = box_points(n=10000)
    s = pose_sampler_from_config(cfg, ".", K, W, H, many, obj_id=1)
    assert isinstance(s, SpherePoseSampler) and len(s.points) == 2000
    assert s.distance_mm == (800.0, 900.0) and s.elevation_deg == (0.0, 30.0)
    p = s.sample_detailed(np.random.default_rng(0))
    assert 800.0 <= p.distance_mm <= 900.0 and 0.0 <= np.degrees(p.elevation_rad) <= 30.0


# -------------------------------------------------------------------------------------------- scene gt


def write_scene_gt(path, poses_by_obj):
    data = {}
    for im_id, (obj_id, R, t) in enumerate(poses_by_obj):
        data[str(im_id)] = [{"cam_R_m2c": R.reshape(9).tolist(), "cam_t_m2c": t.tolist(), "obj_id": obj_id}]
    path.write_text(json.dumps(data))


def real_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        t = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(600, 900)])
        out.append((R, t))
    return out


def test_scene_gt_jitter_bounds_and_membership():
    poses = real_poses(7)
    sampler = SceneGtPoseSampler(poses, jitter_deg=5.0, jitter_mm=10.0)
    rng = np.random.default_rng(0)
    used, angles, shifts = set(), [], []
    for _ in range(2000):
        R, t = sampler.sample(rng)
        assert is_rotation(R)
        # nearest real pose by rotation angle: must be within the jitter, translation within the ball
        ang = [np.degrees(np.arccos(np.clip((np.trace(R @ R0.T) - 1) / 2, -1, 1))) for R0, _ in poses]
        i = int(np.argmin(ang))
        used.add(i)
        angles.append(ang[i])
        shifts.append(np.linalg.norm(t - poses[i][1]))
    angles, shifts = np.array(angles), np.array(shifts)
    assert angles.max() <= 5.0 + 1e-9 and shifts.max() <= 10.0 + 1e-9
    assert used == set(range(7))
    # angle uniform in [0, 5]; radius of a uniform ball: P(r < x) = (x / 10)^3
    assert stats.kstest(angles, stats.uniform(0, 5).cdf).pvalue > 1e-3
    assert stats.kstest(shifts, lambda x: np.clip(x / 10.0, 0, 1) ** 3).pvalue > 1e-3


def test_scene_gt_zero_jitter_returns_real_poses():
    poses = real_poses(3, seed=1)
    sampler = SceneGtPoseSampler(poses, jitter_deg=0.0, jitter_mm=0.0)
    rng = np.random.default_rng(1)
    for _ in range(20):
        R, t = sampler.sample(rng)
        assert any(np.allclose(R, R0, atol=1e-12) and np.allclose(t, t0, atol=1e-12) for R0, t0 in poses)


def test_load_scene_gt_poses_and_config(tmp_path):
    poses = real_poses(6, seed=2)
    path = tmp_path / "scene_gt.json"
    write_scene_gt(path, [(1 if i % 2 == 0 else 5, R, t) for i, (R, t) in enumerate(poses)])
    got = load_scene_gt_poses(path, obj_id=5)
    assert len(got) == 3
    for (R, t), (R0, t0) in zip(got, poses[1::2]):
        np.testing.assert_allclose(R, R0, atol=1e-12)
        np.testing.assert_allclose(t, t0, atol=1e-12)
    assert len(load_scene_gt_poses(path)) == 6
    with pytest.raises(PoseSamplingError, match=r"scene_gt\.json.*obj_id 3"):
        load_scene_gt_poses(path, obj_id=3)

    cfg = PoseConfig(sampler="scene_gt", scene_gt="scene_gt.json", jitter_deg=2.0, jitter_mm=1.0,
                     min_visible_fraction=0.5)
    s = pose_sampler_from_config(cfg, tmp_path, K, W, H, PTS, obj_id=1)
    assert isinstance(s, SceneGtPoseSampler) and len(s) == 3
    assert s.jitter_deg == 2.0 and s.jitter_mm == 1.0 and s.check
    R, t = s.sample(np.random.default_rng(0))
    assert visible_fraction(R, t, K, W, H, PTS) >= 0.5
    with pytest.raises(PoseSamplingError, match="sampler"):
        pose_sampler_from_config(PoseConfig(sampler="grid"), tmp_path, K, W, H, PTS, obj_id=1)


# ---------------------------------------------------------------------------------------------- fusion


def test_camera_rotation_to_pixel_exact():
    rng = np.random.default_rng(7)
    for _ in range(100):
        uv_from = rng.uniform([0, 0], [W, H])
        uv_to = rng.uniform([0, 0], [W, H])
        inplane = rng.uniform(-np.pi, np.pi) if rng.random() < 0.7 else 0.0
        R = camera_rotation_to_pixel(K, uv_from, uv_to, inplane)
        assert is_rotation(R)
        # a point seen at uv_from, at any depth, is seen at uv_to after x' = R x
        depth = rng.uniform(100, 2000)
        X = depth * np.linalg.inv(K) @ np.array([*uv_from, 1.0])
        Xn = R @ X
        np.testing.assert_allclose((K @ Xn)[:2] / Xn[2], uv_to, atol=1e-9)


def test_camera_rotation_inplane_turns_about_target():
    c = np.array([K[0, 2], K[1, 2]])
    R = camera_rotation_to_pixel(K, c, c, np.pi / 2)
    # at the principal point it is the in-plane rotation about the optical axis
    np.testing.assert_allclose(R, inplane_rotation(np.pi / 2), atol=1e-12)


def test_homography_matches_new_pose_projection():
    rng = np.random.default_rng(8)
    sampler = sphere()
    for _ in range(30):
        R_m2c, t_m2c = sampler.sample(rng)
        uv_old = project(R_m2c, t_m2c, PTS)
        center = project(R_m2c, t_m2c, np.zeros((1, 3)))[0]
        R = camera_rotation_to_pixel(K, center, rng.uniform([50, 50], [W - 50, H - 50]), rng.uniform(-3, 3))
        uv_new = project(R @ R_m2c, R @ t_m2c, PTS)
        Hm = homography_from_rotation(K, R)
        h = np.c_[uv_old, np.ones(len(uv_old))] @ Hm.T
        np.testing.assert_allclose(h[:, :2] / h[:, 2:], uv_new, atol=1e-6)
        # cv2's own point transform agrees
        np.testing.assert_allclose(cv2.perspectiveTransform(uv_old[None], Hm)[0], uv_new, atol=1e-6)


def test_real_mesh_default_config(shared_data):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(shared_data / "lm_models" / "ape" / "textured.obj", process=False, maintain_order=True,
                        force="mesh")
    pts = np.asarray(mesh.vertices) * 1000.0
    s = pose_sampler_from_config(PoseConfig(), ".", K, W, H, pts, obj_id=1)
    rng = np.random.default_rng(0)
    for _ in range(200):
        R, t = s.sample(rng)
        assert ref_visible(R, t, pts) >= 0.7 - 0.01  # all vertices vs the 2000-vertex subsample
