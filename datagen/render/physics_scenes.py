"""Frames of physics scenes (docs/design.md, Physics scenes): ``train_physics``, and ``test`` / ``val`` with
``kind: physics``.

Image ``i`` of such a split is view ``i % views`` of scene ``i // views`` (``views``: ``train_physics.views``).
A scene is simulated once per worker (:func:`datagen.scene.physics_scene.simulate_scene`, seeded with
``[seed, 0, split code, scene, attempt]``) and kept in the worker's context, so its other views reuse it; each
view draws its camera, its lights and the background behind the ground plane from the image's own generator.
The scene's objects, its distractors, its ground plane and its walls are rendered together by the project's
renderer: the plane, the walls and the distractors are objects of ids below zero (object ids are >= 1), drawn
and occluding, with depth, but with no mask and no ground-truth row (``Renderer.render(masked=...)``); the
plane is drawn unlit (a lit textured plane over the whole image costs about six times as much on a CPU),
its colour times the view's lights' diffuse shading at the scene's centre (:func:`plane_gain`); the image is
composited over a background where nothing is drawn. Ground truth as in ``test``: pose, full and
visible masks, keypoints, boxes, depth (the plane included), plus the camera's world pose
(``cam_R_w2c`` / ``cam_t_w2c``) and the scene's record (``scene_physics.json``).
"""

from __future__ import annotations

import itertools
import logging
import re
from pathlib import Path

import numpy as np
import trimesh

from ..bop.layout import refuse_linked_folder
from ..config.pipeline import PipelineConfig, distractor_folder, distractor_source_key
from ..config.splits import SPLITS
from ..frame import Frame, Instance
from ..geometry import bbox_obj, project_points
from ..models.mesh import load_mesh
from ..scene import physics
from ..scene.distractors import folder_mesh_files, mesh_files
from ..scene.physics_scene import Distractor, PhysicsScene, check_bin, sample_camera, simulate_scene, view_cone_deg
from .context import GenContext
from .lighting import sample_lighting, sample_material

__all__ = ["physics_frame", "test_physics_frame", "val_physics_frame", "prepare_collision", "check_physics_inputs",
           "collision_dir", "plane_mesh", "walls_mesh", "plane_gain", "distractor_meshes", "PLANE_ID", "WALLS_ID",
           "DISTRACTOR_ID"]

log = logging.getLogger(__name__)

#: renderer ids of the scenery (object ids are >= 1): the plane, the walls, distractor k at DISTRACTOR_ID - k
PLANE_ID, WALLS_ID, DISTRACTOR_ID = -1, -2, -100
WALL_MM = 20.0                         # rendered wall thickness, outside the bin's inner size


def collision_dir(root: Path) -> Path:
    """Where a dataset keeps its convex decompositions: ``models/collision/``."""
    return Path(root) / "models" / "collision"


def _textured(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, image: np.ndarray,
              weld: bool = True, flat: bool = False) -> trimesh.Trimesh:
    from PIL import Image
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(np.ascontiguousarray(image)))
    mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
    mesh.metadata["weld_normals"] = weld
    mesh.metadata["flat_shading"] = flat
    mesh.metadata["texture_filter"] = "mipmap_nearest"
    return mesh


def plane_mesh(texture: np.ndarray, half_mm: float, tile_mm: float) -> trimesh.Trimesh:
    """The ground plane: a square of side 2 ``half_mm`` at z = 0 (world, mm) facing +z, its texture (H, W, 3)
    uint8 repeated every ``tile_mm`` along x (and tile_mm H / W along y, square texels); drawn unlit
    (``flat_shading``), its material's gain standing for the light (:func:`plane_gain`)."""
    h = float(half_mm)
    v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    tile_y = tile_mm * texture.shape[0] / texture.shape[1]
    uv = np.c_[v[:, 0] / tile_mm, v[:, 1] / tile_y]
    return _textured(v, np.array([[0, 1, 2], [0, 2, 3]]), uv, texture, flat=True)


