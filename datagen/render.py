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

Backends (``RENDERERS``): ``egl`` (default; Mesa's llvmpipe on a CPU, or a GPU driver) and ``osmesa``
(software). Chosen by argument, else the environment variable ``DATAGEN_GL_PLATFORM``, else ``egl``.
``PYOPENGL_PLATFORM`` is set here, before pyrender and OpenGL are first imported, so import this module's
renderer before anything else imports OpenGL.

pyrender's offscreen path always draws into a 4x multisampled framebuffer and resolves it, which doubles the
cost on llvmpipe and blends the object's border with the background. Here multisampling is off by default
(``msaa=False``: one single-sampled framebuffer, no resolve); with ``msaa=True`` the colour image is drawn
multisampled and the depth, hence the masks, comes from a second single-sampled depth-only pass, so masks
are binary and exact either way.
"""

from __future__ import annotations

import ctypes.util
import logging
import math
import os
import sys
import weakref
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .config import DatagenError

__all__ = [
    "RendererError", "RENDERERS", "available_backends", "resolve_platform", "Renderer", "RenderOutput",
    "get_renderer", "Light", "Lighting", "default_lighting", "sample_lighting", "sample_material",
    "kelvin_to_rgb", "DEFAULT_MATERIAL", "DEFAULT_ZNEAR_MM", "DEFAULT_ZFAR_MM", "ENV_PLATFORM",
]

log = logging.getLogger(__name__)

ENV_PLATFORM = "DATAGEN_GL_PLATFORM"
DEFAULT_PLATFORM = "egl"
DEFAULT_ZNEAR_MM = 10.0
DEFAULT_ZFAR_MM = 10000.0
MSAA_SAMPLES = 4
DEFAULT_MATERIAL = {"metallic": 0.0, "roughness": 0.7, "color_gain": 1.0}

# OpenCV camera axes (x right, y down, z forward) to OpenGL camera axes (x right, y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class RendererError(DatagenError, ValueError, RuntimeError):
    """A GL platform is unknown or cannot start, or a render request is invalid. One line, naming the
    platform or value and the fix."""


# ----------------------------------------------------------------------------------------------- backends


@dataclass(frozen=True)
class _Backend:
    name: str
    library: str               # name for ctypes.util.find_library
    install: str               # the fix, for error messages
    default_recreate_every: int


RENDERERS = {
    "egl": _Backend("egl", "EGL", "apt-get install libegl1 libgl1-mesa-dri (Mesa's software EGL), "
                    "or use DATAGEN_GL_PLATFORM=osmesa", 0),
    "osmesa": _Backend("osmesa", "OSMesa", "apt-get install libosmesa6", 300),
}


def available_backends() -> list:
    """Names of the platforms in ``RENDERERS`` whose GL library is installed (and, once this process has
    chosen its platform, only that one)."""
    if _STATE.platform is not None:
        return [_STATE.platform]
    return [name for name, b in RENDERERS.items() if ctypes.util.find_library(b.library) is not None]


def resolve_platform(platform: Optional[str] = None) -> str:
    """The platform name: ``platform``, else env ``DATAGEN_GL_PLATFORM``, else ``'egl'``.

    Raises :class:`RendererError` for a name not in ``RENDERERS``."""
    source = "argument"
    if platform is None:
        platform, source = os.environ.get(ENV_PLATFORM) or DEFAULT_PLATFORM, ENV_PLATFORM
    name = str(platform).strip().lower()
    if name not in RENDERERS:
        raise RendererError(f"unknown GL platform {platform!r} (from {source}); choose one of: "
                            f"{', '.join(RENDERERS)}")
    return name


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]


class _ProcessState:
    """The process-wide GL state: the platform chosen at first import, the context, the shared Renderer."""

    def __init__(self):
        self.platform: Optional[str] = None
        self.pyrender = None
        self.context: Optional[_GLContext] = None
        self.shared: Optional[Renderer] = None


_STATE = _ProcessState()


def _import_pyrender(name: str):
    """Import pyrender bound to GL platform ``name`` (sets PYOPENGL_PLATFORM first)."""
    if _STATE.platform is not None:
        if _STATE.platform != name:
            raise RendererError(f"GL platform '{name}' requested but this process already uses "
                                f"'{_STATE.platform}' (one GL platform per process); start another process "
                                f"with {ENV_PLATFORM}={name}")
        return _STATE.pyrender
    backend = RENDERERS[name]
    if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM") != name:
        raise RendererError(f"GL platform '{name}' cannot start: OpenGL was already imported with "
                            f"PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')!r}; create the renderer "
                            f"before anything imports OpenGL, or set PYOPENGL_PLATFORM={name}")
    if ctypes.util.find_library(backend.library) is None:
        raise RendererError(f"GL platform '{name}' cannot start: lib{backend.library} not found; "
                            f"{backend.install}")
    os.environ["PYOPENGL_PLATFORM"] = name
    if not hasattr(np, "infty"):  # pyrender 0.1.45 uses np.infty, removed in numpy 2
        np.infty = np.inf
    try:
        import pyrender
    except Exception as exc:  # noqa: BLE001 - any import failure means the platform cannot start
        raise RendererError(f"GL platform '{name}' cannot start: importing pyrender failed "
                            f"({_one_line(exc)}); {backend.install}") from None
    _STATE.platform = name
    _STATE.pyrender = pyrender
    return pyrender


class _GLContext:
    """The process's GL context on one platform; every :class:`Renderer` draws in it."""

    def __init__(self, name: str):
        self.name = name
        self.backend = RENDERERS[name]
        self.pyrender = _import_pyrender(name)
        self.renderers: "weakref.WeakSet[Renderer]" = weakref.WeakSet()
        self.platform = None
        self.cuda_ordinal = None          # the CUDA device EGL renders on (None: not an NVIDIA device)
        self._start()

    def _start(self):
        try:
            if self.name == "egl":
                from pyrender.platforms import egl
                from .egl_devices import choose_device
                device, self.cuda_ordinal = choose_device(egl)
                platform = egl.EGLPlatform(1, 1, device=device)
                platform.init_context()
            else:
                from pyrender.platforms.osmesa import OSMesaPlatform
                platform = OSMesaPlatform(1, 1)
                platform.init_context()
                if not platform._context:
                    raise RuntimeError("OSMesaCreateContextAttribs returned no context")
            platform.make_current()
            from OpenGL import GL
            version = GL.glGetString(GL.GL_VERSION)
            if not version:
                raise RuntimeError("no OpenGL version string, the context is not current")
        except RendererError:
            raise
        except Exception as exc:  # noqa: BLE001 - EGL/OSMesa failures surface as assorted exception types
            raise RendererError(f"GL platform '{self.name}' cannot start ({_one_line(exc)}); "
                                f"{self.backend.install}") from None
        self.platform = platform
        renderer = GL.glGetString(GL.GL_RENDERER).decode(errors="replace")
        log.info("GL context on %s: %s, %s%s", self.name, version.decode(errors="replace"), renderer,
                 "" if self.cuda_ordinal is None else f" (CUDA device {self.cuda_ordinal})")
        if self.name == "egl":
            from .egl_devices import nvidia_gpu_present, renderer_warning
            warning = renderer_warning(renderer, nvidia_gpu_present())
            if warning:
                log.warning(warning)

    def make_current(self):
        self.platform.make_current()

    def recreate(self):
        """Free every renderer's GL objects; on OSMesa also destroy and rebuild the context (frees the memory
        OSMesa accumulates). On EGL the context is kept: destroying one and starting another fails."""
        self.make_current()
        for r in list(self.renderers):
            r._release_gl()
        if self.name == "osmesa":
            self.platform.delete_context()
            self._start()
        for r in list(self.renderers):
            r._new_gl()


def _context(name: str) -> _GLContext:
    if _STATE.context is None:
        _import_pyrender(name)
        _STATE.context = _GLContext(name)
    elif _STATE.context.name != name:
        _import_pyrender(name)  # raises the one-platform-per-process error
    return _STATE.context


# ----------------------------------------------------------------------------------------------- pyrender glue


_CLASSES = {}


def _gl_classes():
    """pyrender subclasses, defined once pyrender is imported: the camera, the framebuffer handling and the
    scene (nodes in a fixed order)."""
    if _CLASSES:
        return _CLASSES["camera"], _CLASSES["renderer"]
    import pyrender
    from OpenGL import GL

    class FixedOrderScene(pyrender.Scene):
        """pyrender's Scene with its lights and meshes handed to the renderer in the order they were added.

        pyrender keeps nodes in sets and gives the renderer ``light_nodes`` as a set union, whose iteration
        order follows the nodes' hashes (their memory addresses). The shader adds the lights up in the
        order they were bound, and float addition is not associative, so a frame with two or more lights of
        one kind (summed onto the other kind's light) came out a pixel level apart in a few pixels depending
        on what the process had allocated before, i.e. on which images its worker had rendered and when.
        Here every node gets a sequence number when added,
        and ``light_nodes`` / ``mesh_nodes`` are lists in that order, so the same frame gives the same bytes
        in any process, whatever it rendered before."""

        def __init__(self, *args, **kwargs):
            self._node_seq = {}
            self._next_seq = 0
            super().__init__(*args, **kwargs)

        def add_node(self, node, parent_node=None):
            super().add_node(node, parent_node=parent_node)
            if node not in self._node_seq:
                self._node_seq[node] = self._next_seq
                self._next_seq += 1

        def _remove_node(self, node):
            super()._remove_node(node)
            self._node_seq.pop(node, None)

        def _ordered(self, nodes):
            return sorted(nodes, key=self._node_seq.__getitem__)

        @property
        def light_nodes(self):
            return self._ordered(self.point_light_nodes | self.spot_light_nodes | self.directional_light_nodes)

        @property
        def mesh_nodes(self):
            return self._ordered(self._mesh_nodes)

    class OpenCVCamera(pyrender.camera.Camera):
        """Pinhole camera from an OpenCV ``K`` (3, 3) px, skew allowed, pixel centres at integers."""

        def __init__(self, K, znear, zfar):
            super().__init__(znear=znear, zfar=zfar)
            self.K = np.asarray(K, dtype=np.float64)

        def get_projection_matrix(self, width=None, height=None):
            K, W, H = self.K, float(width), float(height)
            n, f = self.znear, self.zfar
            cx, cy = K[0, 2] + 0.5, K[1, 2] + 0.5   # GL pixel centres are at half-integers
            P = np.zeros((4, 4))
            P[0, 0] = 2.0 * K[0, 0] / W
            P[0, 1] = -2.0 * K[0, 1] / W
            P[0, 2] = 1.0 - 2.0 * cx / W
            P[1, 1] = 2.0 * K[1, 1] / H
            P[1, 2] = 2.0 * cy / H - 1.0
            P[2, 2] = (f + n) / (n - f)
            P[2, 3] = 2.0 * f * n / (n - f)
            P[3, 2] = -1.0
            return P

    class ProgramCache(pyrender.shader_program.ShaderProgramCache):
        """pyrender's shader cache keyed by shader files and defines only. pyrender also keys by
        ``OpenGL.contextdata.getContext()``, which on OSMesa is a new ctypes pointer at every call (compared
        by identity), so every pass missed the cache and compiled a new program that was never freed
        (~3 MB and a shader compile per colour frame). One cache serves one renderer in one context."""

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            defines = dict(defines or {})
            files = [f for f in (vertex_shader, fragment_shader, geometry_shader) if f is not None]
            key = (tuple(os.path.basename(f) for f in files), tuple(sorted(defines.items())))
            program = self._program_cache.get(key)
            if program is None:
                paths = [os.path.join(self.shader_dir, f) for f in files] + [None] * (3 - len(files))
                program = self._program_cache[key] = pyrender.shader_program.ShaderProgram(
                    vertex_shader=paths[0], fragment_shader=paths[1], geometry_shader=paths[2], defines=defines)
            return program

    class FBORenderer(pyrender.Renderer):
        """pyrender's renderer with its own offscreen framebuffers: single-sampled unless
        ``multisample_pass`` is set, no resolve blit when single-sampled, float64 depth linearisation,
        a shader cache that hits on every platform (:class:`ProgramCache`), and no GL calls from
        ``__del__`` (resources are freed by :meth:`delete` only)."""

        def __init__(self, width, height):
            super().__init__(width, height)
            self._program_cache = ProgramCache()
            self.multisample_pass = False
            self._fbos = {}   # samples -> (framebuffer, colour rb, depth rb, (w, h))

        def __del__(self):
            pass

        def _fbo(self, samples):
            dims = (self.viewport_width, self.viewport_height)
            fbo = self._fbos.get(samples)
            if fbo is not None and fbo[3] != dims:
                self._delete_fbo(samples)
                fbo = None
            if fbo is None:
                cb, db = GL.glGenRenderbuffers(2)
                for rb, fmt in ((cb, GL.GL_RGBA8), (db, GL.GL_DEPTH_COMPONENT24)):
                    GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
                    if samples:
                        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, *dims)
                    else:
                        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, *dims)
                fb = GL.glGenFramebuffers(1)
                GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
                GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0,
                                             GL.GL_RENDERBUFFER, cb)
                GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT,
                                             GL.GL_RENDERBUFFER, db)
                status = GL.glCheckFramebufferStatus(GL.GL_DRAW_FRAMEBUFFER)
                if status != GL.GL_FRAMEBUFFER_COMPLETE:
                    raise RendererError(f"offscreen framebuffer {dims[0]}x{dims[1]} with {samples} samples is "
                                        f"incomplete (status 0x{int(status):x})")
                fbo = self._fbos[samples] = (fb, cb, db, dims)
            return fbo

        def _delete_fbo(self, samples):
            fb, cb, db, _ = self._fbos.pop(samples)
            GL.glDeleteFramebuffers(1, [fb])
            GL.glDeleteRenderbuffers(2, [cb, db])

        # pyrender binds self._main_fb_ms as the draw target after calling this
        def _configure_main_framebuffer(self):
            samples = MSAA_SAMPLES if self.multisample_pass else 0
            fb = self._fbo(samples)[0]
            self._main_fb = self._main_fb_ms = fb
            self._main_fb_dims = (self.viewport_width, self.viewport_height)

        def _delete_main_framebuffer(self):
            for samples in list(self._fbos):
                self._delete_fbo(samples)
            self._main_fb = self._main_fb_ms = None
            self._main_fb_dims = (None, None)

        def _read_main_framebuffer(self, scene, flags):
            """Returns (colour (H, W, 3) uint8 or None, depth-buffer values (H, W) uint32 in [0, 2**24 - 1]
            or None); rows top to bottom. A multisampled pass returns colour only, resolved through the
            single-sampled framebuffer."""
            w, h = self.viewport_width, self.viewport_height
            GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
            if self.multisample_pass:
                src, dst = self._fbos[MSAA_SAMPLES][0], self._fbo(0)[0]
                GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, src)
                GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, dst)
                GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
                GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, dst)
                return _read_color(GL, w, h), None
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._fbos[0][0])
            # 24-bit depth read as 32-bit unsigned (faster than float in Mesa, exact): the top 24 bits
            buf = GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_UNSIGNED_INT)
            depth = (np.frombuffer(buf, dtype=np.uint32).reshape(h, w)[::-1] >> 8)
            color = None if flags & pyrender.RenderFlags.DEPTH_ONLY else _read_color(GL, w, h)
            return color, depth

    _CLASSES["camera"], _CLASSES["renderer"], _CLASSES["scene"] = OpenCVCamera, FBORenderer, FixedOrderScene
    return OpenCVCamera, FBORenderer


