"""FPS keypoints against a plain-loop reference of the rule of docs/design.md
(Poses and keypoints), on random, tied and real point sets."""
import json

import numpy as np
import pytest

from datagen.keypoints import bbox_center, farthest_point_sampling, keypoints_json, object_keypoints


def fps_reference(points, num):
    """The FPS of docs/design.md, written as plainly as possible: lists and loops, no numpy vectorisation."""
    pts = [tuple(float(c) for c in p) for p in points]
    lo = [min(p[k] for p in pts) for k in range(3)]
    hi = [max(p[k] for p in pts) for k in range(3)]
    members = [tuple((lo[k] + hi[k]) / 2.0 for k in range(3))]

    def sq(a, b):
        dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
        return dx * dx + dy * dy + dz * dz

    picked = []
    for _ in range(num):
        best_i, best_d = -1, -1.0
        for i, p in enumerate(pts):
            d = min(sq(p, m) for m in members)
            if d > best_d:  # strict: the lowest index wins ties
                best_i, best_d = i, d
        picked.append(pts[best_i])
        members.append(pts[best_i])
    return np.array(picked, dtype=np.float64).reshape(num, 3)


def fps_reference_fast(points, num):
    """Same rule, incremental nearest distances (still plain loops), for the real meshes' thousands of vertices."""
    pts = [tuple(float(c) for c in p) for p in points]
    c = tuple((min(p[k] for p in pts) + max(p[k] for p in pts)) / 2.0 for k in range(3))

    def sq(a, b):
        dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
        return dx * dx + dy * dy + dz * dz

    near = [sq(p, c) for p in pts]
    picked = []
    for _ in range(num):
        best_i = 0
        for i in range(1, len(pts)):
            if near[i] > near[best_i]:
                best_i = i
        q = pts[best_i]
        picked.append(q)
        near = [min(n, sq(p, q)) for n, p in zip(near, pts)]
    return np.array(picked, dtype=np.float64).reshape(num, 3)


def test_golden_rectangle_with_ties():
    # centre (5, 2, 0); the four corners tie at first, then pairwise: the lowest-index rule fixes the order
    pts = np.array([[0, 0, 0], [10, 0, 0], [0, 4, 0], [10, 4, 0], [5, 2, 0]], float)
    got = farthest_point_sampling(pts, 4)
    np.testing.assert_array_equal(got, pts[[0, 1, 2, 3]])
    kp = object_keypoints(pts, num_fps=4)
    np.testing.assert_array_equal(kp[-1], [5, 2, 0])


@pytest.mark.parametrize("seed", range(6))
def test_matches_reference_on_random_clouds(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(int(rng.integers(20, 120)), 3)) * rng.uniform(1, 100, size=3)
    for num in (1, 8, 15):
        np.testing.assert_array_equal(farthest_point_sampling(pts, num), fps_reference(pts, num))


@pytest.mark.parametrize("seed", range(4))
def test_matches_reference_with_duplicates(seed):
    rng = np.random.default_rng(100 + seed)
    base = np.round(rng.uniform(-50, 50, size=(25, 3)))
    pts = np.concatenate([base, base[rng.permutation(25)[:10]], base[:5]])  # duplicated points
    pts = pts[rng.permutation(len(pts))]
    for num in (8, 20, 25):
        np.testing.assert_array_equal(farthest_point_sampling(pts, num), fps_reference(pts, num))


def test_matches_reference_on_grid_ties():
    g = np.arange(4, dtype=float) * 7.0  # 4x4x4 grid: all corners tie, then many more ties
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    for order in (np.arange(len(pts)), np.random.default_rng(3).permutation(len(pts))):
        got = farthest_point_sampling(pts[order], 30)
        np.testing.assert_array_equal(got, fps_reference(pts[order], 30))
    # ties resolved by index: the first pick of the unpermuted grid is its first corner
    np.testing.assert_array_equal(farthest_point_sampling(pts, 1)[0], [0, 0, 0])


