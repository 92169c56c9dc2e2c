"""BOP model files of a mesh: the ``models_info.json`` entry (diameter, box, symmetries), the vertex colours,
and PLY files (:func:`write_ply`: BOP's models in mm with normals, clean-pvnet's in metres).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..bop.files import atomic_write_bytes
from ..geometry import vertex_normals
from .mesh import Mesh, MeshError, diameter, sample_texture

__all__ = ["models_info_entry", "mesh_vertex_colors", "write_ply", "write_bop_ply"]


def _as_points(mesh) -> np.ndarray:
    return np.asarray(getattr(mesh, "vertices", mesh), dtype=np.float64).reshape(-1, 3)


def models_info_entry(mesh, symmetries_discrete: Sequence = (), symmetries_continuous: Sequence = ()) -> dict:
    """One BOP ``models_info.json`` entry.

    Args:
        mesh: :class:`Mesh` (or (N, 3) points), mm.
        symmetries_discrete: BOP discrete symmetries, each a 4x4 (16 floats row-major, translation in mm)
            rigid transform of the model frame onto itself.
        symmetries_continuous: BOP continuous symmetries, each {"axis": [3], "offset": [3] mm}.
    Returns:
        {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"} in mm (over the vertices),
        plus "symmetries_discrete" / "symmetries_continuous" only when non-empty.
    Raises:
        MeshError: a symmetry of the wrong shape, or not a rigid transform / with a zero axis.
    """
    pts = _as_points(mesh)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    diam = mesh.diameter if isinstance(mesh, Mesh) else diameter(pts)
    entry: dict[str, float | list[list[float]] | list[dict[str, list[float]]]] = {"diameter": float(diam)}
    for i, a in enumerate("xyz"):
        entry[f"min_{a}"] = float(lo[i])
    for i, a in enumerate("xyz"):
        entry[f"size_{a}"] = float(hi[i] - lo[i])
    where = getattr(mesh, "path", None) or "<mesh>"
    disc = []
    for j, s in enumerate(symmetries_discrete):
        T = np.asarray(s, dtype=np.float64)
        if T.size != 16:
            raise MeshError(f"{where}: symmetries_discrete[{j}] must have 16 values (4x4), got {T.size}")
        T = T.reshape(4, 4)
        R = T[:3, :3]
        if (not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4)
                or np.linalg.det(R) < 0):
            raise MeshError(f"{where}: symmetries_discrete[{j}] is not a rigid transform (rotation + mm)")
        disc.append([float(v) for v in T.reshape(16)])
    cont = []
    for j, s in enumerate(symmetries_continuous):
        try:
            axis = np.asarray(s["axis"], dtype=np.float64).reshape(3)
            offset = np.asarray(s.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError, AttributeError):
            raise MeshError(f"{where}: symmetries_continuous[{j}] must be {{'axis': [3], 'offset': [3]}}, "
                            f"got {s!r}") from None
        if np.linalg.norm(axis) == 0:
            raise MeshError(f"{where}: symmetries_continuous[{j}] has a zero axis")
        cont.append({"axis": [float(v) for v in axis], "offset": [float(v) for v in offset]})
    if disc:
        entry["symmetries_discrete"] = disc
    if cont:
        entry["symmetries_continuous"] = cont
    return entry


def mesh_vertex_colors(mesh: Mesh) -> np.ndarray:
    """(N, 3) uint8 colours of the original vertices: vertex colours, else the texture at each vertex's UV,
    else white."""
    if mesh.vertex_colors is not None:
        c = mesh.vertex_colors
    elif mesh.texture is not None and mesh.uv is not None:
        c = sample_texture(mesh.texture, mesh.uv)
    else:
        return np.full((len(mesh.vertices), 3), 255, np.uint8)
    return np.clip(np.round(np.asarray(c, np.float64) * 255.0), 0, 255).astype(np.uint8)


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
              normals: np.ndarray | None = None, units: str = "mm") -> Path:
    """Binary little-endian PLY, written atomically: per vertex ``x y z`` (float32), ``nx ny nz`` (float32,
    with ``normals``) and ``red green blue`` (uchar); triangle faces (``list uchar int vertex_indices``); the
    header says ``comment units <units>``. vertices (N, 3), faces (M, 3), colors (N, 3) uint8. Returns ``path``."""
    path = Path(path)
    axes = ("x", "y", "z")
    props = [(a, "<f4") for a in axes] + ([("n" + a, "<f4") for a in axes] if normals is not None else []) + \
        [(c, "u1") for c in ("red", "green", "blue")]
    v = np.empty(len(vertices), dtype=np.dtype(props))
    for i, a in enumerate(axes):
        v[a] = vertices[:, i]
        if normals is not None:
            v["n" + a] = normals[:, i]
    for i, a in enumerate(("red", "green", "blue")):
        v[a] = colors[:, i]
    f = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("i0", "<i4"), ("i1", "<i4"), ("i2", "<i4")]))
    f["n"] = 3
    f["i0"], f["i1"], f["i2"] = faces[:, 0], faces[:, 1], faces[:, 2]
    header = (f"ply\nformat binary_little_endian 1.0\ncomment units {units}\nelement vertex {len(v)}\n"
              + "".join(f"property {'float' if t == '<f4' else 'uchar'} {name}\n" for name, t in props)
              + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    atomic_write_bytes(path, header.encode("ascii") + v.tobytes() + f.tobytes(), unique=True)
    return path


def write_bop_ply(mesh: Mesh, path: str | Path) -> Path:
    """Write a BOP model PLY: binary little-endian, mm, the N original vertices in order, with area-weighted
    vertex normals (:func:`datagen.geometry.vertex_normals`) and colours (:func:`mesh_vertex_colors`).
    Returns ``path``."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    return write_ply(path, verts, faces, mesh_vertex_colors(mesh), normals=vertex_normals(verts, faces))
