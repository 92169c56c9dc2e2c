"""The physics cameras' view checks with a skewed camera matrix: the view cone against a brute-force projection,
and sample_camera's views against the full K (skew included)."""

import numpy as np

from datagen.config.pipeline import ViewConfig
from datagen.geometry import project_points
from datagen.scene.physics_scene import sample_camera, view_cone_deg, views_see

W, H = 640, 480
K_SKEW = np.array([[572.4, 0.4 * 572.4, 200.0], [0.0, 573.6, 250.0], [0.0, 0.0, 1.0]])   # the left edge nearest


def _inside_image(uv: np.ndarray) -> np.ndarray:
    return (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)


def _ring(angle_deg: float, n: int = 3600) -> np.ndarray:
    """Unit directions at ``angle_deg`` from the optical axis, all around it (camera frame)."""
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    a = np.radians(angle_deg)
    return np.stack([np.sin(a) * np.cos(phi), np.sin(a) * np.sin(phi), np.full(n, np.cos(a))], axis=1)


def _project(dirs: np.ndarray, K: np.ndarray) -> np.ndarray:
    return project_points(dirs, np.eye(3), np.zeros(3), K)


def test_the_view_cone_is_the_largest_the_skewed_image_holds():
    cone = view_cone_deg(K_SKEW, W, H)
    assert _inside_image(_project(_ring(cone - 1e-4), K_SKEW)).all()
    assert not _inside_image(_project(_ring(cone + 1e-2), K_SKEW)).all()


def test_without_skew_the_cone_is_the_nearest_edge_angle():
    K = K_SKEW.copy()
    K[0, 1] = 0.0
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    nearest = min(np.arctan((cx + 0.5) / fx), np.arctan((W - 0.5 - cx) / fx), np.arctan((cy + 0.5) / fy),
                  np.arctan((H - 0.5 - cy) / fy))
    assert abs(view_cone_deg(K, W, H) - np.degrees(nearest)) < 1e-9


def test_sampled_views_hold_every_point_with_the_skew():
    rng = np.random.default_rng(3)
    cam = ViewConfig(distance_mm=[500.0, 800.0], elevation_deg=[20.0, 85.0], lookat_jitter_mm=20.0)
    centroid = np.array([0.0, 0.0, 40.0])
    points = centroid + rng.uniform(-160.0, 160.0, size=(200, 3)) * [1.0, 1.0, 0.3]
    sees, _ = views_see(points, centroid, cam, view_cone_deg(K_SKEW, W, H))
    assert sees
    for _ in range(200):
        R, t = sample_camera(rng, cam, centroid, points, K_SKEW, (W, H))
        assert _inside_image(project_points(points, R, t, K_SKEW)).all()
