"""The shipped demo objects: loadable, LINEMOD-sized, watertight, reproducible and not symmetric."""
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from datagen.models.assets import DEMO_OBJECTS, TEXTURE_SIZE, build_object, grid_surface, make_demo_assets
from datagen.models.mesh import diameter, load_mesh

ASSETS = Path(__file__).resolve().parents[1] / "assets"


def shipped(obj):
    return ASSETS / "objects" / f"{obj.stem}.obj"


@pytest.fixture(scope="module")
def meshes():
    return {o.name: load_mesh(shipped(o), units="mm") for o in DEMO_OBJECTS}


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("assets")
    paths = make_demo_assets(out)
    return out, paths


def symmetry_distances(vertices):
    """Mean nearest-neighbour distance (ADD-S style) between the vertices moved by each candidate symmetry and
    the original vertices, over the diameter. Candidates about the centroid and the principal axes e_k:
    180-degree rotations about e_k, mirrors in the planes normal to e_k, and the point reflection."""
    x = vertices - vertices.mean(axis=0)
    _, _, axes = np.linalg.svd(x, full_matrices=False)
    tree = cKDTree(x)
    diam = diameter(vertices)
    out = {}
    for k, e in enumerate(axes):
        mirror = np.eye(3) - 2.0 * np.outer(e, e)
        out[f"mirror_e{k}"] = tree.query(x @ mirror.T)[0].mean() / diam
        out[f"rot180_e{k}"] = tree.query(x @ (-mirror).T)[0].mean() / diam
    out["inversion"] = tree.query(-x)[0].mean() / diam
    return out


def test_all_shipped_and_described():
    assert 2 <= len(DEMO_OBJECTS) <= 3
    assert [o.obj_id for o in DEMO_OBJECTS] == list(range(1, len(DEMO_OBJECTS) + 1))
    readme = (ASSETS / "README.md").read_text()
    total = 0
    for o in DEMO_OBJECTS:
        obj = shipped(o)
        assert obj.name.startswith(f"demo_{o.obj_id:02d}_")
        for p in (obj, obj.with_suffix(".mtl"), obj.with_suffix(".png")):
            assert p.is_file(), p
            total += p.stat().st_size
        mtl = obj.with_suffix(".mtl").read_text()
        assert f"map_Kd {o.stem}.png" in mtl and "\nTr " not in mtl
        assert f"objects/{o.stem}.obj" in readme
    assert total < 4_000_000  # small enough to commit


