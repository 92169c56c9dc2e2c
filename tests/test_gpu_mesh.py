"""datagen.render.gpu_mesh: a trimesh mesh as the arrays the renderer uploads (float32 positions, normals welded across
UV seams, uint32 indices) and its colour (a texture, linear vertex colours or a linear base colour; sRGB
decoded). ``object_data`` takes the pyrender module as an argument; a stand-in whose ``Texture`` returns its
arguments shows what would be uploaded, so no GL library is loaded."""
import types

import numpy as np
import pytest
import trimesh
from PIL import Image

from datagen.render.gl import RendererError
from datagen.render.gpu_mesh import ObjectData, object_data

PYRENDER = types.SimpleNamespace(Texture=lambda **kw: kw)
S2 = np.sqrt(0.5)


def _srgb_to_linear_by_hand(v8: int) -> float:
    """IEC 61966-2-1 decoding of an 8-bit sRGB value."""
    c = v8 / 255.0
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def _tent() -> trimesh.Trimesh:
    """Two faces meeting at a ridge along x at z = 1, the ridge's two vertices duplicated (a UV seam), and an
    unused vertex: face A (vertices 0, 2, 1) faces (0, -1, 1), face B (3, 4, 5) faces (0, 1, 1)."""
    v = np.array([[0, 0, 1], [1, 0, 1], [0, -1, 0],          # A: ridge, ridge, foot
                  [0, 0, 1], [1, 0, 1], [0, 1, 0],           # B: the same ridge again, its own foot
                  [5, 5, 5]], float)                           # used by no face
    return trimesh.Trimesh(v, [[0, 2, 1], [3, 4, 5]], process=False)


def test_positions_indices_and_welded_normals_of_a_known_mesh():
    m = _tent()
    d = object_data(PYRENDER, 3, m)
    assert isinstance(d, ObjectData)
    assert d.positions.dtype == np.float32 and np.array_equal(d.positions, m.vertices.astype(np.float32))
    assert d.indices.dtype == np.uint32 and np.array_equal(d.indices, [[0, 2, 1], [3, 4, 5]])
    assert d.normals.dtype == np.float32 and d.normals.shape == (7, 3)
    expected = [[0, 0, 1], [0, 0, 1], [0, -S2, S2], [0, 0, 1], [0, 0, 1], [0, S2, S2], [0, 0, 1]]
    assert np.allclose(d.normals, expected, atol=1e-6)      # ridge: both faces; unused vertex: +z
    assert d.color is None and d.texcoord is None and d.texture is None
    assert np.allclose(d.base_color, 0.7) and d.slots == []


def _area_weighted_normals(m: trimesh.Trimesh) -> np.ndarray:
    """trimesh's reference: the face normals times the face areas, summed at each vertex, normalised."""
    acc = m.faces_sparse @ (m.face_normals * m.area_faces[:, None])
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


def test_normals_match_trimesh_and_a_mesh_split_at_seams_keeps_the_merged_normals():
    rng = np.random.default_rng(0)
    m = trimesh.creation.icosphere(subdivisions=1, radius=40.0)
    m = trimesh.Trimesh(m.vertices * rng.uniform(0.6, 1.4, size=3) + rng.normal(0, 1.5, m.vertices.shape),
                        m.faces, process=False)
    ref = _area_weighted_normals(m)
    assert np.allclose(object_data(PYRENDER, 1, m).normals, ref, atol=1e-5)
    split = m.copy()
    split.unmerge_vertices()                                  # every face with vertices of its own
    assert len(split.vertices) == 3 * len(m.faces)
    d = object_data(PYRENDER, 1, split)
    owner = m.faces.reshape(-1)                               # the merged vertex each split vertex copies
    assert np.allclose(split.vertices, m.vertices[owner])
    assert np.allclose(d.normals, ref[owner], atol=1e-5)


