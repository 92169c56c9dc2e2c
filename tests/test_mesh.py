"""Mesh loading (real LINEMOD OBJs and hand-made files), models_info entries and BOP model PLYs."""
import logging
import struct

import numpy as np
import pytest
import trimesh
import yaml
from PIL import Image
from scipy.spatial.distance import pdist

from datagen.models.mesh import Mesh, MeshError, diameter, load_mesh, sample_texture
from datagen.models.model_files import mesh_vertex_colors, models_info_entry, write_bop_ply

LM = {"ape": (1, 5841, 102.0987), "glue": (11, 7479, 175.8893)}  # BOP id, vertex count, diameter (mm)


def raw_obj_vertices(path):
    """(N, 6) x y z r g b straight from the ``v`` lines, an independent reader of the file."""
    rows = [line.split()[1:] for line in open(path) if line.startswith("v ")]
    return np.array(rows, dtype=np.float64)


@pytest.fixture(scope="module")
def lm(shared_data):
    root = shared_data / "lm_models"
    return {name: load_mesh(root / name / "textured.obj", units="m", texture=root / name / "texture_map.png")
            for name in LM}


@pytest.fixture(scope="module")
def lm_info(shared_data):
    return yaml.safe_load((shared_data / "lm_models" / "models_info_linemod_mm.yml").read_text())


# ------------------------------------------------------------------------------------------- LINEMOD


