"""Object meshes: load PLY / OBJ into millimetres, BOP ``models_info`` entries, BOP model PLYs.

Two views of one mesh are kept apart (docs/design.md, Units and frames; Poses and keypoints):

- ``Mesh.vertices`` / ``Mesh.faces``: the file's own vertices, in file order and number. Keypoints (FPS),
  the diameter, ADD and the BOP model PLY use these. A textured OBJ keeps its vertex count (trimesh's
  ``maintain_order=True``), e.g. LINEMOD ape 5,841 vertices, not the 35,034 of the seam-split mesh.
- ``Mesh.render``: a ``trimesh.Trimesh`` for rendering, in mm. Its vertices may be split at UV seams so that
  every corner carries its exact UV. Its visual is a UV texture (``TextureVisuals`` with an RGB image and an
  opaque material) when the mesh has one, else vertex colours (alpha 255), else none.

Units: everything returned is in millimetres; ``Mesh.units_in_file`` records what the file used ('mm' or 'm').
Texture images are (H, W, 3) uint8 with row 0 at the top of the image; UV (0, 0) is the image's bottom-left
corner (OBJ / OpenGL convention).
"""

from __future__ import annotations

import functools
import io
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import cdist

from ..errors import DatagenError

__all__ = [
    "MeshError", "Mesh", "load_mesh", "diameter", "sample_texture", "colors_to_unit", "mesh_input_files",
    "UNITS_TO_MM",
]

log = logging.getLogger(__name__)

UNITS_TO_MM = {"mm": 1.0, "m": 1000.0}
# A bounding-box diagonal below this (in file units) is taken as metres when units are not given: no object
# meant for pose estimation is under 10 mm across, and none is 10 m across.
_GUESS_METRES_BELOW = 10.0
# In millimetres, a bounding-box diagonal outside this range is warned about: the units are likely wrong
_PLAUSIBLE_MM = (1.0, 10_000.0)
_FORMATS = (".ply", ".obj")


class MeshError(DatagenError, ValueError):
    """A mesh file is missing, unreadable or unusable; the message names the file."""


# ------------------------------------------------------------------------------------------------ geometry


