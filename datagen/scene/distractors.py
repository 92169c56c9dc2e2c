"""Distractors of physics scenes: bodies that clutter and occlude but are not trained on (no ground-truth rows).

Procedural shapes (boxes, cylinders, capsules, spheres) are made here from a ``numpy.random.Generator`` alone,
centred on their own origin, in mm, with vertex colours; ``size`` is the diameter of the shape's bounding
sphere about that origin, so a shape of size s fits a ball of radius s / 2. A box and a cylinder's caps are
split at their hard edges (``metadata["weld_normals"] = False``), so they render with sharp edges. A folder of
meshes (.ply / .obj, mm) is used as it comes (:func:`mesh_files`, loaded by the caller with
:func:`datagen.models.mesh.load_mesh`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from ..config.pipeline import ConfigError

__all__ = ["SHAPES", "procedural_distractor", "mesh_files", "folder_mesh_files", "MESH_SUFFIXES"]

SHAPES = ("box", "cylinder", "capsule", "sphere")
MESH_SUFFIXES = (".ply", ".obj")


def mesh_files(folder: str | Path) -> list[Path]:
    """The .ply and .obj files under ``folder`` (searched recursively), sorted by their relative path."""
    folder = Path(folder)
    return sorted((p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES),
                  key=lambda p: p.relative_to(folder).as_posix())


def folder_mesh_files(folder: Path, key: str) -> list[Path]:
    """:func:`mesh_files` of a distractor folder named by the setting ``key``; a missing folder or one without
    a mesh is a :class:`ConfigError` (one line)."""
    files = mesh_files(folder) if folder.is_dir() else []
    if not files:
        raise ConfigError(f"'{key}': {folder}: "
                          f"{'no .ply or .obj mesh in the folder' if folder.is_dir() else 'folder not found'}")
    return files


def _box(extents: np.ndarray) -> trimesh.Trimesh:
    """A box (mm) whose 6 faces have vertices of their own (flat shading)."""
    m = trimesh.creation.box(extents=extents)
    return trimesh.Trimesh(m.vertices[m.faces].reshape(-1, 3), np.arange(len(m.faces) * 3).reshape(-1, 3),
                           process=False)


def _cylinder(radius: float, height: float, sections: int = 32) -> trimesh.Trimesh:
    """A cylinder along z (mm), centred, its side smooth and its caps with vertices of their own."""
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    z0, z1 = -height / 2, height / 2
    side = np.concatenate([np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)]])
    i = np.arange(sections)
    j = (i + 1) % sections
    side_f = np.concatenate([np.stack([i, j, sections + j], 1), np.stack([i, sections + j, sections + i], 1)])
    verts, faces = [side], [side_f]
    base = len(side)
    for z, up in ((z0, False), (z1, True)):
        cap = np.concatenate([[[0.0, 0.0, z]], np.c_[ring, np.full(sections, z)]])
        f = np.stack([np.zeros(sections, int), 1 + i, 1 + j], 1)
        faces.append((f if up else f[:, ::-1]) + base)
        verts.append(cap)
        base += len(cap)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)


def procedural_distractor(rng: np.random.Generator, size_mm: tuple[float, float]) -> trimesh.Trimesh:
    """One random shape: a box, cylinder, capsule or sphere (uniform), of bounding-sphere diameter ~ U(size_mm)
    (mm), its proportions random (aspect 0.3..1 per axis), one random colour with per-vertex brightness noise.
    Its vertices (V, 3) mm are centred on its origin; deterministic for a given ``rng``."""
    kind = SHAPES[int(rng.integers(len(SHAPES)))]
    size = float(rng.uniform(*size_mm))
    if kind == "box":
        e = rng.uniform(0.3, 1.0, size=3)
        mesh = _box(e / np.linalg.norm(e) * size)
    elif kind == "cylinder":
        d, h = rng.uniform(0.3, 1.0, size=2)                  # diameter and height, scaled to the sphere
        k = size / np.hypot(d, h)
        mesh = _cylinder(d * k / 2, h * k)
    elif kind == "capsule":
        r = size / 2 * float(rng.uniform(0.3, 0.7))
        mesh = trimesh.creation.capsule(height=size - 2 * r, radius=r, count=[24, 24])
        mesh = trimesh.Trimesh(mesh.vertices - (mesh.bounds[0] + mesh.bounds[1]) / 2, mesh.faces, process=False)
    else:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=size / 2)
    rgb = rng.uniform(20, 235, size=3)
    shade = rng.uniform(0.85, 1.15, size=(len(mesh.vertices), 1))
    colors = np.clip(rgb * shade, 0, 255).astype(np.uint8)
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                           vertex_colors=np.c_[colors, np.full(len(colors), 255, np.uint8)], process=False)
    mesh.metadata["weld_normals"] = kind in ("capsule", "sphere")
    mesh.metadata["shape"] = kind
    return mesh
