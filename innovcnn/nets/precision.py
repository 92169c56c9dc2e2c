"""Numeric precision of the networks: fp32, or mixed precision (bf16 / fp16 autocast), and memory format.

``precision: auto`` picks the fastest accurate choice per device: bf16 on a CUDA GPU that supports it (fp16
otherwise, with a gradient scaler), bf16 on a CPU with bf16 matrix units (AMX or AVX-512 BF16), fp32
elsewhere. A requested precision the device lacks falls back to fp32 with one log line. Only the networks run
in reduced precision: their outputs are cast to fp32 before losses, voting and PnP.

``channels_last: auto`` is on for CUDA and for CPUs (measured here: fp32 2,641 -> 2,305 ms, bf16 974 ->
753 ms per PVNet step at 120x160, batch 16).
"""

from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass

import torch

log = logging.getLogger(__name__)

__all__ = ["Precision", "resolve_precision", "cpu_has_bf16", "PRECISIONS"]

PRECISIONS = ("auto", "fp32", "bf16", "fp16")


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when the CPU has bf16 matrix units (AMX-BF16 or AVX-512 BF16), read from /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"amx_bf16", "avx512_bf16"})
    except OSError:
        pass
    return False


@dataclass(frozen=True)
class Precision:
    """The resolved choice: ``dtype`` None for fp32; ``channels_last``; ``scaler`` needed (fp16 on CUDA)."""
    name: str
    device_type: str
    dtype: torch.dtype | None
    channels_last: bool

    @property
    def needs_scaler(self) -> bool:
        return self.dtype is torch.float16 and self.device_type == "cuda"

    def autocast(self):
        """Context manager running the enclosed forward in this precision (a no-op for fp32)."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device_type, dtype=self.dtype)

    def prepare(self, module: torch.nn.Module) -> torch.nn.Module:
        """Put a module's weights in the chosen memory format (in place); returns it."""
        if self.channels_last:
            # torch's stubs of Module.to omit memory_format (documented and supported)
            module.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        return module

    def input(self, x: torch.Tensor) -> torch.Tensor:
        """A (B, C, H, W) input in the chosen memory format."""
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x


def resolve_precision(name: str, device: torch.device, channels_last: str | bool = "auto") -> Precision:
    """Resolve ``name`` (auto | fp32 | bf16 | fp16) and ``channels_last`` (auto | true | false) for ``device``."""
    if name not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    dt = device.type
    if dt == "cuda":
        bf16_ok = torch.cuda.is_bf16_supported()
        if name == "auto":
            name = "bf16" if bf16_ok else "fp16"
        elif name == "bf16" and not bf16_ok:
            log.warning("precision bf16: this GPU has no bf16 support; using fp16")
            name = "fp16"
    else:
        if name == "auto":
            name = "bf16" if cpu_has_bf16() else "fp32"
        elif name == "bf16" and not cpu_has_bf16():
            log.warning("precision bf16: this CPU has no bf16 units (AMX or AVX-512 BF16); using fp32")
            name = "fp32"
        elif name == "fp16":
            log.warning("precision fp16 is for CUDA; on %s using fp32", dt)
            name = "fp32"
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[name]
    cl = (dt in ("cuda", "cpu")) if channels_last in ("auto", None) else bool(channels_last)
    return Precision(name=name, device_type=dt, dtype=dtype, channels_last=cl)
