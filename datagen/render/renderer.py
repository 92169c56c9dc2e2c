"""Headless offscreen rendering of BOP scenes with pyrender (EGL or OSMesa, no display).

A :class:`Renderer` holds a pyrender scene whose meshes stay uploaded; each :meth:`Renderer.render` only moves
nodes, swaps lights and material factors, draws and reads back. One GL context serves the whole process
(:func:`get_renderer` also keeps one :class:`Renderer` for reuse): EGL cannot be torn down and brought up again
in one process, and PyOpenGL binds to one platform when it is first imported.

Convention:
    - Units: millimetres for meshes, translations and depth; pixels for ``K`` and images.
    - Camera frame: BOP/OpenCV, x right, y down, z forward. ``R_m2c`` (3, 3) and ``t_m2c`` (3,) mm map model
      points into it: ``X_c = R_m2c @ X_m + t_m2c``. Lights are given in this frame too.
    - Pixels: pixel (col i, row j) is centred at integer coordinates (i, j), as ``cv2.projectPoints``; a
      vertex projecting to ``K @ X_c`` lands exactly there. OpenGL samples pixel centres at half-integers,
      so the projection matrix here shifts the principal point by +0.5 px in x and y to compensate.
    - Depth: z of the camera frame in mm (not the distance along the ray), 0 where no object is.

The GL platform and context are :mod:`datagen.render.gl`'s, the pyrender subclasses
:mod:`datagen.render.pyrender_ext`'s, lights and materials :mod:`datagen.render.lighting`'s.

pyrender's offscreen path always draws into a 4x multisampled framebuffer and resolves it, which doubles the
cost on llvmpipe and blends the object's border with the background. Here multisampling is off by default
(``msaa=False``: one single-sampled framebuffer, no resolve); with ``msaa=True`` the colour image is drawn
multisampled and the depth, hence the masks, comes from a second single-sampled depth-only pass, so masks
are binary and exact either way.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry import project_points
from .gl import _STATE, RENDERERS, RendererError, _context, _import_pyrender, resolve_platform
from .gpu_mesh import ObjectData, object_data
from .lighting import DEFAULT_MATERIAL, Lighting, default_lighting
from .pyrender_ext import gl_classes

__all__ = ["Renderer", "RenderOutput", "get_renderer", "DEFAULT_ZNEAR_MM", "DEFAULT_ZFAR_MM"]

log = logging.getLogger(__name__)

DEFAULT_ZNEAR_MM = 10.0
DEFAULT_ZFAR_MM = 10000.0

# OpenCV camera axes (x right, y down, z forward) to OpenGL camera axes (x right, y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


_DEPTH_MAX = 2 ** 24 - 1
_VISIBLE_TOLERANCE_STEPS = 4   # depth-buffer steps between an instance alone and in the scene


def _linear_depth(d_buffer: np.ndarray, znear: float, zfar: float) -> np.ndarray:
    """24-bit depth-buffer values (H, W) uint32 to camera z in mm, float32; 0 where nothing was drawn.

    Window depth d = value / (2**24 - 1) in [0, 1] of a perspective projection with clipping planes znear,
    zfar (mm) gives z = znear * zfar / (zfar - d * (zfar - znear)); computed in float64 on drawn pixels."""
    out = np.zeros(d_buffer.shape, np.float32)
    drawn = d_buffer < _DEPTH_MAX
    d = d_buffer[drawn].astype(np.float64) / _DEPTH_MAX
    out[drawn] = znear * zfar / (zfar - d * (zfar - znear))
    return out


def _pixel_box(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, W: int, H: int,
               znear: float) -> tuple[int, int, int, int] | None:
    """Rows [r0, r1) and columns [c0, c1) of the image that hold every pixel a mesh with vertices ``points``
    (N, 3) mm at pose (R, t) can cover (its projection lies in the hull of its projected vertices; 2 px of
    margin), clipped to the W x H image (empty when it misses the image). None when a vertex is not in front
    of the near plane ``znear`` mm (clipping there moves the projection)."""
    if not (points.astype(np.float64) @ R[2] + t[2] > znear * (1.0 + 1e-3)).all():
        return None
    u, v = project_points(points, R, t, K).T
    c0, c1 = max(int(np.floor(u.min())) - 2, 0), min(int(np.ceil(u.max())) + 3, W)
    r0, r1 = max(int(np.floor(v.min())) - 2, 0), min(int(np.ceil(v.max())) + 3, H)
    return r0, r1, c0, c1


# ----------------------------------------------------------------------------------------------- renderer


_FLAT: dict = {}


def flat_primitives(gl_cls: type, pr) -> type:
    """``gl_cls`` (pyrender's offscreen renderer, :mod:`datagen.render.pyrender_ext`) drawing a primitive whose
    material has ``datagen_flat`` set with pyrender's unlit shader (texture or colour times the base colour
    factor) in colour passes; every other primitive as before. pyrender picks shaders per primitive from
    the pass's flags: this adds FLAT to them for such a primitive (its light uniforms, bound anyway, are
    ignored by the unlit program)."""
    if gl_cls not in _FLAT:
        skip = pr.RenderFlags.DEPTH_ONLY | pr.RenderFlags.SEG

        class FlatPrimitives(gl_cls):
            def _get_primitive_program(self, primitive, flags, program_flags):
                if getattr(primitive.material, "datagen_flat", False) and not flags & skip:
                    flags = flags | pr.RenderFlags.FLAT
                return super()._get_primitive_program(primitive, flags, program_flags)

        _FLAT[gl_cls] = FlatPrimitives
    return _FLAT[gl_cls]


@dataclass
class RenderOutput:
    """One rendered frame.

    color: (H, W, 3) uint8 RGB, black background; None when not requested.
    depth: (H, W) float32 camera z in mm, 0 where no object.
    masks: (N, H, W) bool full (amodal) mask of each instance, in the order given.
    masks_visib: (N, H, W) bool visible mask; disjoint, each within its full mask, union = depth > 0.
    """

    color: np.ndarray | None
    depth: np.ndarray
    masks: np.ndarray
    masks_visib: np.ndarray


class Renderer:
    """Offscreen renderer of object instances at BOP poses (see the module docstring for conventions).

    width, height: image size in pixels (at most :data:`datagen.config.pipeline.MAX_IMAGE_SIDE`; the camera's size and
    ``K`` are checked when the pipeline loads, :mod:`datagen.config.validation`, and relied on here). platform: 'egl' |
    'osmesa' | None (env DATAGEN_GL_PLATFORM, else egl). msaa: 4x multisampled colour (masks and depth stay
    exact). recreate_every: colour frames after which GL resources (and, on OSMesa, the context) are rebuilt to
    bound memory; None: the backend default (OSMesa 300, EGL 0 = never). znear, zfar: clipping planes in mm.
    """

    def __init__(self, width: int, height: int, platform: str | None = None, msaa: bool = False,
                 recreate_every: int | None = None, znear: float = DEFAULT_ZNEAR_MM,
                 zfar: float = DEFAULT_ZFAR_MM):
        self.platform = resolve_platform(platform)
        backend = RENDERERS[self.platform]
        self.recreate_every = backend.default_recreate_every if recreate_every is None else int(recreate_every)
        if self.recreate_every < 0:
            raise RendererError(f"recreate_every must be >= 0, got {recreate_every}")
        if not (0 < znear < zfar and np.isfinite(zfar)):
            raise RendererError(f"clipping planes must satisfy 0 < znear < zfar (mm), got {znear}, {zfar}")
        self.width, self.height = int(width), int(height)
        self.msaa = bool(msaa)
        self.znear, self.zfar = float(znear), float(zfar)
        self._ctx = _context(self.platform)
        self._pr = self._ctx.pyrender
        camera_cls, gl_cls, scene_cls = gl_classes()
        self._gl_cls = flat_primitives(gl_cls, self._pr)
        self._camera = camera_cls(np.eye(3), self.znear, self.zfar)
        self._scene = scene_cls(bg_color=np.zeros(4), ambient_light=np.zeros(3))
        self._scene.add(self._camera, pose=_CV_TO_GL)
        self._objects: dict = {}
        self._light_nodes: list = []
        self._visible: set = set()
        self._frames = 0
        self._gl: Any = None
        self._ctx.make_current()
        self._new_gl()
        self._ctx.renderers.add(self)

    # -- GL resource lifecycle (called by the context on recreate) --

    def _new_gl(self):
        self._gl = self._gl_cls(self.width, self.height)

    def _release_gl(self):
        if self._gl is not None:
            self._gl.delete()
            self._gl = None

    def close(self) -> None:
        """Free this renderer's GL objects (meshes, textures, framebuffers, shaders); the process's context
        stays for other renderers."""
        if self._gl is not None:
            self._ctx.make_current()
            self._release_gl()
        self._ctx.renderers.discard(self)
        if _STATE.shared is self:
            _STATE.shared = None

    def resize(self, width: int, height: int) -> None:
        """Change the image size; only the framebuffers are rebuilt (at the next render)."""
        self.width, self.height = int(width), int(height)

    # -- objects --

    @property
    def object_ids(self) -> list:
        return sorted(self._objects)

    def add_object(self, obj_id: int, mesh) -> None:
        """Register ``mesh`` (trimesh.Trimesh, vertices in mm, model frame) as object ``obj_id``.

        Appearance: a UV texture (TextureVisuals with an image) if present, else vertex colours (ColorVisuals,
        or the ``color`` vertex attribute an OBJ with ``v x y z r g b`` and UVs gets), else the material or
        face colour, else grey. Colours are taken as sRGB. The mesh is uploaded at its first render and stays
        on the GPU; adding an id again replaces it."""
        if isinstance(obj_id, bool) or not isinstance(obj_id, (int, np.integer)):
            raise RendererError(f"add_object: obj_id must be an int, got {obj_id!r}")
        obj_id = int(obj_id)
        data = object_data(self._pr, obj_id, mesh)
        if obj_id in self._objects:
            for _, node, _ in self._objects[obj_id].slots:
                self._scene.remove_node(node)
                self._visible.discard(node)
        self._objects[obj_id] = data
        self._slot(data, 0)

    def _slot(self, data: ObjectData, k: int):
        """Instance slot ``k`` of an object: its own Mesh (own material) over the object's arrays."""
        while len(data.slots) <= k:
            pr = self._pr
            material = pr.MetallicRoughnessMaterial(
                baseColorFactor=np.r_[data.base_color, 1.0], baseColorTexture=data.texture,
                metallicFactor=DEFAULT_MATERIAL["metallic"], roughnessFactor=DEFAULT_MATERIAL["roughness"],
                alphaMode="OPAQUE", doubleSided=False)
            material.datagen_flat = data.flat                  # drawn unlit (flat_primitives)
            prim = pr.Primitive(positions=data.positions, normals=data.normals, texcoord_0=data.texcoord,
                                color_0=data.color, indices=data.indices, material=material)
            mesh = pr.Mesh([prim])
            mesh.is_visible = False
            node = self._scene.add(mesh)
            data.slots.append((mesh, node, material))
        return data.slots[k]

    # -- per-frame state --

    def _set_lighting(self, lighting: Lighting | None):
        pr = self._pr
        lighting = default_lighting() if lighting is None else lighting
        if not isinstance(lighting, Lighting):
            raise RendererError(f"lighting must be a Lighting or None, got {type(lighting).__name__}")
        if not 0.0 <= lighting.ambient <= 1.0:
            raise RendererError(f"Lighting.ambient must be in [0, 1], got {lighting.ambient!r}")
        n_dir = sum(light.kind == "directional" for light in lighting.lights)
        if max(n_dir, len(lighting.lights) - n_dir) > pr.constants.MAX_N_LIGHTS:
            raise RendererError(f"at most {pr.constants.MAX_N_LIGHTS} lights of each kind, got "
                                f"{n_dir} directional and {len(lighting.lights) - n_dir} point")
        for node in self._light_nodes:
            self._scene.remove_node(node)
        self._light_nodes = []
        self._scene.ambient_light = np.full(3, float(lighting.ambient))
        for light in lighting.lights:
            pose = np.eye(4)
            if light.kind == "directional":
                # pyrender lights travel along the node's -z axis
                z = -light.direction
                helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
                x = np.cross(helper, z)
                x /= np.linalg.norm(x)
                pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
                obj = pr.DirectionalLight(color=light.color, intensity=light.intensity)
            else:
                pose[:3, 3] = light.position
                obj = pr.PointLight(color=light.color, intensity=light.intensity)
            self._light_nodes.append(self._scene.add(obj, pose=pose))

    def _apply_material(self, data: ObjectData, material, mat: dict | None):
        m = DEFAULT_MATERIAL if mat is None else mat
        unknown = set(m) - set(DEFAULT_MATERIAL)
        if unknown:
            raise RendererError(f"unknown material key {sorted(unknown)[0]!r} (known: metallic, roughness, "
                                f"color_gain)")
        gain = np.broadcast_to(np.asarray(m.get("color_gain", 1.0), dtype=np.float64), (3,))
        material.baseColorFactor = np.r_[data.base_color * gain, 1.0]
        material.metallicFactor = float(np.clip(m.get("metallic", DEFAULT_MATERIAL["metallic"]), 0.0, 1.0))
        material.roughnessFactor = float(np.clip(m.get("roughness", DEFAULT_MATERIAL["roughness"]), 0.0, 1.0))

    def _show(self, nodes: set):
        for node in self._visible - nodes:
            node.mesh.is_visible = False
        for node in nodes - self._visible:
            node.mesh.is_visible = True
        self._visible = set(nodes)

    def _draw(self, depth_only: bool, multisample: bool = False, box: tuple | None = None):
        """One pass over the visible nodes; returns (colour or None, window depth or None). ``box`` (x, y, w,
        h) GL window px (from the bottom left), a depth-only pass only: cleared, drawn and read there, the depth
        (h, w) rows top to bottom."""
        flags = self._pr.RenderFlags.OFFSCREEN
        if depth_only:
            flags |= self._pr.RenderFlags.DEPTH_ONLY
        gl = self._gl
        gl.viewport_width, gl.viewport_height = self.width, self.height
        gl.multisample_pass = multisample
        gl.read_box = box
        try:
            return gl.render(self._scene, flags)
        finally:
            gl.multisample_pass = False
            gl.read_box = None

    # -- rendering --

    def render(self, instances: Sequence, K, lighting: Lighting | None = None, materials=None,
               need_color: bool = True, masked: int | None = None) -> RenderOutput:
        """Render object instances.

        instances: list of ``(obj_id, R_m2c (3, 3), t_m2c (3,) mm)``; an object may appear several times.
        K: (3, 3) intrinsics in pixels (OpenCV; skew allowed), as ``camera.K`` is checked at load.
        lighting: :class:`Lighting` in the camera frame; None: :func:`default_lighting`.
        materials: None (``DEFAULT_MATERIAL``), one dict for all instances, or a list with a dict (or None)
            per instance, as from :func:`sample_material`.
        need_color: False skips shading and returns ``color=None`` (cheaper).
        masked: only the first ``masked`` instances get masks (None: all); the others (a physics scene's
            ground plane, walls and distractors) are drawn, occlude and have depth, but get none and own no
            pixel: ``masks`` and ``masks_visib`` are then (masked, H, W), and a pixel where such an instance
            is nearest is in no visible mask.

        An object added with ``mesh.metadata["flat_shading"]`` is drawn unlit: its texture or colour times its
        material's ``color_gain`` (a large textured ground plane costs a sixth of a lit one so on a CPU).

        One instance: a single pass; full and visible masks are both ``depth > 0``. Several: also one
        depth-only pass per masked instance alone for its full mask (only in the box of pixels its projection
        can reach; none for an instance wholly outside the image); a scene pixel is visible for the masked
        instance whose lone depth equals the scene depth there (within 4 steps of the 24-bit depth buffer),
        the nearest one on ties.
        """
        if self._gl is None:
            raise RendererError("render() on a closed Renderer; create a new one or use get_renderer()")
        K = np.asarray(K, np.float64)
        assert K.shape == (3, 3), f"K must be (3, 3), got {K.shape}"     # its values: checked at load (camera.K)
        insts = self._check_instances(instances)
        mats = self._check_materials(materials, len(insts))
        H, W = self.height, self.width
        n = len(insts)
        n_masked = n if masked is None else int(masked)
        if not 0 <= n_masked <= n:
            raise RendererError(f"masked must be in [0, {n}] (the instances), got {masked!r}")
        if n == 0:
            color = np.zeros((H, W, 3), np.uint8) if need_color else None
            empty = np.zeros((0, H, W), bool)
            return RenderOutput(color, np.zeros((H, W), np.float32), empty, empty.copy())
        if need_color and self.recreate_every and self._frames >= self.recreate_every:
            log.debug("recreating GL resources after %d colour frames (%s)", self._frames, self.platform)
            self._ctx.recreate()
            self._frames = 0
        self._ctx.make_current()
        self._camera.K = K
        self._camera.znear, self._camera.zfar = self.znear, self.zfar
        used: dict = {}
        nodes = []
        for (obj_id, R, t), mat in zip(insts, mats):
            data = self._objects[obj_id]
            k = used[obj_id] = used.get(obj_id, -1) + 1
            _, node, material = self._slot(data, k)
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = R, t
            self._scene.set_pose(node, pose)
            if need_color:
                self._apply_material(data, material, mat)
            nodes.append(node)
        self._show(set(nodes))

        color = None
        if need_color:
            self._set_lighting(lighting)
            self._frames += 1
            if self.msaa:
                color, _ = self._draw(depth_only=False, multisample=True)
                _, d_buf = self._draw(depth_only=True)
            else:
                color, d_buf = self._draw(depth_only=False)
        else:
            _, d_buf = self._draw(depth_only=True)
        depth = _linear_depth(d_buf, self.znear, self.zfar)

        if n == 1 and n_masked == 1:
            mask = (depth > 0)[None]
            return RenderOutput(color, depth, mask, mask.copy())
        masks, masks_visib = self._masks(nodes[:n_masked], insts[:n_masked], K, d_buf)
        return RenderOutput(color, depth, masks, masks_visib)

    def _masks(self, nodes: list, insts: list, K: np.ndarray, d_buf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Full and visible masks (n, H, W) bool of ``nodes`` (the instances ``insts``) in the drawn scene
        whose depth buffer is ``d_buf`` (H, W): full masks from lone depth-only passes, each cleared, drawn and
        read only in the box that holds the instance's projection (:func:`_pixel_box`; the same values as a
        whole-image pass, which an instance reaching behind the near plane gets); a drawn pixel is visible for
        the node whose lone depth-buffer value equals the scene's (within a few steps; the nearest on ties):
        exact and disjoint."""
        n, (H, W) = len(nodes), d_buf.shape
        lone = np.full((n, H, W), _DEPTH_MAX, np.uint32)
        for i, (node, (obj_id, R, t)) in enumerate(zip(nodes, insts)):
            box = _pixel_box(self._objects[obj_id].positions, R, t, K, W, H, self.znear)
            if box is not None and (box[1] <= box[0] or box[3] <= box[2]):
                continue                                       # wholly outside the image: no pixel, no pass
            self._show({node})
            if box is None:
                lone[i] = self._draw(depth_only=True)[1]
            else:
                r0, r1, c0, c1 = box
                lone[i, r0:r1, c0:c1] = self._draw(depth_only=True, box=(c0, H - r1, c1 - c0, r1 - r0))[1]
        lone_flat = lone.reshape(n, H * W)
        masks = lone_flat < _DEPTH_MAX
        drawn = np.flatnonzero((d_buf.reshape(-1) < _DEPTH_MAX) & masks.any(axis=0))   # only those can be visible
        masks_visib = np.zeros((n, H * W), bool)
        if n:
            diff = np.abs(lone_flat[:, drawn].astype(np.int64) - d_buf.reshape(-1)[drawn].astype(np.int64))
            diff[~masks[:, drawn]] = _DEPTH_MAX + 1
            owner = np.argmin(diff, axis=0)
            ok = diff[owner, np.arange(len(drawn))] <= _VISIBLE_TOLERANCE_STEPS
            masks_visib[owner[ok], drawn[ok]] = True
        return masks.reshape(n, H, W), masks_visib.reshape(n, H, W)

    def _check_instances(self, instances) -> list:
        out = []
        for i, inst in enumerate(instances):
            try:
                obj_id, R, t = inst
            except (TypeError, ValueError):
                raise RendererError(f"instances[{i}] must be (obj_id, R_m2c (3, 3), t_m2c (3,) mm)") from None
            known = not isinstance(obj_id, bool) and isinstance(obj_id, (int, np.integer))
            if not known or int(obj_id) not in self._objects:
                raise RendererError(f"instances[{i}]: object id {obj_id!r} was not added (known: "
                                    f"{self.object_ids}); call add_object first")
            R = np.asarray(R, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64).reshape(-1)
            if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
                raise RendererError(f"instances[{i}]: R_m2c must be finite (3, 3) and t_m2c finite (3,), got "
                                    f"shapes {R.shape} and {t.shape}")
            out.append((int(obj_id), R, t))
        return out

    @staticmethod
    def _check_materials(materials, n: int) -> list:
        if materials is None or isinstance(materials, dict):
            return [materials] * n
        materials = list(materials)
        if len(materials) != n:
            raise RendererError(f"materials must be None, a dict, or one dict per instance ({n}), got "
                                f"{len(materials)}")
        for i, m in enumerate(materials):
            if m is not None and not isinstance(m, dict):
                raise RendererError(f"materials[{i}] must be a dict or None, got {type(m).__name__}")
        return materials


def get_renderer(width: int, height: int, platform: str | None = None, msaa: bool = False,
                 recreate_every: int | None = None) -> Renderer:
    """The process-wide :class:`Renderer`, created at the first call and reused after (its objects stay
    registered). A different size resizes it (framebuffers only); ``msaa`` and ``recreate_every`` (None: the
    backend default) are switched in place. A different platform than the process's raises
    :class:`RendererError`."""
    name = resolve_platform(platform)
    shared = _STATE.shared
    if shared is not None and shared._gl is not None:
        if shared.platform != name:
            _import_pyrender(name)  # raises the one-platform-per-process error
        if (shared.width, shared.height) != (width, height):
            shared.resize(width, height)
        shared.msaa = bool(msaa)
        if recreate_every is not None:
            if int(recreate_every) < 0:
                raise RendererError(f"recreate_every must be >= 0, got {recreate_every}")
            shared.recreate_every = int(recreate_every)
        return shared
    _STATE.shared = Renderer(width, height, platform=name, msaa=msaa, recreate_every=recreate_every)
    return _STATE.shared