def test_vertex_colours_are_decoded_to_linear_rgba():
    m = _tent()
    levels = [0, 10, 128, 255, 64, 200, 33]
    rgba = np.array([[a, levels[(i + 1) % 7], levels[(i + 2) % 7], 17] for i, a in enumerate(levels)], np.uint8)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=rgba)
    d = object_data(PYRENDER, 2, m)
    assert d.color.dtype == np.float32 and d.color.shape == (7, 4)
    ref = np.vectorize(_srgb_to_linear_by_hand)(rgba[:, :3].astype(int))
    assert np.allclose(d.color[:, :3], ref, atol=1e-6) and np.all(d.color[:, 3] == 1.0)   # opaque
    assert d.color[1, 0] == pytest.approx(10 / 255 / 12.92) and d.color[2, 0] == pytest.approx(0.2158605, abs=1e-6)
    assert np.array_equal(d.base_color, np.ones(3)) and d.texture is None


def test_obj_vertex_colours_with_uvs_and_face_colours():
    m = _tent()
    obj = trimesh.Trimesh(m.vertices, m.faces, process=False, vertex_attributes={"color": np.full((7, 3), 0.5)})
    d = object_data(PYRENDER, 2, obj)
    assert np.allclose(d.color, [[0.21404114, 0.21404114, 0.21404114, 1.0]] * 7, atol=1e-6)
    red_blue = np.array([[255, 0, 0, 255], [0, 0, 255, 255]], np.uint8)
    faces = trimesh.Trimesh(m.vertices, m.faces, process=False, face_colors=red_blue)
    d = object_data(PYRENDER, 2, faces)                        # the mean face colour, as a base colour
    assert d.color is None and np.allclose(d.base_color, [0.21404114, 0.0, 0.21404114], atol=1e-6)


@pytest.mark.parametrize("mode", ["RGB", "RGBA", "L"])
def test_a_texture_is_uploaded_as_rgb_with_its_uvs(mode):
    m = _tent()
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 256, (3, 5, 4), dtype=np.uint8)
    image = Image.fromarray(pixels, "RGBA").convert(mode)
    uv = rng.uniform(0, 1, (7, 2))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    d = object_data(PYRENDER, 5, m)
    assert d.texture["source_channels"] == "RGB"
    assert np.array_equal(d.texture["source"], np.asarray(image.convert("RGB")))
    assert d.texture["source"].shape == (3, 5, 3) and d.texture["source"].flags.c_contiguous
    assert d.texcoord.dtype == np.float32 and np.allclose(d.texcoord, uv)
    assert d.color is None and np.array_equal(d.base_color, np.ones(3))


@pytest.mark.parametrize("channels", [4, 3, 0])
def test_a_pbr_texture_given_as_an_array(channels):
    """A glTF-style material holds its texture as an array: RGBA loses its alpha, grey is repeated."""
    m = _tent()
    rng = np.random.default_rng(2)
    arr = rng.integers(0, 256, (4, 6, channels) if channels else (4, 6), dtype=np.uint8)
    uv = rng.uniform(0, 1, (7, 2))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.PBRMaterial(
        baseColorTexture=arr))
    src = object_data(PYRENDER, 6, m).texture["source"]
    expected = arr[:, :, :3] if channels else np.repeat(arr[:, :, None], 3, axis=2)
    assert src.shape == (4, 6, 3) and np.array_equal(src, expected) and src.flags.c_contiguous


def test_bad_meshes_are_one_line_naming_the_object():
    with pytest.raises(RendererError, match=r"add_object\(4\): mesh must be a trimesh.Trimesh, got PointCloud"):
        object_data(PYRENDER, 4, trimesh.PointCloud(np.zeros((3, 3))))
    with pytest.raises(RendererError, match=r"add_object\(4\): the mesh has no faces"):
        object_data(PYRENDER, 4, trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int), process=False))
    v = _tent().vertices.copy()
    v[6, 1] = np.nan
    with pytest.raises(RendererError, match=r"add_object\(4\): the mesh has non-finite vertices"):
        object_data(PYRENDER, 4, trimesh.Trimesh(v, _tent().faces, process=False))