def walls_mesh(bin_mm: tuple, texture: np.ndarray, tile_mm: float, thickness: float = WALL_MM) -> trimesh.Trimesh:
    """The bin's four walls (world, mm): boxes whose inner faces are at x = +-x/2 and y = +-y/2 (the
    simulator's walls), ``bin_mm[2]`` high, ``thickness`` thick outward; every face textured with ``texture``
    (a planar map, ``tile_mm`` per repeat) and shaded flat."""
    sx, sy, hgt = bin_mm
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    for ax, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        if ax == 0:
            ext = np.array([thickness, sy + 2 * thickness, hgt])
            centre = np.array([sign * (sx / 2 + thickness / 2), 0.0, hgt / 2])
        else:
            ext = np.array([sx + 2 * thickness, thickness, hgt])
            centre = np.array([0.0, sign * (sy / 2 + thickness / 2), hgt / 2])
        box = trimesh.creation.box(extents=ext)
        tri = box.vertices[box.faces] + centre                    # (F, 3, 3): a face's own vertices
        normal = np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])).argmax(1)
        for f, n in zip(tri, normal):
            keep = [a for a in range(3) if a != n]
            uvs.append(f[:, keep] / tile_mm)
            faces.append(np.arange(3) + 3 * len(faces))
            verts.append(f)
    return _textured(np.concatenate(verts), np.stack(faces), np.concatenate(uvs), texture, weld=False)


def plane_gain(lighting, R_w2c: np.ndarray, t_w2c: np.ndarray, centroid_w: np.ndarray, material: dict) -> np.ndarray:
    """(3,) the colour factor of the ground plane, drawn unlit (its texture times this): the diffuse part of
    the renderer's PBR shading of a dielectric plane at the point below the scene's centroid, ambient + sum
    over the lights of n.l radiance (1 - F0)^2 (1 - metallic) / pi (F0 = 0.04; radiance: a directional light's
    intensity, a point light's intensity / d^2, d mm, times its colour), times the material's colour gain, in
    sRGB terms (^(1 / 2.2), as the shader writes its colour). Exact for directional lights; a point light's
    fall-off across the plane is left out, as is the specular part."""
    n = R_w2c[:, 2]                                                 # the plane's normal, camera frame
    p = R_w2c @ np.array([centroid_w[0], centroid_w[1], 0.0]) + t_w2c
    k = (1 - 0.04) ** 2 * (1 - float(material["metallic"])) / np.pi
    f = np.full(3, float(lighting.ambient))
    for light in lighting.lights:
        if light.kind == "directional":
            f += max(float(-light.direction @ n), 0.0) * light.intensity * k * light.color
        else:
            to = light.position - p
            d2 = max(float(to @ to), 1e-6)
            f += max(float(to @ n), 0.0) / np.sqrt(d2) * light.intensity / d2 * k * light.color
    return (f * float(material["color_gain"])) ** (1 / 2.2)


def distractor_meshes(distractors: list, poses: list) -> list:
    """The distractors of a scene as render meshes in world coordinates (mm): the vertex-coloured ones
    (procedural shapes) merged into one mesh, one draw instead of one each (a draw costs milliseconds on a
    CPU); each textured one on its own. Normals stay as each mesh has its vertices (smooth where shared, hard
    where split)."""
    merged: list[trimesh.Trimesh] = []
    out: list[trimesh.Trimesh] = []
    for d, (R, t) in zip(distractors, poses):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        mesh = d.mesh.copy()
        mesh.apply_transform(T)
        (merged if getattr(mesh.visual, "kind", None) == "vertex" else out).append(mesh)
    if merged:
        one: trimesh.Trimesh = trimesh.util.concatenate(merged)   # type: ignore[assignment]  # Trimesh in, Trimesh out
        one.metadata["weld_normals"] = False
        out.insert(0, one)
    return out


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-]+", "_", name) or "mesh"


