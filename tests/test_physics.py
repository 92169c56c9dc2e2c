"""datagen.scene.physics: dropped bodies come to rest on the plane or on each other without interpenetrating (checked
from the poses and the meshes alone by tests/physics_reference.py, not from the simulator's report), inside
the bin; the same generator gives the same poses; on_surface poses rest exactly on z = 0 without overlap;
convex decompositions are cached by mesh content."""
import numpy as np
import pytest
import trimesh
from gen_fixture import OBJECTS
from physics_reference import penetration_depth, transform

from datagen.models.mesh import load_mesh
from datagen.scene import physics

REST_MM = 3.0          # a body at rest touches the plane or another body within this (the hulls' margin)
PEN_MM = 2.0           # the deepest overlap allowed between two bodies or with the plane


@pytest.fixture(scope="module")
def meshes():
    return {o["id"]: load_mesh(o["mesh"], units="mm") for o in OBJECTS if o["id"] in (1, 3)}


@pytest.fixture(scope="module")
def bodies(meshes, tmp_path_factory):
    cache = tmp_path_factory.mktemp("collision")
    return [physics.Body(i, physics.convex_decomposition(m.vertices, m.faces, cache, f"obj_{i:06d}"), m.vertices,
                         m.faces) for i, m in meshes.items()]


def _gap_to_others(k, poses, meshes, keys) -> float:
    """The smallest distance (mm) from body k's vertices to another body's vertices: about 0 when they touch."""
    from scipy.spatial import cKDTree
    mine = transform(meshes[keys[k]].vertices, *poses[k])
    gaps = [cKDTree(transform(meshes[keys[j]].vertices, *poses[j])).query(mine)[0].min()
            for j in range(len(poses)) if j != k]
    return min(gaps) if gaps else np.inf


def test_dropped_bodies_rest_supported_inside_the_bin_without_overlap(meshes, bodies):
    world = physics.World()
    scene = bodies * 2                                  # two of each: bodies also rest on each other
    keys = [b.key for b in scene]
    for seed in range(3):
        res = world.drop(scene, np.random.default_rng(seed), area_mm=320.0, bin_mm=(320.0, 150.0))
        assert res.at_rest and res.inside and res.penetration_mm < PEN_MM, res.record()
        for k, (R, t) in enumerate(res.poses):
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
            v = transform(meshes[keys[k]].vertices, R, t)
            assert v[:, 2].min() > -PEN_MM                                   # not into the plane
            assert np.abs(v[:, :2]).max() < 160.0 + 1.0                      # inside the bin's walls
            # supported: on the plane, or touching another body (nothing floats)
            assert v[:, 2].min() < REST_MM or _gap_to_others(k, res.poses, meshes, keys) < REST_MM, (seed, k)
            for j in range(k + 1, len(res.poses)):
                for a, b in ((k, j), (j, k)):
                    d = penetration_depth(meshes[keys[a]].vertices, meshes[keys[a]].faces, res.poses[a],
                                          meshes[keys[b]].vertices, res.poses[b])
                    assert d < PEN_MM, (seed, a, b, d)
    world.close()


def test_the_same_generator_gives_the_same_poses_in_another_world(bodies):
    a = physics.World()
    b = physics.World()
    pa = a.drop(bodies, np.random.default_rng(9), area_mm=300.0).poses
    b.drop(bodies * 2, np.random.default_rng(1), area_mm=300.0)          # another scene first
    pb = b.drop(bodies, np.random.default_rng(9), area_mm=300.0).poses
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(pa, pb))
    a.close()
    b.close()


@pytest.mark.parametrize("upright", [False, True])
def test_on_surface_poses_rest_on_the_plane_without_overlap(bodies, upright):
    scene = bodies * 3
    poses = physics.place_on_surface(scene, np.random.default_rng(4), area_mm=600.0, upright=upright)
    foot = []
    for b, (R, t) in zip(scene, poses):
        v = transform(b.vertices, R, t)
        assert v[:, 2].min() == pytest.approx(0.0, abs=1e-6)
        if upright:                                                           # the mesh's z stays up
            assert np.allclose(R[:, 2], [0, 0, 1], atol=1e-12)
        else:                                                                 # one of trimesh's stable poses
            T, _ = physics.stable_poses(b.vertices, b.faces)
            assert any(np.allclose(R[2], Ts[2, :3], atol=1e-9) for Ts in T)
        c = (v[:, :2].max(0) + v[:, :2].min(0)) / 2
        foot.append((c, np.linalg.norm(v[:, :2] - c, axis=1).max()))
    for i in range(len(foot)):
        for j in range(i + 1, len(foot)):
            assert np.linalg.norm(foot[i][0] - foot[j][0]) > foot[i][1] + foot[j][1]


def test_convex_decomposition_is_cached_by_content(meshes, tmp_path, monkeypatch):
    m = meshes[1]
    first = physics.convex_decomposition(m.vertices, m.faces, tmp_path, "obj_000001")
    parts = trimesh.load(first, force="mesh", process=False)
    assert parts.bounds[1].max() < 1.0                                  # metres: the object is ~0.1 m across
    ext_mm = m.vertices.max(0) - m.vertices.min(0)
    assert np.allclose(parts.extents * 1000.0, ext_mm, rtol=0.1)        # it covers the mesh
    calls = []
    monkeypatch.setattr(physics, "_pybullet", lambda: calls.append(1))
    assert physics.convex_decomposition(m.vertices, m.faces, tmp_path, "obj_000001") == first and not calls
    moved = m.vertices + [1.0, 0.0, 0.0]
    with pytest.raises(AttributeError):                                 # another mesh: decomposed again
        physics.convex_decomposition(moved, m.faces, tmp_path, "obj_000001")
    assert calls


def test_the_simulator_prints_nothing():
    """pybullet prints a build banner from C at import; library code prints nothing (a fresh process, where the
    import happens)."""
    import subprocess
    import sys
    code = "from datagen.scene import physics; physics.World().close(); print('ok')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "ok\n" and r.stderr == "", (r.stdout, r.stderr)