@pytest.mark.parametrize("name", list(LM))
def test_linemod_vertices_are_the_files_own(lm, shared_data, name):
    _, count, _ = LM[name]
    mesh = lm[name]
    raw = raw_obj_vertices(shared_data / "lm_models" / name / "textured.obj")
    assert mesh.vertices.shape == (count, 3) and len(raw) == count
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    np.testing.assert_allclose(mesh.vertices, raw[:, :3] * 1000.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(mesh.vertex_colors, raw[:, 3:6], atol=1e-6)
    assert mesh.vertex_colors.dtype == np.float32
    assert mesh.units_in_file == "m"
    n_faces = sum(1 for line in open(shared_data / "lm_models" / name / "textured.obj") if line.startswith("f "))
    assert mesh.faces.shape == (n_faces, 3)


@pytest.mark.parametrize("name", list(LM))
def test_linemod_against_reference_models_info(lm, lm_info, name):
    obj_id, _, ref_diam = LM[name]
    mesh = lm[name]
    assert abs(mesh.diameter - ref_diam) < 0.01
    ref = lm_info[obj_id]
    entry = models_info_entry(mesh)
    assert abs(entry["diameter"] - ref["diameter"]) < 0.01
    for key in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
        assert abs(entry[key] - ref[key]) < 0.01, key
    assert "symmetries_discrete" not in entry and "symmetries_continuous" not in entry


@pytest.mark.parametrize("name", list(LM))
def test_linemod_render_mesh_is_textured_and_opaque(lm, name):
    import pyrender
    mesh = lm[name]
    r = mesh.render
    assert r.visual.kind == "texture" and len(r.visual.uv) == len(r.vertices) > len(mesh.vertices)
    # the seam-split render mesh is the same surface, face for face, in mm
    np.testing.assert_allclose(r.vertices[r.faces], mesh.vertices[mesh.faces], atol=1e-9)
    assert mesh.texture.shape == (1024, 1024, 3) and mesh.texture.dtype == np.uint8
    assert r.visual.material.image.mode == "RGB" and r.visual.material.diffuse[3] == 255
    assert not pyrender.Mesh.from_trimesh(r).is_transparent


@pytest.mark.parametrize("name", list(LM))
def test_linemod_texture_matches_vertex_colours(lm, name):
    # the LINEMOD texture was baked from the vertex colours: sampling it at each vertex's UV must give them
    # back, which pins the UV convention (v up, pixel centres) of sample_texture
    mesh = lm[name]
    err = np.abs(sample_texture(mesh.texture, mesh.uv) - mesh.vertex_colors)
    assert np.median(err) < 0.01
    flipped = np.abs(sample_texture(mesh.texture[::-1], mesh.uv) - mesh.vertex_colors)
    assert np.median(flipped) > 5 * np.median(err)


def test_linemod_loads_fast_and_without_texture(shared_data):
    import time
    t0 = time.perf_counter()
    mesh = load_mesh(shared_data / "lm_models" / "ape" / "textured.obj", units="m")
    elapsed = time.perf_counter() - t0
    logging.getLogger(__name__).info("ape load %.3f s", elapsed)
    # no map_Kd and no texture argument: the render mesh carries the vertex colours, unsplit
    assert mesh.texture is None and mesh.render.visual.kind == "vertex"
    assert len(mesh.render.vertices) == 5841
    np.testing.assert_array_equal(mesh.render.visual.vertex_colors[:, 3], 255)


def test_unit_guess_warns(shared_data, caplog, tmp_path):
    path = shared_data / "lm_models" / "ape" / "textured.obj"
    with caplog.at_level(logging.WARNING, logger="datagen.models.mesh"):
        mesh = load_mesh(path)
    assert mesh.units_in_file == "m"
    assert abs(mesh.diameter - LM["ape"][2]) < 0.01
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(str(path) in m and "'m'" in m for m in msgs)
    caplog.clear()
    small = write_tetra_obj(tmp_path, scale=50.0)
    with caplog.at_level(logging.WARNING, logger="datagen.models.mesh"):
        assert load_mesh(small).units_in_file == "mm"
    assert any(str(small) in r.getMessage() and "'mm'" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="datagen.models.mesh"):
        load_mesh(small, units="mm")
    assert not caplog.records


# ------------------------------------------------------------------------------------- hand-made files

TETRA = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TETRA_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def write_tetra_obj(d, scale=1.0, mtl=None, colors=False, name="tetra"):
    """A tetrahedron with per-corner UVs (so it has a UV seam: 4 vertices, 12 corners)."""
    lines = []
    if mtl is not None:
        (d / f"{name}.mtl").write_text(mtl)
        lines.append(f"mtllib {name}.mtl")
    for i, v in enumerate(TETRA * scale):
        c = f" {0.1 * i:.1f} 0.5 {1 - 0.2 * i:.1f}" if colors else ""
        lines.append(f"v {v[0]} {v[1]} {v[2]}{c}")
    uvs = [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)]
    for u in uvs * 3:
        lines.append(f"vt {u[0]} {u[1]}")
    if mtl is not None:
        lines.append("usemtl mat0")
    for k, f in enumerate(TETRA_FACES):
        t = [3 * k + 1, 3 * k + 2, 3 * k + 3]
        lines.append("f " + " ".join(f"{a + 1}/{((b - 1) % 4) + 1 + 4 * (k % 3)}" for a, b in zip(f, t)))
    p = d / f"{name}.obj"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_transparent_mtl_still_renders_opaque(tmp_path):
    import pyrender
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[..., 3] = 0  # fully transparent texture pixels
    Image.fromarray(rgba, "RGBA").save(tmp_path / "tex.png")
    mtl = "newmtl mat0\nKa 0.2 0.2 0.2\nKd 1.0 1.0 1.0\nTr 1.000000\nd 0.0\nillum 2\nmap_Kd tex.png\n"
    mesh = load_mesh(write_tetra_obj(tmp_path, scale=100.0, mtl=mtl), units="mm")
    assert mesh.texture.shape == (8, 8, 3) and (mesh.texture[..., 0] == 200).all()
    mat = mesh.render.visual.material
    assert mat.image.mode == "RGB" and mat.diffuse[3] == 255
    assert "tr" not in getattr(mat, "kwargs", {}) and "d" not in getattr(mat, "kwargs", {})
    pm = pyrender.Mesh.from_trimesh(mesh.render)
    assert not pm.is_transparent
    assert pm.primitives[0].material.baseColorFactor[3] == 1.0


