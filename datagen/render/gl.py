"""The process's GL platform and context: EGL or OSMesa, headless, one platform and one context per process.

Backends (``RENDERERS``): ``egl`` (default; Mesa's llvmpipe on a CPU, or a GPU driver) and ``osmesa``
(software). Chosen by argument, else the environment variable ``DATAGEN_GL_PLATFORM``, else ``egl``.
``PYOPENGL_PLATFORM`` is set here, before pyrender and OpenGL are first imported, so start the renderer
before anything else imports OpenGL. EGL cannot be torn down and brought up again in one process, and
PyOpenGL binds to one platform when it is first imported: :data:`_STATE` keeps the platform, the context
and the shared renderer of the process. On EGL the device follows :mod:`datagen.render.egl_devices`.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import sys
import weakref
from dataclasses import dataclass

import numpy as np

from ..errors import DatagenError

__all__ = ["RendererError", "RENDERERS", "available_backends", "resolve_platform", "ENV_PLATFORM",
           "DEFAULT_PLATFORM"]

log = logging.getLogger(__name__)

ENV_PLATFORM = "DATAGEN_GL_PLATFORM"
DEFAULT_PLATFORM = "egl"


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


def resolve_platform(platform: str | None = None) -> str:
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
        self.platform: str | None = None
        self.pyrender = None
        self.context: _GLContext | None = None
        self.shared = None                 # the process's shared datagen.render.renderer.Renderer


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
        np.infty = np.inf  # type: ignore[attr-defined]  # a shim: numpy 2 (and its stubs) dropped np.infty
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
        self.renderers: weakref.WeakSet = weakref.WeakSet()      # the datagen.render.renderer.Renderer objects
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