def _read_color(GL, w, h) -> np.ndarray:
    buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
    return np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)[::-1].copy()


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


# ----------------------------------------------------------------------------------------------- lighting


def kelvin_to_rgb(temperature_k: float) -> np.ndarray:
    """Linear RGB (3,) float of a black body at ``temperature_k`` (1000..40000 K), scaled to luminance 1.

    Uses the usual piecewise fit of the CIE 1964 black-body colours in sRGB (Tanner Helland's), decoded to
    linear light; 6600 K is about white."""
    t = float(np.clip(temperature_k, 1000.0, 40000.0)) / 100.0
    if t <= 66.0:
        r = 255.0
        g = 99.4708025861 * math.log(t) - 161.1195681661
        b = 0.0 if t <= 19.0 else 138.5177312231 * math.log(t - 10.0) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60.0) ** -0.1332047592
        g = 288.1221695283 * (t - 60.0) ** -0.0755148492
        b = 255.0
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    lum = float(lin @ np.array([0.2126, 0.7152, 0.0722]))
    return lin / lum


@dataclass
class Light:
    """One light, in the camera frame (OpenCV axes).

    kind: ``'directional'`` or ``'point'``.
    intensity: directional: irradiance on a surface facing the light (pyrender units; about 1..5 looks
        right); point: radiant intensity in mm units, the irradiance at distance d mm being intensity / d**2.
    direction: (3,) unit vector, the direction the light travels (directional lights).
    position: (3,) mm (point lights).
    color: (3,) linear RGB, see :func:`kelvin_to_rgb`.
    temperature_k: the colour temperature the colour came from, if any (for the record).
    """

    kind: str
    intensity: float
    direction: Optional[np.ndarray] = None
    position: Optional[np.ndarray] = None
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    temperature_k: Optional[float] = None

    def __post_init__(self):
        if self.kind not in ("directional", "point"):
            raise ValueError(f"Light.kind must be 'directional' or 'point', got {self.kind!r}")
        if not (np.isfinite(self.intensity) and self.intensity >= 0):
            raise ValueError(f"Light.intensity must be finite and >= 0, got {self.intensity!r}")
        self.color = np.asarray(self.color, dtype=np.float64).reshape(3)
        if self.kind == "directional":
            if self.direction is None:
                raise ValueError("a directional Light needs direction (3,)")
            d = np.asarray(self.direction, dtype=np.float64).reshape(3)
            norm = np.linalg.norm(d)
            if not np.isfinite(norm) or norm == 0:
                raise ValueError(f"Light.direction must be a non-zero finite (3,) vector, got {self.direction!r}")
            self.direction = d / norm
        else:
            if self.position is None:
                raise ValueError("a point Light needs position (3,) mm")
            self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(self.position)):
                raise ValueError(f"Light.position must be finite, got {self.position!r}")