def test_texture_argument_attaches_to_uvs(tmp_path):
    img = np.zeros((4, 4, 3), np.uint8)
    img[:2, :2] = [255, 0, 0]      # top-left quadrant: UV (0.25, 0.75)
    img[:2, 2:] = [0, 255, 0]      # top-right: (0.75, 0.75)
    img[2:, :2] = [0, 0, 255]      # bottom-left: (0.25, 0.25)
    img[2:, 2:] = [255, 255, 0]    # bottom-right: (0.75, 0.25)
    Image.fromarray(img).save(tmp_path / "quad.png")
    mtl = "newmtl mat0\nKd 1 1 1\nTr 1.0\n"
    obj = write_tetra_obj(tmp_path, scale=100.0, mtl=mtl)
    plain = load_mesh(obj, units="mm")
    assert plain.texture is None
    mesh = load_mesh(obj, units="mm", texture=tmp_path / "quad.png")
    np.testing.assert_array_equal(mesh.texture, img)
    r = mesh.render
    assert r.visual.kind == "texture" and len(r.vertices) == 12 and len(mesh.vertices) == 4
    np.testing.assert_allclose(r.vertices[r.faces], mesh.vertices[mesh.faces])
    # every corner's UV lies at a quadrant centre and samples that quadrant's colour exactly
    got = sample_texture(mesh.texture, r.visual.uv)
    quad = {(0.25, 0.75): [1, 0, 0], (0.75, 0.75): [0, 1, 0], (0.25, 0.25): [0, 0, 1], (0.75, 0.25): [1, 1, 0]}
    for uv, c in zip(r.visual.uv, got):
        np.testing.assert_allclose(c, quad[(round(uv[0], 2), round(uv[1], 2))], atol=1e-6)
    with pytest.raises(MeshError, match="no UV coordinates"):
        load_mesh(write_ply(tmp_path / "nouv.ply"), units="mm", texture=tmp_path / "quad.png")
    with pytest.raises(MeshError, match="missing.png"):
        load_mesh(obj, units="mm", texture=tmp_path / "missing.png")


def test_obj_vertex_colours_0_255(tmp_path):
    p = tmp_path / "c.obj"
    p.write_text("v 0 0 0 255 0 0\nv 100 0 0 0 255 0\nv 0 100 0 0 0 255\nv 0 0 100 51 51 51\n"
                 "f 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    mesh = load_mesh(p, units="mm")
    np.testing.assert_allclose(mesh.vertex_colors, [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.2, 0.2]], atol=1e-6)
    assert mesh.render.visual.kind == "vertex"


def write_ply(path, verts=TETRA * 100, faces=TETRA_FACES, colors=None):
    head = ["ply", "format ascii 1.0", f"element vertex {len(verts)}",
            "property float x", "property float y", "property float z"]
    if colors is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(str(x) for x in v) + ("" if colors is None else " " + " ".join(str(int(c)) for c in colors[i]))
            for i, v in enumerate(verts)]
    rows += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    path.write_text("\n".join(head + rows) + "\n")
    return path


def test_ply_with_colours_and_with_uv_texture(tmp_path):
    cols = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]])
    mesh = load_mesh(write_ply(tmp_path / "c.ply", colors=cols), units="mm")
    np.testing.assert_array_equal(mesh.vertices, TETRA * 100)
    np.testing.assert_array_equal(mesh.faces, TETRA_FACES)
    np.testing.assert_allclose(mesh.vertex_colors, cols / 255.0, atol=1e-6)
    Image.fromarray(np.full((4, 4, 3), [10, 200, 30], np.uint8)).save(tmp_path / "t.png")
    head = ["ply", "format ascii 1.0", "comment TextureFile t.png", "element vertex 4", "property float x",
            "property float y", "property float z", "property float texture_u", "property float texture_v",
            "element face 4", "property list uchar int vertex_indices", "end_header"]
    rows = [f"{v[0]} {v[1]} {v[2]} {0.25 + 0.5 * (i % 2)} {0.25 + 0.5 * (i // 2)}" for i, v in enumerate(TETRA)]
    rows += ["3 " + " ".join(map(str, f)) for f in TETRA_FACES]
    (tmp_path / "uv.ply").write_text("\n".join(head + rows) + "\n")
    tex = load_mesh(tmp_path / "uv.ply", units="m")
    np.testing.assert_allclose(tex.vertices, TETRA * 1000)
    assert tex.uv.shape == (4, 2) and tex.texture.shape == (4, 4, 3)
    assert tex.render.visual.kind == "texture"


# ----------------------------------------------------------------------------------------- diameter