def diameter(points: np.ndarray) -> float:
    """Largest distance between two points, exact.

    Args:
        points: (N, 3) float, any units.
    Returns:
        The diameter in the units of ``points`` (0.0 for fewer than two points). The farthest pair lies on the
        convex hull, so only hull vertices are compared (all distinct points when the hull is degenerate,
        e.g. planar); a hull vertex that cannot beat the best pair found so far (its distance to the hull
        centroid plus the largest such distance is no more) is skipped.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return 0.0
    try:
        cand = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        cand = np.unique(pts, axis=0)
    # lower bound: a few rounds of "farthest point from the farthest point" (a double normal)
    best, i = 0.0, 0
    for _ in range(4):
        d2 = np.einsum("ij,ij->i", cand - cand[i], cand - cand[i])
        j = int(np.argmax(d2))
        if d2[j] <= best:
            break
        best, i = float(d2[j]), j
    c = cand.mean(axis=0)
    r = np.sqrt(np.einsum("ij,ij->i", cand - c, cand - c))
    keep = cand[r + r.max() >= np.sqrt(best) * (1.0 - 1e-12)]
    m = len(keep)
    rows = max(1, 4_000_000 // max(m, 1))
    for k in range(0, m, rows):
        best = max(best, float(cdist(keep[k:k + rows], keep, "sqeuclidean").max()))
    return float(np.sqrt(best))


@dataclass(eq=False)
class Mesh:
    """An object mesh in millimetres.

    Attributes:
        vertices: (N, 3) float64, mm, model frame; the file's vertices in file order and number (a textured
            OBJ's trailing vertices that no face uses are left out).
        faces: (F, 3) int64, indices into ``vertices``.
        vertex_colors: (N, 3) float32 in 0..1, or None.
        render: ``trimesh.Trimesh`` in mm for rendering (may have seam-split vertices); built from the
            other fields when not given.
        texture: (H, W, 3) uint8 texture image (row 0 at the top), or None.
        path: the file the mesh came from, or None.
        units_in_file: 'mm' or 'm', the units of the file's coordinates.
        uv: (N, 2) float64 texture coordinates of the original vertices, or None. At a UV seam a vertex has
            several UVs; this holds one of them (``render`` has them all).
    """
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    render: trimesh.Trimesh | None = None
    texture: np.ndarray | None = None
    path: Path | None = None
    units_in_file: str = "mm"
    uv: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors, dtype=np.float32).reshape(-1, 3)
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        if self.render is None:
            self.render = _render_mesh(self.vertices, self.faces, self.uv, self.texture, self.vertex_colors)

    @functools.cached_property
    def diameter(self) -> float:
        """Largest distance between two vertices, mm (computed once; exact, see :func:`diameter`)."""
        return diameter(self.vertices)


# ------------------------------------------------------------------------------------------------ loading


def load_mesh(path: str | Path, units: str | None = None, texture: str | Path | None = None) -> Mesh:
    """Load a PLY or OBJ mesh, in millimetres.

    Args:
        path: a ``.ply`` or ``.obj`` file. OBJ ``v x y z r g b`` vertex colours (0..1 or 0..255) are read;
            an OBJ's ``.mtl`` ``map_Kd`` texture is used; ``Tr`` / ``d`` transparency is ignored (opaque).
        units: 'mm' or 'm', the file's units; None: guessed from the bounding-box diagonal (below 10 file
            units: metres), with a warning naming the file and the guess.
        texture: a texture image for a mesh with UV coordinates, attached to them; it replaces the ``.mtl``
            texture when both exist (an explicit argument wins).
    Returns:
        :class:`Mesh` in mm.
    Raises:
        MeshError: missing, empty or corrupt file, no faces, unknown format or units, unusable texture.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _FORMATS:
        raise MeshError(f"{path}: unsupported mesh format '{path.suffix}' (expected .ply or .obj)")
    if units is not None and units not in UNITS_TO_MM:
        raise MeshError(f"{path}: unknown units {units!r} (expected 'mm' or 'm')")
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    data = path.read_bytes()
    if not data.strip():
        raise MeshError(f"{path}: empty mesh file")
    try:
        parts = _read_obj(path, data, texture is not None) if ext == ".obj" else _read_ply(path, data)
    except MeshError:
        raise
    except Exception as exc:  # trimesh raises many types on malformed files
        reason = " ".join(str(exc).split())
        raise MeshError(f"{path}: cannot parse mesh ({type(exc).__name__}: {reason})") from None
    verts, faces, colors, uv, tex, render_split = parts
    _check_geometry(path, verts, faces)

    if texture is not None:
        if uv is None:
            raise MeshError(f"{path}: has no UV coordinates, so the texture {texture} cannot be attached")
        tex = _read_texture(Path(texture), path)

    diag = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0)))
    if units is None:
        units = "m" if diag < _GUESS_METRES_BELOW else "mm"
        log.warning("%s: units not given; guessed '%s' from the bounding-box diagonal %.4g (file units); "
                    "set units: mm or m to silence this", path, units, diag)
    scale = UNITS_TO_MM[units]
    verts = verts * scale
    diag_mm = diag * scale
    if not _PLAUSIBLE_MM[0] <= diag_mm <= _PLAUSIBLE_MM[1]:
        other = "mm" if units == "m" else "m"
        log.warning("%s: the object is %.4g mm across (bounding-box diagonal) read with units '%s'; if the "
                    "file is in %s, set units: %s", path, diag_mm, units, other, other)

    if tex is not None and render_split is not None:
        r_verts, r_faces, r_uv = render_split
        r_verts = r_verts * scale
    else:
        r_verts, r_faces, r_uv = verts, faces, uv
    render = _render_mesh(r_verts, r_faces, r_uv, tex, colors)
    return Mesh(vertices=verts, faces=faces, vertex_colors=colors, render=render, texture=tex, path=path,
                units_in_file=units, uv=uv)


