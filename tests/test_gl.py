"""datagen.render.gl: which GL platform a process uses (argument, else ``DATAGEN_GL_PLATFORM``, else egl), which are
installed, and the one-platform-per-process rule, checked without starting a context (no display, no GL
library call: the process state and the library lookup are replaced for each test)."""
import sys
import types

import pytest

from datagen.errors import DatagenError
from datagen.render import gl
from datagen.render.gl import (
    DEFAULT_PLATFORM,
    ENV_PLATFORM,
    RENDERERS,
    RendererError,
    available_backends,
    resolve_platform,
)


@pytest.fixture
def fresh(monkeypatch):
    """A process that has not chosen its GL platform yet."""
    monkeypatch.setattr(gl._STATE, "platform", None)
    monkeypatch.setattr(gl._STATE, "pyrender", None)
    monkeypatch.setattr(gl._STATE, "context", None)
    return gl._STATE


def _libraries(monkeypatch, **found):
    """ctypes.util.find_library finds exactly ``found`` ({library name: path})."""
    monkeypatch.setattr(gl.ctypes.util, "find_library", lambda name: found.get(name))


def test_the_platforms():
    assert ENV_PLATFORM == "DATAGEN_GL_PLATFORM" and DEFAULT_PLATFORM == "egl"
    assert list(RENDERERS) == ["egl", "osmesa"]
    assert (RENDERERS["egl"].library, RENDERERS["osmesa"].library) == ("EGL", "OSMesa")
    # EGL cannot be torn down and brought up again in a process: never recreated by default
    assert RENDERERS["egl"].default_recreate_every == 0 and RENDERERS["osmesa"].default_recreate_every == 300
    assert issubclass(RendererError, DatagenError) and issubclass(RendererError, ValueError)


def test_the_argument_wins_then_the_environment_then_egl(monkeypatch):
    monkeypatch.delenv(ENV_PLATFORM, raising=False)
    assert resolve_platform() == "egl"
    monkeypatch.setenv(ENV_PLATFORM, "")
    assert resolve_platform() == "egl"
    monkeypatch.setenv(ENV_PLATFORM, " OSMesa\n")
    assert resolve_platform() == "osmesa"
    assert resolve_platform("EGL") == "egl" and resolve_platform("osmesa") == "osmesa"


def test_an_unknown_platform_is_one_line_naming_where_it_came_from(monkeypatch):
    monkeypatch.setenv(ENV_PLATFORM, "egl")
    with pytest.raises(RendererError) as e:
        resolve_platform("vulkan")
    assert str(e.value) == "unknown GL platform 'vulkan' (from argument); choose one of: egl, osmesa"
    monkeypatch.setenv(ENV_PLATFORM, "wgl")
    with pytest.raises(RendererError) as e:
        resolve_platform()
    assert str(e.value) == "unknown GL platform 'wgl' (from DATAGEN_GL_PLATFORM); choose one of: egl, osmesa"
    assert resolve_platform("osmesa") == "osmesa"          # a good argument is not spoiled by a bad variable


def test_available_backends_are_the_installed_ones_until_one_is_chosen(fresh, monkeypatch):
    _libraries(monkeypatch, EGL="libEGL.so.1")
    assert available_backends() == ["egl"]
    _libraries(monkeypatch, OSMesa="libOSMesa.so.8")
    assert available_backends() == ["osmesa"]
    _libraries(monkeypatch, EGL="libEGL.so.1", OSMesa="libOSMesa.so.8")
    assert available_backends() == ["egl", "osmesa"]
    _libraries(monkeypatch)
    assert available_backends() == []
    fresh.platform = "osmesa"                               # this process chose: only that one is left
    assert available_backends() == ["osmesa"]


def test_one_platform_per_process(fresh, monkeypatch):
    module = types.ModuleType("pyrender")
    fresh.platform, fresh.pyrender = "osmesa", module
    assert gl._import_pyrender("osmesa") is module
    with pytest.raises(RendererError) as e:
        gl._import_pyrender("egl")
    msg = str(e.value)
    assert "'egl' requested but this process already uses 'osmesa'" in msg and "DATAGEN_GL_PLATFORM=egl" in msg
    context = types.SimpleNamespace(name="osmesa")
    fresh.context = context
    assert gl._context("osmesa") is context
    with pytest.raises(RendererError, match="already uses 'osmesa'"):
        gl._context("egl")


def test_opengl_imported_for_another_platform_is_refused(fresh, monkeypatch):
    monkeypatch.setitem(sys.modules, "OpenGL", types.ModuleType("OpenGL"))
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    _libraries(monkeypatch, EGL="libEGL.so.1", OSMesa="libOSMesa.so.8")
    with pytest.raises(RendererError) as e:
        gl._import_pyrender("egl")
    msg = str(e.value)
    assert "OpenGL was already imported with PYOPENGL_PLATFORM='osmesa'" in msg and "\n" not in msg
    assert fresh.platform is None


def test_a_missing_library_or_a_failing_import_names_the_fix(fresh, monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    _libraries(monkeypatch, OSMesa="libOSMesa.so.8")
    with pytest.raises(RendererError) as e:
        gl._import_pyrender("egl")
    assert str(e.value) == ("GL platform 'egl' cannot start: libEGL not found; apt-get install libegl1 "
                            "libgl1-mesa-dri (Mesa's software EGL), or use DATAGEN_GL_PLATFORM=osmesa")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    _libraries(monkeypatch, OSMesa="libOSMesa.so.8")
    monkeypatch.setitem(sys.modules, "pyrender", None)       # `import pyrender` raises ImportError
    with pytest.raises(RendererError) as e:
        gl._import_pyrender("osmesa")
    msg = str(e.value)
    assert msg.startswith("GL platform 'osmesa' cannot start: importing pyrender failed (")
    assert msg.endswith("; apt-get install libosmesa6") and "\n" not in msg
    assert fresh.platform is None and fresh.pyrender is None  # nothing chosen: another try may succeed