def test_diameter_exact_against_all_pairs():
    rng = np.random.default_rng(0)
    for pts in (rng.normal(size=(400, 3)) * [30, 10, 5], rng.uniform(size=(50, 3))):
        assert diameter(pts) == pytest.approx(pdist(pts).max(), abs=1e-12)
    planar = np.c_[rng.uniform(size=(40, 2)), np.zeros(40)]  # degenerate hull: falls back to all points
    assert diameter(planar) == pytest.approx(pdist(planar).max(), abs=1e-12)
    assert diameter(np.zeros((1, 3))) == 0.0
    assert Mesh(TETRA * 10, TETRA_FACES).diameter == pytest.approx(np.sqrt(2) * 10)


def test_models_info_symmetries():
    mesh = Mesh(TETRA * 10, TETRA_FACES)
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    e = models_info_entry(mesh, symmetries_discrete=[flip], symmetries_continuous=[{"axis": [0, 0, 1],
                                                                                   "offset": [0, 0, 0]}])
    assert e["symmetries_discrete"] == [[float(v) for v in flip.reshape(16)]]
    assert e["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert e["min_x"] == 0.0 and e["size_z"] == 10.0
    with pytest.raises(MeshError, match="16 values"):
        models_info_entry(mesh, symmetries_discrete=[np.eye(3)])
    with pytest.raises(MeshError, match="not a rigid"):
        models_info_entry(mesh, symmetries_discrete=[np.diag([-1.0, 1.0, 1.0, 1.0])])
    with pytest.raises(MeshError, match="zero axis"):
        models_info_entry(mesh, symmetries_continuous=[{"axis": [0, 0, 0], "offset": [0, 0, 0]}])


# ------------------------------------------------------------------------------------------ BOP PLY

_PLY_TYPES = {"float": "f", "float32": "f", "double": "d", "uchar": "B", "uint8": "B", "int": "i", "int32": "i",
              "uint": "I", "short": "h", "ushort": "H"}


def read_ply_bop_style(path):
    """A reader written the way bop_toolkit's inout.load_ply works: header lines, then struct per element."""
    with open(path, "rb") as f:
        assert f.readline().strip() == b"ply"
        fmt = f.readline().decode().split()
        assert fmt[:2] == ["format", "binary_little_endian"]
        n_v = n_f = 0
        v_props, f_props, section = [], [], None
        while True:
            line = f.readline().decode().strip()
            if line == "end_header":
                break
            e = line.split()
            if e[0] == "element":
                section = e[1]
                if section == "vertex":
                    n_v = int(e[2])
                elif section == "face":
                    n_f = int(e[2])
            elif e[0] == "property" and section == "vertex":
                v_props.append((e[2], _PLY_TYPES[e[1]]))
            elif e[0] == "property" and section == "face":
                assert e[1] == "list" and e[4] in ("vertex_indices", "vertex_index")
                f_props = (_PLY_TYPES[e[2]], _PLY_TYPES[e[3]])
        vfmt = "<" + "".join(t for _, t in v_props)
        vsize = struct.calcsize(vfmt)
        verts = {n: [] for n, _ in v_props}
        for _ in range(n_v):
            for (n, _), val in zip(v_props, struct.unpack(vfmt, f.read(vsize))):
                verts[n].append(val)
        faces = []
        for _ in range(n_f):
            (cnt,) = struct.unpack("<" + f_props[0], f.read(struct.calcsize(f_props[0])))
            faces.append(struct.unpack("<" + f_props[1] * cnt, f.read(struct.calcsize(f_props[1]) * cnt)))
        assert f.read() == b""
    return {k: np.array(v) for k, v in verts.items()}, np.array(faces)


def test_bop_ply_round_trip_linemod(lm, tmp_path):
    mesh = lm["ape"]
    out = write_bop_ply(mesh, tmp_path / "models" / "obj_000001.ply")
    assert sorted(p.name for p in out.parent.iterdir()) == ["obj_000001.ply"]  # no temporary left behind
    v, f = read_ply_bop_style(out)
    assert list(v) == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    assert xyz.shape == (5841, 3)
    np.testing.assert_array_equal(xyz, mesh.vertices.astype(np.float32))
    np.testing.assert_array_equal(f, mesh.faces)
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
    np.testing.assert_array_equal(rgb, np.round(mesh.vertex_colors.astype(np.float64) * 255).astype(int))
    n = np.stack([v["nx"], v["ny"], v["nz"]], 1)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # trimesh reads it too, vertices in order
    tm = trimesh.load(out, process=False)
    np.testing.assert_allclose(tm.vertices, mesh.vertices, atol=1e-4)
    np.testing.assert_array_equal(tm.faces, mesh.faces)
    np.testing.assert_array_equal(tm.visual.vertex_colors[:, :3], rgb)
    # and so does load_mesh: same diameter (the PLY is in mm)
    back = load_mesh(out, units="mm")
    assert abs(back.diameter - mesh.diameter) < 1e-3
    # rewriting replaces the file in place
    write_bop_ply(back, out)
    v2, _ = read_ply_bop_style(out)
    np.testing.assert_array_equal(v2["x"], v["x"])


def test_bop_ply_colours_from_texture_and_outward_normals(tmp_path):
    img = np.zeros((4, 4, 3), np.uint8)
    img[:2, :2], img[:2, 2:], img[2:, :2], img[2:, 2:] = [255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]
    uv = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]])
    box = trimesh.creation.box(extents=(40, 60, 80))
    mesh = Mesh(TETRA * 100, TETRA_FACES, texture=img, uv=uv)
    np.testing.assert_array_equal(mesh_vertex_colors(mesh), [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]])
    v, _ = read_ply_bop_style(write_bop_ply(mesh, tmp_path / "t.ply"))
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), mesh_vertex_colors(mesh))
    bmesh = Mesh(box.vertices, box.faces)
    v, _ = read_ply_bop_style(write_bop_ply(bmesh, tmp_path / "box.ply"))
    n = np.stack([v["nx"], v["ny"], v["nz"]], 1)
    assert (np.einsum("ij,ij->i", n, bmesh.vertices) > 0).all()  # box centred at 0: normals point outwards
    assert (v["red"] == 255).all()  # no colour information: white