def _check_geometry(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    if verts is None or len(verts) == 0:
        raise MeshError(f"{path}: mesh has no vertices")
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise MeshError(f"{path}: malformed vertices (some have fewer than 3 coordinates)")
    if not np.all(np.isfinite(verts)):
        raise MeshError(f"{path}: mesh has non-finite vertex coordinates")
    if faces is None or len(faces) == 0:
        raise MeshError(f"{path}: mesh has no faces")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise MeshError(f"{path}: a face refers to a vertex that does not exist")


def colors_to_unit(c) -> np.ndarray:
    """Colours of any common encoding (uint8 0..255, or floats in 0..1 or 0..255) -> float64 in 0..1."""
    c = np.asarray(c)
    if np.issubdtype(c.dtype, np.integer) or c.max(initial=0) > 1.0:
        c = c.astype(np.float64) / 255.0
    return np.clip(c.astype(np.float64), 0.0, 1.0)


def _normalise_colors(vc) -> np.ndarray | None:
    """Vertex colours of any common encoding -> (N, 3) float32 in 0..1, or None."""
    if vc is None:
        return None
    vc = np.asarray(vc)
    if vc.ndim != 2 or vc.shape[1] < 3 or len(vc) == 0:
        return None
    return colors_to_unit(vc[:, :3]).astype(np.float32)


def _image_to_rgb(img) -> np.ndarray:
    """PIL image or array -> (H, W, 3) uint8 (alpha dropped: models render opaque)."""
    if isinstance(img, Image.Image):
        return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()
    arr = np.asarray(img)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.dtype != np.uint8:
        raise ValueError(f"texture array must be uint8, got {arr.dtype}")
    return np.ascontiguousarray(arr[:, :, :3])


def _read_texture(tex_path: Path, mesh_path: Path) -> np.ndarray:
    if not tex_path.is_file():
        raise MeshError(f"{tex_path}: texture file not found (for mesh {mesh_path})")
    try:
        with Image.open(tex_path) as img:
            return _image_to_rgb(img)
    except (OSError, ValueError) as exc:
        raise MeshError(f"{tex_path}: cannot read texture image ({' '.join(str(exc).split())})") from None


def _read_obj(path: Path, data: bytes, texture_given: bool):
    """-> (vertices, faces, colours, uv, texture, (split_vertices, split_faces, split_uv) or None), file units.

    The seam-split copy (for rendering) is parsed only when there will be a texture to render with."""
    from trimesh.exchange.obj import load_obj
    text = _obj_text(path, data)
    resolver = trimesh.resolvers.FilePathResolver(str(path))
    kw = load_obj(io.StringIO(text), resolver=resolver, maintain_order=True)
    geoms = list(kw.get("geometry", {}).values())
    if not geoms:
        if kw.get("vertices") is not None and len(kw["vertices"]):
            raise MeshError(f"{path}: mesh has no faces")
        raise MeshError(f"{path}: no vertices or faces found (corrupt OBJ?)")
    # With maintain_order every chunk (one per material) holds a prefix of the file's vertex list and
    # indexes it directly, so the longest one is the file's vertices and the faces concatenate as they are.
    longest = max(geoms, key=lambda g: len(g["vertices"]))
    verts = np.asarray(longest["vertices"], dtype=np.float64)
    faces = np.concatenate([np.asarray(g["faces"], dtype=np.int64).reshape(-1, 3) for g in geoms])
    colors = _normalise_colors(longest.get("vertex_colors"))
    uv = None
    vis = longest.get("visual")
    if vis is not None and getattr(vis, "uv", None) is not None and len(vis.uv) == len(verts):
        uv = np.asarray(vis.uv, dtype=np.float64)[:, :2].copy()
    tex = _obj_texture(path, geoms)
    if not texture_given:
        tex = _check_obj_materials(path, text, uv is not None, tex)
    split = None
    if uv is not None and (tex is not None or texture_given):
        split = _obj_seam_split(text, resolver)
    return verts, faces, colors, uv, tex, split


def _obj_text(path: Path, data: bytes) -> str:
    """An OBJ file's bytes as text (UTF-8, else Latin-1); refuse binary data."""
    if b"\x00" in data:
        raise MeshError(f"{path}: not a text OBJ file (binary data)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")  # OBJ is ASCII; non-UTF-8 bytes only appear in comments and names


def _obj_texture(path: Path, geoms: list) -> np.ndarray | None:
    """The one texture image (H, W, 3) uint8 trimesh read for the chunks ``geoms``, or None; refuse several."""
    images = []
    for g in geoms:
        mat = getattr(g.get("visual"), "material", None)
        img = getattr(mat, "image", None)
        if img is not None:
            images.append(_image_to_rgb(img))
    if len(images) > 1 and any(not np.array_equal(images[0], im) for im in images[1:]):
        raise MeshError(f"{path}: uses several texture images; one texture per mesh is supported")
    return images[0] if images else None


def _check_obj_materials(path: Path, text: str, has_uv: bool, tex: np.ndarray | None) -> np.ndarray | None:
    """The texture of an OBJ given no ``texture:``: ``tex`` (what trimesh read), else the first ``map_Kd``
    image.

    trimesh drops a material file or texture it cannot find or read without a word: check them, as a missing
    `texture:` is checked, and read a texture trimesh did not (e.g. one in a sibling folder)."""
    mtl, textures = _obj_materials(path, text)
    if mtl is not None and not mtl.is_file():
        if has_uv:
            raise MeshError(f"{mtl}: material file not found (mtllib of mesh {path}, which has texture "
                            f"coordinates); restore it, or name the texture with 'texture:'")
        log.warning("%s: material file %s (mtllib) not found; the mesh renders without it", path, mtl)
    for line_no, tex_path in textures:
        if not tex_path.is_file():
            raise MeshError(f"{tex_path}: texture file not found (map_Kd at line {line_no} of {mtl}, for "
                            f"mesh {path})")
    if tex is None and textures:
        tex = _read_texture(textures[0][1], path)
    return tex


def _obj_seam_split(text: str, resolver):
    """The render mesh of an OBJ: vertices split at UV seams so that each corner has its exact UV, as
    (vertices, faces, uv); None where a chunk lacks UVs."""
    from trimesh.exchange.obj import load_obj
    kw2 = load_obj(io.StringIO(text), resolver=resolver, maintain_order=False, skip_materials=True)
    g2 = list(kw2["geometry"].values())
    offs = np.cumsum([0] + [len(g["vertices"]) for g in g2])[:-1]
    s_verts = np.concatenate([np.asarray(g["vertices"], dtype=np.float64) for g in g2])
    s_faces = np.concatenate([np.asarray(g["faces"], dtype=np.int64).reshape(-1, 3) + o
                              for g, o in zip(g2, offs)])
    uvs = [getattr(g.get("visual"), "uv", None) for g in g2]
    if all(u is not None and len(u) == len(g["vertices"]) for u, g in zip(uvs, g2)):
        return s_verts, s_faces, np.concatenate([np.asarray(u, dtype=np.float64)[:, :2] for u in uvs])
    return None


def _strip_comment(line: str) -> str:
    return line.split("#", 1)[0].strip()


def _map_kd_path(rest: str, folders: Sequence[Path]) -> Path:
    """The file of a ``map_Kd`` statement (``rest``: what follows the keyword, options allowed): the first
    candidate that exists (the whole rest as a name, then its last word), relative to ``folders`` in turn;
    else the whole rest in the first folder."""
    names = [rest]
    if len(rest.split()) > 1:
        names.append(rest.split()[-1])
    cands = [Path(n) if Path(n).is_absolute() else f / n for n in names for f in folders]
    return Path(os.path.normpath(next((c for c in cands if c.is_file()), cands[0])))


def _obj_materials(path: Path, text: str) -> tuple[Path | None, list]:
    """(the OBJ's material file or None, [(line number, texture path), ...] of its ``map_Kd`` statements).

    As trimesh, the first ``mtllib`` statement counts, relative to the OBJ's folder; a texture is looked up
    relative to the material file's folder, then the OBJ's."""
    mtl = None
    for line in text.splitlines():
        parts = _strip_comment(line).split(None, 1)
        if len(parts) == 2 and parts[0] == "mtllib":
            name = parts[1].strip()
            mtl = Path(name) if Path(name).is_absolute() else path.parent / name
            break
    if mtl is None or not mtl.is_file():
        return mtl, []
    try:
        mtl_text = mtl.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise MeshError(f"{mtl}: cannot read material file ({exc.strerror})") from None
    textures = []
    for k, line in enumerate(mtl_text.splitlines(), 1):
        parts = _strip_comment(line).split(None, 1)
        if len(parts) == 2 and parts[0].lower() == "map_kd":
            textures.append((k, _map_kd_path(parts[1].strip(), [mtl.parent, path.parent])))
    return mtl, textures


def mesh_input_files(path: str | Path, texture: str | Path | None = None) -> list[Path]:
    """The files a mesh is made of: the mesh file, and for an OBJ its material file and the textures that
    one names (those that exist), then ``texture`` when given. For digests of a pipeline's inputs."""
    path = Path(path)
    files = [path]
    if path.suffix.lower() == ".obj" and path.is_file():
        mtl, textures = _obj_materials(path, path.read_bytes().decode("utf-8", errors="replace"))
        if mtl is not None and mtl.is_file():
            files.append(mtl)
            files += [t for _, t in textures if t.is_file()]
    if texture is not None:
        files.append(Path(texture))
    return files


def _read_ply(path: Path, data: bytes):
    """-> (vertices, faces, colours, uv, texture, None), file units. PLY vertices are never split."""
    resolver = trimesh.resolvers.FilePathResolver(str(path))
    m = trimesh.load(io.BytesIO(data), file_type="ply", process=False, maintain_order=True, resolver=resolver)
    if not isinstance(m, trimesh.Trimesh):
        if len(getattr(m, "vertices", ())):
            raise MeshError(f"{path}: mesh has no faces")
        raise MeshError(f"{path}: no vertices or faces found (corrupt PLY?)")
    verts = np.asarray(m.vertices, dtype=np.float64)
    faces = np.asarray(m.faces, dtype=np.int64).reshape(-1, 3)
    colors, uv, tex = None, None, None
    vis = m.visual
    if isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind == "vertex":
        colors = _normalise_colors(vis.vertex_colors)
    elif isinstance(vis, trimesh.visual.TextureVisuals) and vis.kind == "texture":
        if vis.uv is not None and len(vis.uv) == len(verts):
            uv = np.asarray(vis.uv, dtype=np.float64)[:, :2].copy()
        img = getattr(vis.material, "image", None)
        if img is None:
            img = getattr(vis.material, "baseColorTexture", None)
        if img is not None:
            tex = _image_to_rgb(img)
        colors = _normalise_colors(m.vertex_attributes.get("color"))
    return verts, faces, colors, uv, tex, None


def _render_mesh(verts, faces, uv, tex, colors) -> trimesh.Trimesh:
    """A trimesh for pyrender, mm: textured (opaque material) when ``tex`` and ``uv``, else vertex colours."""
    if tex is not None and uv is not None:
        material = trimesh.visual.material.SimpleMaterial(
            image=Image.fromarray(np.ascontiguousarray(tex), mode="RGB"),
            diffuse=[255, 255, 255, 255], ambient=[255, 255, 255, 255], specular=[40, 40, 40, 255],
            glossiness=10.0)
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        return trimesh.Trimesh(vertices=verts, faces=faces, visual=visual, process=False)
    if colors is not None:
        rgba = np.concatenate([np.round(colors * 255.0).astype(np.uint8),
                               np.full((len(colors), 1), 255, np.uint8)], axis=1)
        return trimesh.Trimesh(vertices=verts, faces=faces, vertex_colors=rgba, process=False)
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)


# ------------------------------------------------------------------------------------------------ texture


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup with wrap-around (GL_REPEAT), pixel centres at (i + 0.5) / size.

    Args:
        texture: (H, W, 3) uint8, row 0 at the top.
        uv: (N, 2) float, u to the right, v up, (0, 0) at the image's bottom-left corner.
    Returns:
        (N, 3) float32 colours in 0..1.
    """
    tex = np.asarray(texture, dtype=np.float64)
    H, W = tex.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    x = uv[:, 0] * W - 0.5
    y = (1.0 - uv[:, 1]) * H - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = x0 % W, (x0 + 1) % W
    ya, yb = y0 % H, (y0 + 1) % H
    c = (tex[ya, xa] * (1 - fx) * (1 - fy) + tex[ya, xb] * fx * (1 - fy)
         + tex[yb, xa] * (1 - fx) * fy + tex[yb, xb] * fx * fy)
    return (c / 255.0).astype(np.float32)