@pytest.mark.parametrize("name", ["ape", "glue"])
def test_matches_reference_on_linemod_vertices(shared_data, name):
    from datagen.models.mesh import load_mesh
    mesh = load_mesh(shared_data / "lm_models" / name / "textured.obj", units="m")
    got = farthest_point_sampling(mesh.vertices, 8)
    np.testing.assert_array_equal(got, fps_reference_fast(mesh.vertices, 8))
    # every pick is one of the mesh's own vertices, and all picks are distinct
    idx = [int(np.flatnonzero((mesh.vertices == p).all(axis=1))[0]) for p in got]
    assert len(set(idx)) == 8
    # FPS spreads out: the picks are far apart relative to the object size
    d = np.linalg.norm(got[:, None] - got[None], axis=2)[np.triu_indices(8, 1)]
    assert d.min() > 0.2 * mesh.diameter


def test_reference_fast_agrees_with_reference():
    pts = np.random.default_rng(9).integers(0, 5, size=(60, 3)).astype(float)
    np.testing.assert_array_equal(fps_reference_fast(pts, 12), fps_reference(pts, 12))


def test_deterministic_and_input_untouched():
    pts = np.random.default_rng(1).uniform(size=(500, 3))
    before = pts.copy()
    a = farthest_point_sampling(pts, 8)
    b = farthest_point_sampling(pts.astype(np.float32).astype(np.float64), 8)
    np.testing.assert_array_equal(a, farthest_point_sampling(pts, 8))
    np.testing.assert_array_equal(pts, before)
    assert a.dtype == np.float64 and a.shape == (8, 3)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_center_comes_last_and_is_not_an_fps_pick():
    pts = np.random.default_rng(2).uniform(-30, 70, size=(200, 3))
    kp = object_keypoints(pts)
    assert kp.shape == (9, 3)
    center = (pts.min(0) + pts.max(0)) / 2
    np.testing.assert_array_equal(kp[-1], center)
    np.testing.assert_array_equal(kp[:8], farthest_point_sampling(pts, 8))
    np.testing.assert_array_equal(bbox_center(pts), center)
    assert not (np.linalg.norm(kp[:8] - center, axis=1) == 0).any()
    no_c = object_keypoints(pts, num_fps=5, include_center=False)
    np.testing.assert_array_equal(no_c, farthest_point_sampling(pts, 5))


def test_keypoints_json():
    pts = np.random.default_rng(4).uniform(size=(50, 3)) * 100
    j = keypoints_json(pts, num_fps=6)
    assert set(j) == {"fps", "center", "units"} and j["units"] == "mm"
    np.testing.assert_array_equal(np.array(j["fps"]), farthest_point_sampling(pts, 6))
    np.testing.assert_array_equal(np.array(j["center"]), bbox_center(pts))
    back = json.loads(json.dumps(j))
    assert back == j
    assert keypoints_json(pts, num_fps=3, include_center=False)["center"] is None


def test_more_picks_than_distinct_points():
    # 4 distinct points (plus duplicates); none at the centre: 4 picks work, a 5th would repeat a member
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 0]], float)
    got = farthest_point_sampling(pts, 4)
    assert len(np.unique(got, axis=0)) == 4
    np.testing.assert_array_equal(got, fps_reference(pts, 4))
    with pytest.raises(ValueError, match="only 4 of the 6 points are distinct"):
        farthest_point_sampling(pts, 5)
    # a point at the bounding-box centre is already in the set and is never picked
    with pytest.raises(ValueError, match="only 2 of the 3"):
        farthest_point_sampling(np.array([[0, 0, 0], [2, 2, 2], [1, 1, 1]], float), 3)


def test_zero_picks_and_bad_input():
    pts = np.random.default_rng(5).uniform(size=(10, 3))
    assert farthest_point_sampling(pts, 0).shape == (0, 3)
    assert object_keypoints(pts, num_fps=0).shape == (1, 3)
    with pytest.raises(ValueError, match="num must be >= 0"):
        farthest_point_sampling(pts, -1)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        farthest_point_sampling(pts[:, :2], 2)
    with pytest.raises(ValueError, match="empty"):
        farthest_point_sampling(np.zeros((0, 3)), 2)
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        farthest_point_sampling(bad, 2)