# --------------------------------------------------------------------------------------- bad input


def _one_line_naming(exc_info, path):
    msg = str(exc_info.value)
    assert str(path) in msg and "\n" not in msg
    return msg


def test_bad_input_errors_name_the_file(tmp_path):
    cases = {}
    cases["missing"] = (tmp_path / "missing.obj", "not found")
    (tmp_path / "empty.ply").write_bytes(b"")
    cases["empty"] = (tmp_path / "empty.ply", "empty")
    (tmp_path / "blank.obj").write_text("\n  \n")
    cases["blank"] = (tmp_path / "blank.obj", "empty")
    (tmp_path / "garbage.ply").write_bytes(bytes(range(256)) * 4)
    cases["corrupt ply"] = (tmp_path / "garbage.ply", "cannot parse")
    (tmp_path / "trunc.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
                                         b"property float x\nproperty float y\nproperty float z\n"
                                         b"element face 10\nproperty list uchar int vertex_indices\n"
                                         b"end_header\n\x00\x01")
    cases["truncated ply"] = (tmp_path / "trunc.ply", "cannot parse")
    (tmp_path / "binary.obj").write_bytes(bytes(range(256)) * 4)
    cases["binary obj"] = (tmp_path / "binary.obj", "binary")
    (tmp_path / "words.obj").write_text("hello world\nthis is not an obj\n")
    cases["text obj"] = (tmp_path / "words.obj", "no vertices")
    (tmp_path / "short.obj").write_text("v 1 2 3\nv 1 2\nv 4 5 6\nf 1 2 3\n")
    cases["short vertex"] = (tmp_path / "short.obj", "malformed vertices")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    cases["no faces obj"] = (tmp_path / "points.obj", "no faces")
    (tmp_path / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                                         "property float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n")
    cases["no faces ply"] = (tmp_path / "points.ply", "no faces")
    (tmp_path / "m.stl").write_text("solid x\nendsolid x\n")
    cases["extension"] = (tmp_path / "m.stl", "unsupported mesh format")
    for what, (path, needle) in cases.items():
        with pytest.raises(MeshError) as ei:
            load_mesh(path, units="mm")
        msg = _one_line_naming(ei, path)
        assert needle in msg, (what, msg)
    good = write_tetra_obj(tmp_path, scale=100.0)
    with pytest.raises(MeshError, match="unknown units 'cm'") as ei:
        load_mesh(good, units="cm")
    _one_line_naming(ei, good)
    assert issubclass(MeshError, ValueError)