@dataclass
class Lighting:
    """Ambient level (0..1, times white) and a list of :class:`Light` in the camera frame."""

    ambient: float = 0.3
    lights: list = field(default_factory=list)


def default_lighting() -> Lighting:
    """The fixed light used when ``lighting`` is None: ambient 0.35 and one white directional light from
    the upper left, behind the camera."""
    return Lighting(ambient=0.35, lights=[Light("directional", 2.5, direction=np.array([0.3, 0.4, 1.0]))])


def _range(cfg_range, key: str, lo_bound: float = 0.0) -> tuple:
    try:
        lo, hi = (float(v) for v in cfg_range)
    except (TypeError, ValueError):
        raise ValueError(f"render.{key} must be a [min, max] pair, got {cfg_range!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo_bound <= lo <= hi):
        raise ValueError(f"render.{key} must be [min, max] with {lo_bound:g} <= min <= max, got {cfg_range!r}")
    return lo, hi


def _hemisphere(rng: np.random.Generator, axis: np.ndarray) -> np.ndarray:
    """A unit vector uniform on the hemisphere around ``axis`` (unit)."""
    v = rng.normal(size=3)
    v /= np.linalg.norm(v)
    return v if v @ axis >= 0 else -v


def sample_lighting(rng: np.random.Generator, cfg, t_m2c=None) -> Lighting:
    """Random lighting from ``cfg`` (:class:`datagen.config.LightingConfig`).

    ambient ~ U(cfg.ambient); the number of lights ~ U{cfg.num_lights} (inclusive); each light comes from a
    random direction on the hemisphere facing the camera (around -t_m2c, or -z without ``t_m2c``); its
    colour from a temperature ~ U(cfg.temperature_k). With probability cfg.point_fraction (and only when
    ``t_m2c`` (3,) mm is given) it is a point light at the object's centre + r * direction, r ~ U(0.5, 1) *
    |t_m2c|, whose irradiance at the object centre is ~ U(cfg.point_intensity); otherwise a directional light
    of irradiance ~ U(cfg.intensity). Each light's irradiance is divided by the number of lights, so the total
    stays in the configured range whatever the count.
    """
    amb = _range(cfg.ambient, "lighting.ambient")
    n_lo, n_hi = _range(cfg.num_lights, "lighting.num_lights")
    if n_lo != int(n_lo) or n_hi != int(n_hi):
        raise ValueError(f"render.lighting.num_lights must be integers, got {cfg.num_lights!r}")
    e_dir = _range(cfg.intensity, "lighting.intensity")
    e_pt = _range(cfg.point_intensity, "lighting.point_intensity")
    temp = _range(cfg.temperature_k, "lighting.temperature_k", 1000.0)
    if not 0.0 <= cfg.point_fraction <= 1.0:
        raise ValueError(f"render.lighting.point_fraction must be in [0, 1], got {cfg.point_fraction!r}")
    axis = np.array([0.0, 0.0, -1.0])
    t = None
    if t_m2c is not None:
        t = np.asarray(t_m2c, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)) or np.linalg.norm(t) == 0:
            raise ValueError(f"sample_lighting: t_m2c must be a finite non-zero (3,) mm vector, got {t_m2c!r}")
        axis = -t / np.linalg.norm(t)
    ambient = float(rng.uniform(*amb))
    n = int(rng.integers(int(n_lo), int(n_hi) + 1))
    lights = []
    for _ in range(n):
        towards = _hemisphere(rng, axis)      # from the object towards the light
        temperature = float(rng.uniform(*temp))
        color = kelvin_to_rgb(temperature)
        if t is not None and rng.random() < cfg.point_fraction:
            r = float(np.linalg.norm(t) * rng.uniform(0.5, 1.0))
            irradiance = float(rng.uniform(*e_pt)) / n
            lights.append(Light("point", irradiance * r * r, position=t + r * towards, color=color,
                                temperature_k=temperature))
        else:
            irradiance = float(rng.uniform(*e_dir)) / n
            lights.append(Light("directional", irradiance, direction=-towards, color=color,
                                temperature_k=temperature))
    return Lighting(ambient=ambient, lights=lights)


