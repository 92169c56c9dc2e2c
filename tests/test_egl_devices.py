"""Which EGL device a generation worker renders on (spread over the GPUs by CUDA ordinal, EGL_DEVICE_ID
overrides), and the warning when a GPU is present but EGL renders on llvmpipe."""
import os
import subprocess
import sys

import pytest

from datagen.render.egl_devices import pick_egl_device, renderer_warning


def test_workers_spread_over_the_gpus_by_cuda_ordinal():
    # EGL's order is not CUDA's: EGL device 2 is CUDA 0, device 1 is CUDA 1, device 0 is Mesa's (no ordinal)
    ordinals = [None, 1, 0]
    assert [pick_egl_device(ordinals, slot) for slot in range(4)] == [2, 1, 2, 1]
    assert pick_egl_device([None, None], 5) == 0                  # no NVIDIA device: EGL's first, as before
    assert pick_egl_device([], 3) == 0
    assert pick_egl_device(ordinals, 0, override="0") == 0       # EGL_DEVICE_ID wins
    with pytest.raises(ValueError, match="EGL_DEVICE_ID"):
        pick_egl_device(ordinals, 0, override="gpu0")


def test_llvmpipe_beside_a_gpu_is_a_warning():
    assert "llvmpipe" in renderer_warning("llvmpipe (LLVM 15.0.6, 256 bits)", gpu_present=True)
    assert renderer_warning("llvmpipe (LLVM 15.0.6, 256 bits)", gpu_present=False) is None
    assert renderer_warning("NVIDIA H100 PCIe/PCIe/SSE2", gpu_present=True) is None


def _python(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYOPENGL_PLATFORM": "egl", **env})


def test_this_machines_egl_devices_have_no_cuda_ordinal_and_render_on_the_first():
    r = _python("from pyrender.platforms import egl\n"
                "from datagen.render.egl_devices import choose_device, cuda_ordinals\n"
                "devs = egl.query_devices()\n"
                "print(len(devs), cuda_ordinals(egl, devs), choose_device(egl)[1])\n")
    assert r.returncode == 0, r.stderr
    n, *rest = r.stdout.split(" ", 1)
    assert int(n) >= 1 and rest[0].strip().endswith("None")


def test_the_context_warns_when_a_gpu_is_present_but_the_renderer_is_llvmpipe():
    code = ("import logging, datagen.render.egl_devices as E\n"
            "logging.basicConfig(level=logging.WARNING)\n"
            "E.nvidia_gpu_present = lambda: {present}\n"
            "from datagen.render import renderer as render\n"
            "render.get_renderer(32, 24)\n")
    warned = _python(code.format(present=True))
    assert warned.returncode == 0, warned.stderr
    assert "an NVIDIA GPU is present but EGL renders on llvmpipe" in warned.stderr
    quiet = _python(code.format(present=False))
    assert quiet.returncode == 0 and "llvmpipe" not in quiet.stderr