def check_physics_inputs(cfg: PipelineConfig, meshes: dict) -> None:
    """What needs the meshes, before anything is written (ConfigError, one line): a distractor folder that is
    missing or holds no .ply / .obj mesh, and a bin narrower than an object's bounding sphere (or the largest
    procedural distractor's). ``meshes``: {obj_id: Mesh}."""
    p = cfg.train_physics
    folder = distractor_folder(cfg)
    radii = {f"object {oid}": float(np.linalg.norm(m.vertices, axis=1).max()) for oid, m in meshes.items()}
    if folder is None:
        radii["a distractor"] = float(p.distractors.size_mm[1]) / 2
    else:
        folder_mesh_files(folder, distractor_source_key("train_physics"))
    check_bin(p, radii)


def _object_bodies(ctx: GenContext, root: Path) -> dict:
    return {oid: physics.Body(oid, physics.convex_decomposition(m.vertices, m.faces, collision_dir(root),
                                                                f"obj_{oid:06d}"), m.vertices, m.faces)
            for oid, m in sorted(ctx.meshes.items())}


def _folder_distractors(cfg: PipelineConfig, root: Path) -> list | None:
    folder = distractor_folder(cfg)
    if folder is None:
        return None
    out = []
    for k, f in enumerate(mesh_files(folder)):
        m = load_mesh(f, units="mm")
        col = physics.convex_decomposition(m.vertices, m.faces, collision_dir(root), f"distractor_{_safe(f.stem)}")
        out.append(Distractor(m.render, physics.Body(f"distractor {k}", col, m.vertices, m.faces, mass=0.1)))
    return out


def prepare_collision(ctx: GenContext, root: Path) -> None:
    """Make the convex decompositions of the objects (and of a distractor folder's meshes) once, in the
    parent, before the workers start: ``models/collision/``, by mesh content (kept across runs and resumes)."""
    refuse_linked_folder(collision_dir(root))
    _object_bodies(ctx, root)
    _folder_distractors(ctx.cfg, root)


class _State:
    """A worker's physics: one pybullet world, the objects' bodies and hulls, the distractor folder's meshes,
    the camera's view cone, and the last scene made (its views come in a row)."""
    _made = itertools.count()

    def __init__(self, ctx: GenContext, root: Path):
        self.token = next(self._made)                   # which state's scenery the renderer holds
        self.world = physics.World()
        self.bodies = _object_bodies(ctx, root)
        self.folder = _folder_distractors(ctx.cfg, root)
        self.cone = view_cone_deg(ctx.K, ctx.cfg.camera.width, ctx.cfg.camera.height)
        self.key: tuple[str, int] | None = None
        self.scene: PhysicsScene | None = None
        self.materials: list[dict] | None = None
        self.clutter: list = []                         # the scene's distractors to render, world coordinates


def _state(ctx: GenContext, root: Path) -> _State:
    st = ctx.cache.get("physics")
    if st is None:
        st = ctx.cache["physics"] = _State(ctx, Path(root))
    return st


def _scene(ctx: GenContext, st: _State, split: str, scene_id: int, backgrounds):
    """The scene ``scene_id`` of ``split`` (simulated, or the one kept) and its materials (objects, distractors,
    plane, walls)."""
    key = (split, scene_id)
    if st.key != key:
        cfg = ctx.cfg
        code = SPLITS[split].code
        scene = simulate_scene(st.world, lambda a: np.random.default_rng([int(cfg.seed), 0, code, scene_id, a]),
                               cfg.train_physics, st.bodies, ctx.hull, backgrounds, st.cone, st.folder,
                               name=f"{split} scene {scene_id}")
        st.clutter = distractor_meshes(scene.distractors, scene.distractor_poses)
        n = len(scene.obj_ids) + len(st.clutter) + 2
        st.materials = [sample_material(scene.rng, cfg.render.material) for _ in range(n)]
        st.key, st.scene = key, scene
    return st.scene, st.materials


