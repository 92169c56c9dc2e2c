"""pyrender subclasses over pyrender 0.1.45's private API: an OpenCV camera, framebuffers that skip the
multisample resolve (and read 24-bit depth as integers), and a scene that binds lights and meshes in the
order they were added (the same bytes for the same frame in any process).

They are defined when first asked for (:func:`gl_classes`), once pyrender is imported on the process's
platform, and only for the pyrender version they were written against (:data:`PATCHED_PYRENDER`).
"""

from __future__ import annotations

import os

import numpy as np

from .gl import RendererError

__all__ = ["gl_classes", "PATCHED_PYRENDER", "MSAA_SAMPLES"]

MSAA_SAMPLES = 4
PATCHED_PYRENDER = ("0.1.45",)      # the versions whose private API these classes override


def _check_version(pyrender) -> None:
    version = getattr(pyrender, "__version__", None)
    if version is None:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as dist_version
        try:
            version = dist_version("pyrender")
        except PackageNotFoundError:
            version = "unknown"
    if version not in PATCHED_PYRENDER:
        raise RendererError(f"pyrender {version} is installed; datagen's rendering extends pyrender "
                            f"{', '.join(PATCHED_PYRENDER)}'s private API (pip install pyrender==0.1.45)")


_CLASSES: dict[str, type] = {}   # camera, renderer, scene


def gl_classes():
    """pyrender subclasses, defined once pyrender is imported: the camera, the framebuffer handling and the
    scene (nodes in a fixed order)."""
    if _CLASSES:
        return _CLASSES["camera"], _CLASSES["renderer"], _CLASSES["scene"]
    import pyrender
    from OpenGL import GL
    _check_version(pyrender)
    scene, camera, renderer = _scene_class(pyrender), _camera_class(pyrender), _renderer_class(pyrender, GL)
    _CLASSES["camera"], _CLASSES["renderer"], _CLASSES["scene"] = camera, renderer, scene
    return camera, renderer, scene


def _scene_class(pyrender):
    """The scene class (nodes in a fixed order) over this process's pyrender."""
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

    return FixedOrderScene


def _camera_class(pyrender):
    """The OpenCV camera class over this process's pyrender."""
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

    return OpenCVCamera


def _program_cache_class(pyrender):
    """The shader cache class of :func:`_renderer_class`."""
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

    return ProgramCache


def _renderer_class(pyrender, GL):
    """The renderer class (own framebuffers, shader cache) over this process's pyrender and OpenGL."""
    ProgramCache = _program_cache_class(pyrender)

    class FBORenderer(pyrender.Renderer):
        """pyrender's renderer with its own offscreen framebuffers: single-sampled unless
        ``multisample_pass`` is set, no resolve blit when single-sampled, float64 depth linearisation,
        a shader cache that hits on every platform (:class:`ProgramCache`), and no GL calls from
        ``__del__`` (resources are freed by :meth:`delete` only)."""

        def __init__(self, width, height):
            super().__init__(width, height)
            self._program_cache = ProgramCache()
            self.multisample_pass = False
            self.read_box = None  # (x, y, w, h) GL window px: a depth-only pass cleared, drawn and read there only
            self._fbos = {}   # samples -> (framebuffer, colour rb, depth rb, (w, h))

        def __del__(self):
            pass

        def render(self, scene, flags, seg_node_map=None):
            box = self.read_box
            if box is None:
                return super().render(scene, flags, seg_node_map)
            if not flags & pyrender.RenderFlags.DEPTH_ONLY or self.multisample_pass:
                raise RendererError("read_box is for single-sampled depth-only passes")
            GL.glEnable(GL.GL_SCISSOR_TEST)      # the clear and the draw touch the box only
            GL.glScissor(*box)
            try:
                return super().render(scene, flags, seg_node_map)
            finally:
                GL.glDisable(GL.GL_SCISSOR_TEST)

        def _fbo(self, samples):
            dims = (self.viewport_width, self.viewport_height)
            fbo = self._fbos.get(samples)
            if fbo is not None and fbo[3] != dims:
                self._delete_fbo(samples)
                fbo = None
            if fbo is None:
                fbo = self._fbos[samples] = _new_fbo(GL, samples, dims)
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
            single-sampled framebuffer. With ``read_box`` (a depth-only pass) the depth is the box's (h, w)."""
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
            x, y, w, h = self.read_box or (0, 0, w, h)
            buf = GL.glReadPixels(x, y, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_UNSIGNED_INT)
            depth = (np.frombuffer(buf, dtype=np.uint32).reshape(h, w)[::-1] >> 8)
            color = None if flags & pyrender.RenderFlags.DEPTH_ONLY else _read_color(GL, w, h)
            return color, depth

    return FBORenderer


def _new_fbo(GL, samples: int, dims: tuple) -> tuple:
    """A framebuffer with an RGBA8 colour and a 24-bit depth renderbuffer of ``dims`` (w, h), multisampled
    when ``samples``, bound as the draw target: (framebuffer, colour rb, depth rb, dims)."""
    cb, db = GL.glGenRenderbuffers(2)
    for rb, fmt in ((cb, GL.GL_RGBA8), (db, GL.GL_DEPTH_COMPONENT24)):
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
        if samples:
            GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, *dims)
        else:
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, *dims)
    fb = GL.glGenFramebuffers(1)
    GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fb)
    GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, cb)
    GL.glFramebufferRenderbuffer(GL.GL_DRAW_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, db)
    status = GL.glCheckFramebufferStatus(GL.GL_DRAW_FRAMEBUFFER)
    if status != GL.GL_FRAMEBUFFER_COMPLETE:
        raise RendererError(f"offscreen framebuffer {dims[0]}x{dims[1]} with {samples} samples is "
                            f"incomplete (status 0x{int(status):x})")
    return fb, cb, db, dims


def _read_color(GL, w, h) -> np.ndarray:
    buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
    return np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)[::-1].copy()