def sample_material(rng: np.random.Generator, cfg) -> dict:
    """Random material factors from ``cfg`` (:class:`datagen.config.MaterialConfig`):
    ``{"metallic": float 0..1, "roughness": float 0..1, "color_gain": float}`` (gain multiplies the base
    colour, texture or vertex colours)."""
    out = {}
    for key in ("metallic", "roughness", "color_gain"):
        lo, hi = _range(getattr(cfg, key), f"material.{key}")
        if key != "color_gain" and hi > 1.0:
            raise ValueError(f"render.material.{key} must lie in [0, 1], got {getattr(cfg, key)!r}")
        out[key] = float(rng.uniform(lo, hi))
    return out


# ----------------------------------------------------------------------------------------------- meshes


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _colors01(c) -> np.ndarray:
    c = np.asarray(c)
    if np.issubdtype(c.dtype, np.integer) or c.max(initial=0) > 1.0:
        c = c.astype(np.float64) / 255.0
    return np.clip(c.astype(np.float64), 0.0, 1.0)


def _welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) computed over vertices welded by position, so that vertices split
    at UV seams get the same normal (no shading seams)."""
    _, inverse = np.unique(np.round(vertices, 6), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # length = 2 * area
    acc = np.zeros((inverse.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, inverse[faces[:, k]], fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    acc = np.where(norm > 0, acc / np.where(norm > 0, norm, 1.0), np.array([0.0, 0.0, 1.0]))
    return acc[inverse].astype(np.float32)


@dataclass
class _ObjectData:
    """GPU-ready arrays of one object and its instance slots (one pyrender Mesh + Node per slot)."""

    positions: np.ndarray                 # (V, 3) float32 mm
    normals: np.ndarray                   # (V, 3) float32
    indices: np.ndarray                   # (F, 3) uint32
    texcoord: Optional[np.ndarray]        # (V, 2) float32
    color: Optional[np.ndarray]           # (V, 4) float32 linear RGBA
    texture: object                       # pyrender Texture or None
    base_color: np.ndarray                # (3,) linear RGB
    slots: list = field(default_factory=list)   # of (Mesh, Node, MetallicRoughnessMaterial)


def _object_data(pyrender, obj_id: int, mesh) -> _ObjectData:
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
    visual = mesh.visual
    if getattr(visual, "kind", None) == "texture":
        mat = getattr(visual, "material", None)
        image = getattr(mat, "baseColorTexture", None)
        if image is None:
            image = getattr(mat, "image", None)
        if image is not None and getattr(visual, "uv", None) is not None:
            img = np.asarray(image.convert("RGB") if hasattr(image, "convert") else image)
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            texture = pyrender.Texture(source=np.ascontiguousarray(img[:, :, :3]), source_channels="RGB")
            texcoord = np.asarray(visual.uv, dtype=np.float32)
            base_color = np.ones(3)
    if texture is None:
        vc = None
        if "color" in getattr(mesh, "vertex_attributes", {}):          # OBJ 'v x y z r g b' with UVs
            vc = mesh.vertex_attributes["color"]
        elif getattr(visual, "kind", None) == "vertex":
            vc = visual.vertex_colors
        if vc is not None and len(vc) == len(vertices):
            rgb = _srgb_to_linear(_colors01(vc)[:, :3])
            color = np.hstack([rgb, np.ones((len(rgb), 1))]).astype(np.float32)
            base_color = np.ones(3)
        else:
            main = getattr(getattr(visual, "material", None), "main_color", None)
            if getattr(visual, "kind", None) == "face":
                main = np.asarray(visual.face_colors).mean(axis=0)
            if main is not None:
                base_color = _srgb_to_linear(_colors01(np.asarray(main)[:3]))
    return _ObjectData(
        positions=vertices.astype(np.float32), normals=_welded_vertex_normals(vertices, faces),
        indices=faces.astype(np.uint32), texcoord=texcoord, color=color, texture=texture,
        base_color=base_color)


# ----------------------------------------------------------------------------------------------- renderer


@dataclass
class RenderOutput:
    """One rendered frame.

    color: (H, W, 3) uint8 RGB, black background; None when not requested.
    depth: (H, W) float32 camera z in mm, 0 where no object.
    masks: (N, H, W) bool full (amodal) mask of each instance, in the order given.
    masks_visib: (N, H, W) bool visible mask; disjoint, each within its full mask, union = depth > 0.
    """

    color: Optional[np.ndarray]
    depth: np.ndarray
    masks: np.ndarray
    masks_visib: np.ndarray


def _check_K(K) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise RendererError(f"K must be a finite (3, 3) matrix in pixels, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or np.any(K[2] != [0.0, 0.0, 1.0]):
        raise RendererError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    return K


def _check_size(width, height):
    if int(width) != width or int(height) != height or width < 1 or height < 1 or max(width, height) > 16384:
        raise RendererError(f"image size must be positive integers up to 16384, got {width}x{height}")
    return int(width), int(height)


class Renderer:
    """Offscreen renderer of object instances at BOP poses (see the module docstring for conventions).

    width, height: image size in pixels. platform: 'egl' | 'osmesa' | None (env DATAGEN_GL_PLATFORM, else
    egl). msaa: 4x multisampled colour (masks and depth stay exact). recreate_every: colour frames after
    which GL resources (and, on OSMesa, the context) are rebuilt to bound memory; None: the backend default
    (OSMesa 300, EGL 0 = never). znear, zfar: clipping planes in mm.
    """

    def __init__(self, width: int, height: int, platform: Optional[str] = None, msaa: bool = False,
                 recreate_every: Optional[int] = None, znear: float = DEFAULT_ZNEAR_MM,
                 zfar: float = DEFAULT_ZFAR_MM):
        self.platform = resolve_platform(platform)
        backend = RENDERERS[self.platform]
        self.recreate_every = backend.default_recreate_every if recreate_every is None else int(recreate_every)
        if self.recreate_every < 0:
            raise RendererError(f"recreate_every must be >= 0, got {recreate_every}")
        if not (0 < znear < zfar and np.isfinite(zfar)):
            raise RendererError(f"clipping planes must satisfy 0 < znear < zfar (mm), got {znear}, {zfar}")
        self.width, self.height = _check_size(width, height)
        self.msaa = bool(msaa)
        self.znear, self.zfar = float(znear), float(zfar)
        self._ctx = _context(self.platform)
        self._pr = self._ctx.pyrender
        camera_cls, self._gl_cls = _gl_classes()
        self._camera = camera_cls(np.eye(3), self.znear, self.zfar)
        self._scene = _CLASSES["scene"](bg_color=np.zeros(4), ambient_light=np.zeros(3))
        self._scene.add(self._camera, pose=_CV_TO_GL)
        self._objects: dict = {}
        self._light_nodes: list = []
        self._visible: set = set()
        self._frames = 0
        self._gl = None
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
        self.width, self.height = _check_size(width, height)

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
        data = _object_data(self._pr, obj_id, mesh)
        if obj_id in self._objects:
            for _, node, _ in self._objects[obj_id].slots:
                self._scene.remove_node(node)
                self._visible.discard(node)
        self._objects[obj_id] = data
        self._slot(data, 0)

    def _slot(self, data: _ObjectData, k: int):
        """Instance slot ``k`` of an object: its own Mesh (own material) over the object's arrays."""
        while len(data.slots) <= k:
            pr = self._pr
            material = pr.MetallicRoughnessMaterial(
                baseColorFactor=np.r_[data.base_color, 1.0], baseColorTexture=data.texture,
                metallicFactor=DEFAULT_MATERIAL["metallic"], roughnessFactor=DEFAULT_MATERIAL["roughness"],
                alphaMode="OPAQUE", doubleSided=False)
            prim = pr.Primitive(positions=data.positions, normals=data.normals, texcoord_0=data.texcoord,
                                color_0=data.color, indices=data.indices, material=material)
            mesh = pr.Mesh([prim])
            mesh.is_visible = False
            node = self._scene.add(mesh)
            data.slots.append((mesh, node, material))
        return data.slots[k]

    # -- per-frame state --

    def _set_lighting(self, lighting: Optional[Lighting]):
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

    def _apply_material(self, data: _ObjectData, material, mat: Optional[dict]):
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

    def _draw(self, depth_only: bool, multisample: bool = False):
        """One pass over the visible nodes; returns (colour or None, window depth or None)."""
        flags = self._pr.RenderFlags.OFFSCREEN
        if depth_only:
            flags |= self._pr.RenderFlags.DEPTH_ONLY
        gl = self._gl
        gl.viewport_width, gl.viewport_height = self.width, self.height
        gl.multisample_pass = multisample
        try:
            return gl.render(self._scene, flags)
        finally:
            gl.multisample_pass = False

    # -- rendering --

    def render(self, instances: Sequence, K, lighting: Optional[Lighting] = None, materials=None,
               need_color: bool = True) -> RenderOutput:
        """Render object instances.

        instances: list of ``(obj_id, R_m2c (3, 3), t_m2c (3,) mm)``; an object may appear several times.
        K: (3, 3) intrinsics in pixels (OpenCV; skew allowed).
        lighting: :class:`Lighting` in the camera frame; None: :func:`default_lighting`.
        materials: None (``DEFAULT_MATERIAL``), one dict for all instances, or a list with a dict (or None)
            per instance, as from :func:`sample_material`.
        need_color: False skips shading and returns ``color=None`` (cheaper).

        One instance: a single pass; full and visible masks are both ``depth > 0``. Several: also one
        depth-only pass per instance alone for its full mask; a scene pixel is visible for the instance whose
        lone depth equals the scene depth there (within 4 steps of the 24-bit depth buffer), the nearest
        one on ties.
        """
        if self._gl is None:
            raise RendererError("render() on a closed Renderer; create a new one or use get_renderer()")
        K = _check_K(K)
        insts = self._check_instances(instances)
        mats = self._check_materials(materials, len(insts))
        H, W = self.height, self.width
        n = len(insts)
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

        if n == 1:
            mask = (depth > 0)[None]
            return RenderOutput(color, depth, mask, mask.copy())

        # full masks from lone depth-only passes; a drawn pixel is visible for the instance whose lone
        # depth-buffer value equals the scene's (within a few steps; the nearest on ties): exact and disjoint
        lone = np.empty((n, H * W), np.uint32)
        for i, node in enumerate(nodes):
            self._show({node})
            lone[i] = self._draw(depth_only=True)[1].reshape(-1)
        masks = lone < _DEPTH_MAX
        drawn = np.flatnonzero(d_buf.reshape(-1) < _DEPTH_MAX)
        diff = np.abs(lone[:, drawn].astype(np.int64) - d_buf.reshape(-1)[drawn].astype(np.int64))
        diff[~masks[:, drawn]] = _DEPTH_MAX + 1
        owner = np.argmin(diff, axis=0)
        ok = diff[owner, np.arange(len(drawn))] <= _VISIBLE_TOLERANCE_STEPS
        masks_visib = np.zeros((n, H * W), bool)
        masks_visib[owner[ok], drawn[ok]] = True
        return RenderOutput(color, depth, masks.reshape(n, H, W), masks_visib.reshape(n, H, W))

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


def get_renderer(width: int, height: int, platform: Optional[str] = None, msaa: bool = False,
                 recreate_every: Optional[int] = None) -> Renderer:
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
