"""A trimesh mesh as the arrays the renderer uploads: float32 positions, normals welded across UV seams (unless
the mesh's ``metadata["weld_normals"]`` is False: a mesh split at its hard edges, such as a box, keeps them),
uint32 indices, and its colour as a texture, linear vertex colours or a base colour (sRGB decoded to linear);
``metadata["flat_shading"]`` marks a mesh drawn unlit (:func:`datagen.render.renderer.flat_primitives`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..geometry import vertex_normals
from ..models.mesh import colors_to_unit
from .gl import RendererError

__all__ = ["ObjectData", "object_data"]


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@dataclass
class ObjectData:
    """GPU-ready arrays of one object and its instance slots (one pyrender Mesh + Node per slot)."""

    positions: np.ndarray                 # (V, 3) float32 mm
    normals: np.ndarray                   # (V, 3) float32
    indices: np.ndarray                   # (F, 3) uint32
    texcoord: np.ndarray | None        # (V, 2) float32
    color: np.ndarray | None           # (V, 4) float32 linear RGBA
    texture: object                       # pyrender Texture or None
    base_color: np.ndarray                # (3,) linear RGB
    slots: list = field(default_factory=list)   # of (Mesh, Node, MetallicRoughnessMaterial)
    flat: bool = False                    # drawn unlit (mesh.metadata["flat_shading"])


def _sampler(pyrender, mesh):
    """pyrender's default texture sampler (trilinear), or with ``metadata["texture_filter"] ==
    "mipmap_nearest"`` bilinear in the nearest mipmap level (a quarter cheaper on a CPU for a texture that fills
    the image, such as a ground plane; still free of aliasing far away)."""
    if getattr(mesh, "metadata", {}).get("texture_filter") != "mipmap_nearest":
        return None
    from pyrender.constants import GLTF
    return pyrender.Sampler(magFilter=GLTF.LINEAR, minFilter=GLTF.LINEAR_MIPMAP_NEAREST)


def object_data(pyrender, obj_id: int, mesh) -> ObjectData:
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise RendererError(f"add_object({obj_id}): mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0 or len(vertices) == 0:
        raise RendererError(f"add_object({obj_id}): the mesh has no faces")
    if not np.all(np.isfinite(vertices)):
        raise RendererError(f"add_object({obj_id}): the mesh has non-finite vertices")
    texcoord = color = texture = None
    base_color = np.full(3, 0.7)
    visual: Any = mesh.visual                     # trimesh's ColorVisuals or TextureVisuals (or None)
    if getattr(visual, "kind", None) == "texture":
        mat = getattr(visual, "material", None)
        image = getattr(mat, "baseColorTexture", None)
        if image is None:
            image = getattr(mat, "image", None)
        if image is not None and getattr(visual, "uv", None) is not None:
            img = np.asarray(image.convert("RGB") if hasattr(image, "convert") else image)
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            texture = pyrender.Texture(source=np.ascontiguousarray(img[:, :, :3]), source_channels="RGB",
                                       sampler=_sampler(pyrender, mesh))
            texcoord = np.asarray(visual.uv, dtype=np.float32)
            base_color = np.ones(3)
    if texture is None:
        vc: Any = None
        if "color" in getattr(mesh, "vertex_attributes", {}):          # OBJ 'v x y z r g b' with UVs
            vc = mesh.vertex_attributes["color"]
        elif getattr(visual, "kind", None) == "vertex":
            vc = visual.vertex_colors
        if vc is not None and len(vc) == len(vertices):
            rgb = _srgb_to_linear(colors_to_unit(vc)[:, :3])
            color = np.hstack([rgb, np.ones((len(rgb), 1))]).astype(np.float32)
            base_color = np.ones(3)
        else:
            main = getattr(getattr(visual, "material", None), "main_color", None)
            if getattr(visual, "kind", None) == "face":
                main = np.asarray(visual.face_colors).mean(axis=0)
            if main is not None:
                base_color = _srgb_to_linear(colors_to_unit(np.asarray(main)[:3]))
    weld = bool(getattr(mesh, "metadata", {}).get("weld_normals", True))   # False: hard edges where split
    return ObjectData(
        positions=vertices.astype(np.float32),
        normals=vertex_normals(vertices, faces, weld=weld, default=(0.0, 0.0, 1.0)), indices=faces.astype(np.uint32), texcoord=texcoord, color=color, texture=texture,
        base_color=base_color, flat=bool(getattr(mesh, "metadata", {}).get("flat_shading", False)))
