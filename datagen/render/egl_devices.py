"""Which EGL device a generation worker renders on, and a warning when a GPU is present but unused.

EGL numbers its devices in its own order, which need not be CUDA's; NVIDIA's EGL devices say their CUDA
ordinal (``EGL_CUDA_DEVICE_NV``, extension EGL_NV_device_cuda). A worker renders on the GPU of CUDA ordinal
``slot mod (number of GPUs)``, ``slot`` being its place among the generation workers (``DATAGEN_RENDER_SLOT``,
set by the generator; else the process id), so that the workers of one machine spread over its GPUs.
``EGL_DEVICE_ID`` (pyrender's variable) picks an EGL device by index and overrides all of this. Without NVIDIA
devices (Mesa's llvmpipe on a CPU) the device is EGL's first, as before.
"""

from __future__ import annotations

import ctypes
import glob
import logging
import os

log = logging.getLogger(__name__)

__all__ = ["EGL_CUDA_DEVICE_NV", "pick_egl_device", "cuda_ordinals", "nvidia_gpu_present", "renderer_warning",
           "choose_device"]

EGL_CUDA_DEVICE_NV = 0x323A


def pick_egl_device(ordinals: list, slot: int, override: str | None = None) -> int:
    """Index of the EGL device to render on.

    Args:
        ordinals: per EGL device (EGL's order), its CUDA ordinal or None (not an NVIDIA device).
        slot: the worker's place among the workers (>= 0).
        override: ``EGL_DEVICE_ID`` if set: that index, whatever the devices are.
    Returns:
        override; else the device whose CUDA ordinal is the ``slot mod n``-th smallest of the n ordinals; else 0.
    """
    if override not in (None, ""):
        try:
            return int(override)
        except ValueError:
            raise ValueError(f"EGL_DEVICE_ID={override!r} is not a device index") from None
    gpus = sorted({o for o in ordinals if o is not None})
    if not gpus:
        return 0
    return ordinals.index(gpus[int(slot) % len(gpus)])


def cuda_ordinals(egl, devices) -> list:
    """CUDA ordinal of each of pyrender's EGL ``devices`` (None where the device has none)."""
    attrib = egl._get_egl_func("eglQueryDeviceAttribEXT", egl.egl.EGLBoolean, egl._EGLDeviceEXT,
                               egl.egl.EGLint, ctypes.POINTER(ctypes.c_ssize_t))
    if attrib is None:
        return [None] * len(devices)
    out = []
    for d in devices:
        val = ctypes.c_ssize_t(-1)
        ok = d._display is not None and attrib(d._display, EGL_CUDA_DEVICE_NV, ctypes.byref(val))
        out.append(int(val.value) if ok and val.value >= 0 else None)
    return out


def choose_device(egl):
    """(pyrender EGLDevice, its CUDA ordinal or None) for this process (see the module's docstring)."""
    override = os.environ.get("EGL_DEVICE_ID")
    if egl._eglQueryDevicesEXT is None:
        return egl.get_device_by_index(int(override or 0)), None
    devices = egl.query_devices()
    ordinals = cuda_ordinals(egl, devices) if devices else []
    slot = int(os.environ.get("DATAGEN_RENDER_SLOT", os.getpid()))
    idx = pick_egl_device(ordinals, slot, override)
    if not 0 <= idx < max(len(devices), 1):
        raise ValueError(f"EGL_DEVICE_ID={idx}: there are {len(devices)} EGL devices")
    return (devices[idx] if devices else egl.get_device_by_index(0)), (ordinals[idx] if ordinals else None)


def nvidia_gpu_present() -> bool:
    """Whether the NVIDIA kernel driver shows a GPU on this machine."""
    return bool(glob.glob("/proc/driver/nvidia/gpus/*") or glob.glob("/dev/nvidia[0-9]*"))


def renderer_warning(renderer: str, gpu_present: bool) -> str | None:
    """The warning for a GL renderer string when a GPU is present but the renderer is Mesa's software one."""
    if gpu_present and "llvmpipe" in renderer.lower():
        return ("an NVIDIA GPU is present but EGL renders on llvmpipe (the CPU): NVIDIA's EGL library is "
                "missing or not found (install the driver's libEGL_nvidia.so.0, e.g. apt-get install "
                "libnvidia-gl-<version>; check /usr/share/glvnd/egl_vendor.d/10_nvidia.json)")
    return None