def _upload(ctx: GenContext, st: _State):
    """The renderer with this scene's plane, walls and distractors added (once per scene and renderer)."""
    rend = ctx.renderer
    tag = (st.token, st.key)
    if getattr(rend, "_datagen_scenery", None) != tag:
        scene, p = st.scene, ctx.cfg.train_physics
        if scene is None:
            raise RuntimeError("the renderer's scenery is uploaded before a scene is made")
        tile = 2.0 * p.area_mm
        half = max(1500.0, 2.0 * float(p.camera.distance_mm[1]))
        rend.add_object(PLANE_ID, plane_mesh(scene.plane_texture, half, tile))
        if scene.bin_mm is not None and scene.wall_texture is not None:
            rend.add_object(WALLS_ID, walls_mesh(scene.bin_mm, scene.wall_texture, tile))
        for k, mesh in enumerate(st.clutter):
            rend.add_object(DISTRACTOR_ID - k, mesh)
        rend._datagen_scenery = tag
    return rend


def _frame(ctx: GenContext, rng: np.random.Generator, root, index: int, split: str, backgrounds) -> Frame:
    views = ctx.cfg.train_physics.views
    st = _state(ctx, root)
    scene, materials = _scene(ctx, st, split, index // views, backgrounds)
    rend = _upload(ctx, st)
    R_w2c, t_w2c = sample_camera(rng, ctx.cfg.train_physics.camera, scene.centroid, scene.points, ctx.K,
                                 (ctx.cfg.camera.width, ctx.cfg.camera.height))
    insts = [(oid, R_w2c @ R, R_w2c @ t + t_w2c) for oid, (R, t) in zip(scene.obj_ids, scene.object_poses)]
    scenery = [(DISTRACTOR_ID - k, R_w2c, t_w2c) for k in range(len(st.clutter))]     # in world coordinates
    mats = materials[:len(insts) + len(scenery)]            # objects, distractors, (walls,) plane
    if scene.bin_mm is not None:
        scenery.append((WALLS_ID, R_w2c, t_w2c))
        mats.append(materials[-1])
    lighting = sample_lighting(rng, ctx.cfg.render.lighting, R_w2c @ scene.centroid + t_w2c)
    scenery.append((PLANE_ID, R_w2c, t_w2c))                # drawn unlit, times the lights' gain
    mats.append({"color_gain": plane_gain(lighting, R_w2c, t_w2c, scene.centroid, materials[-2])})
    out = rend.render(insts + scenery, ctx.K, lighting=lighting, materials=mats, masked=len(insts))
    rgb, empty = out.color, out.depth == 0
    if empty.any():                     # beyond the plane's far edge (a low camera): a background, no blur
        np.copyto(rgb, backgrounds.sample(rng), where=empty[..., None])
    instances = [Instance(obj_id=oid, R_m2c=R, t_m2c=t, mask=out.masks[j], mask_visib=out.masks_visib[j],
                          kpts_2d=project_points(ctx.kpts_3d[oid], R, t, ctx.K),
                          bbox_obj=bbox_obj(ctx.hull[oid], R, t, ctx.K)) for j, (oid, R, t) in enumerate(insts)]
    return Frame(rgb=rgb, K=ctx.K.copy(), instances=instances, depth=out.depth, R_w2c=R_w2c, t_w2c=t_w2c,
                 scene_record=scene.record)


def physics_frame(ctx: GenContext, rng: np.random.Generator, root, index: int) -> Frame:
    """Image ``index`` of ``train_physics``: over the training backgrounds (plane, walls and behind)."""
    return _frame(ctx, rng, root, index, "train_physics", ctx.backgrounds)


def test_physics_frame(ctx: GenContext, rng: np.random.Generator, root, index: int) -> Frame:
    """Image ``index`` of ``test`` with ``kind: physics``: over the test backgrounds, from the test split's seeds."""
    return _frame(ctx, rng, root, index, "test", ctx.test_backgrounds)


def val_physics_frame(ctx: GenContext, rng: np.random.Generator, root, index: int) -> Frame:
    """Image ``index`` of ``val`` with ``kind: physics``: over the val backgrounds, from the val split's seeds."""
    bg = ctx.val_backgrounds if ctx.val_backgrounds is not None else ctx.test_backgrounds
    return _frame(ctx, rng, root, index, "val", bg)