@pytest.mark.parametrize("obj", DEMO_OBJECTS, ids=lambda o: o.name)
def test_shipped_object_loads_textured_and_sized(meshes, obj):
    import pyrender
    mesh = meshes[obj.name]
    assert 5000 <= len(mesh.faces) <= 20000
    assert 100.0 <= mesh.diameter <= 250.0
    assert mesh.diameter == pytest.approx(obj.diameter_mm, abs=1e-3)
    centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    np.testing.assert_allclose(centre, 0.0, atol=1e-4)  # BOP lm frame: origin at the bounding-box centre
    assert mesh.texture.shape == (TEXTURE_SIZE, TEXTURE_SIZE, 3)
    assert mesh.render.visual.kind == "texture"
    assert not pyrender.Mesh.from_trimesh(mesh.render).is_transparent
    # the texture carries appearance cues: many colours, spread over the hue circle
    colours = np.unique(mesh.texture.reshape(-1, 3) // 32, axis=0)
    assert len(colours) > 40
    # the surface the texture is sampled on differs from place to place: colours at the vertices vary
    from datagen.models.mesh import sample_texture
    assert sample_texture(mesh.texture, mesh.uv).std(axis=0).min() > 0.08


@pytest.mark.parametrize("obj", DEMO_OBJECTS, ids=lambda o: o.name)
def test_shipped_object_is_watertight(meshes, obj):
    mesh = meshes[obj.name]
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0  # outward normals
    assert len(trimesh.graph.connected_components(tm.face_adjacency, min_len=1)) == 1
    assert tm.euler_number == 2  # one genus-0 surface
    # no degenerate triangles
    assert tm.area_faces.min() > 1e-4


@pytest.mark.parametrize("obj", DEMO_OBJECTS, ids=lambda o: o.name)
def test_regenerated_identical_to_shipped(meshes, regenerated, obj):
    out, paths = regenerated
    assert paths[obj.obj_id - 1] == out / "objects" / f"{obj.stem}.obj"
    fresh = load_mesh(paths[obj.obj_id - 1], units="mm")
    ship = meshes[obj.name]
    np.testing.assert_array_equal(fresh.vertices, ship.vertices)
    np.testing.assert_array_equal(fresh.faces, ship.faces)
    np.testing.assert_array_equal(fresh.uv, ship.uv)
    np.testing.assert_array_equal(fresh.texture, ship.texture)
    np.testing.assert_array_equal(fresh.render.visual.uv, ship.render.visual.uv)
    # the in-memory build is what the file holds
    geom = build_object(obj)
    np.testing.assert_array_equal(geom.vertices, ship.vertices)
    np.testing.assert_array_equal(geom.texture, ship.texture)
    assert (out / "README.md").read_text() == (ASSETS / "README.md").read_text()


@pytest.mark.parametrize("obj", DEMO_OBJECTS, ids=lambda o: o.name)
def test_not_symmetric(meshes, obj):
    scores = symmetry_distances(meshes[obj.name].vertices)
    assert min(scores.values()) > 0.05, scores


def test_symmetry_check_detects_symmetric_shapes():
    # the same grid construction without the asymmetric terms: an ellipsoid and a surface of revolution
    th = np.pi * (np.arange(40) + 1.0) / 41.0
    ph = 2 * np.pi * np.arange(60) / 60
    d = np.stack([np.outer(np.sin(th), np.cos(ph)), np.outer(np.sin(th), np.sin(ph)),
                  np.outer(np.cos(th), np.ones(60))], axis=-1)
    ell = d * [60.0, 45.0, 30.0]
    v, _, _, _ = grid_surface(ell, np.array([0, 0, 30.0]), np.array([0, 0, -30.0]))
    assert max(symmetry_distances(v).values()) < 0.01
    # a pear (surface of revolution, fat at one end): its axis rotation and axial mirrors are symmetries
    r = (1.0 + 0.5 * np.cos(th))[:, None, None]
    pear = d * r * [40.0, 40.0, 60.0]
    v, _, _, _ = grid_surface(pear, np.array([0, 0, 90.0]), np.array([0, 0, -30.0]))  # r(0) = 1.5, r(pi) = 0.5
    s = symmetry_distances(v)
    assert sum(val < 0.01 for val in s.values()) >= 3  # rotation about the axis + the two axial mirrors
    assert s["inversion"] > 0.05  # but it is not centrally symmetric


def test_grid_surface_counts_and_seam():
    a = 2 * np.pi * np.arange(7) / 7
    z = np.linspace(2, -2, 5)
    rings = np.stack(np.broadcast_arrays(np.cos(a)[None], np.sin(a)[None], z[:, None]), axis=-1)
    rings = rings + np.random.default_rng(0).normal(size=rings.shape) * 0.01
    v, f, uv, fuv = grid_surface(rings, np.array([0, 0, 3.0]), np.array([0, 0, -3.0]))
    assert v.shape == (5 * 7 + 2, 3) and f.shape == (2 * 7 * 5, 3) and fuv.shape == f.shape
    assert uv.shape == (5 * 8 + 2 * 7, 2) and fuv.max() < len(uv)
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.volume > 0
    # corners of one face index consistent UVs: no face spans the seam from u = 1 back to u = 0
    assert (np.ptp(uv[fuv][:, :, 0], axis=1) <= 1.0 / 7 + 1e-12).all()
