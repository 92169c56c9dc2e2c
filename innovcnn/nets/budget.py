"""Training budgets that read the same on a fast and a slow machine: the budget unit, the CPU model and the
intra-op thread count of a run.

The **budget unit** is the time of one fixed reference step on this machine: PVNet at half width, 96x128,
batch 16, forward + backward + Adam, eager fp32 channels_last, on one fixed batch, with the threads the
machine's cores give (:func:`measure_unit_ms`). A budget in units is seconds / unit, so "2,200 units" is 20
minutes where a unit takes 550 ms and 54 minutes where it takes 1,471 ms.

A training run records its budget (:func:`budget_record`: optimiser steps, training minutes without
validation, threads, precision, compiled or eager, device and CPU model) in its checkpoint and ``done.json``;
evaluation copies it beside every accuracy figure in ``results.json`` and the report, converted to units
where the unit of the machine that trained is known (``RUNS/budget_unit.json``, written by ``innovcnn run``).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import platform
import time
from pathlib import Path
from typing import TypedDict

log = logging.getLogger(__name__)

__all__ = ["UNIT_STEP", "cpu_model", "available_cores", "cores_per_rank", "resolve_threads", "measure_unit_ms",
           "budget_record", "write_unit", "remeasure_unit", "read_unit", "recorded_unit", "UNIT_FILE",
           "format_budget", "with_units"]


class UnitStep(TypedDict):
    """The settings of the budget unit's reference step (:data:`UNIT_STEP`)."""
    model: str
    height: int
    width: int
    net_width: float
    batch: int
    num_keypoints: int
    precision: str
    channels_last: bool
    compile: bool


#: the reference step of the budget unit
UNIT_STEP: UnitStep = {"model": "pvnet", "height": 96, "width": 128, "net_width": 0.5, "batch": 16,
                       "num_keypoints": 9, "precision": "fp32", "channels_last": True, "compile": False}
UNIT_FILE = "budget_unit.json"


@functools.lru_cache(maxsize=1)
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``'s first ``model name``), else what ``platform`` says; read once."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def available_cores() -> int:
    """The cores this process may run on (its affinity mask), at least 1."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def cores_per_rank() -> int:
    """The cores this process may use divided by the ranks on this machine (``LOCAL_WORLD_SIZE``), at least 1."""
    return max(1, available_cores() // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1"))))


def resolve_threads(num_threads: int, loader_workers: int) -> int:
    """Intra-op threads of one training run: ``num_threads`` when > 0; for 0 (auto) the cores this process
    may use, divided by the ranks on this machine (``LOCAL_WORLD_SIZE``), less one per loader worker process
    (each keeps a core busy), at least 1, and no more than ``OMP_NUM_THREADS`` where that is set."""
    if num_threads > 0:
        return int(num_threads)
    n = max(1, cores_per_rank() - max(0, loader_workers))
    omp = os.environ.get("OMP_NUM_THREADS", "")
    return min(n, int(omp)) if omp.isdigit() and int(omp) > 0 else n


def measure_unit_ms(steps: int = 6, warmup: int = 2, threads: int | None = None) -> float:
    """Milliseconds of the budget unit's reference step (:data:`UNIT_STEP`) on this CPU: the median of
    ``steps`` timed steps after ``warmup`` untimed ones, with ``threads`` intra-op threads (default: every
    core this process may use). The thread setting is restored afterwards."""
    import torch

    from .losses import pvnet_loss
    from .pvnet import PVNet
    before = torch.get_num_threads()
    torch.set_num_threads(threads or available_cores())
    try:
        g = torch.Generator().manual_seed(0)
        B, H, W, K = UNIT_STEP["batch"], UNIT_STEP["height"], UNIT_STEP["width"], UNIT_STEP["num_keypoints"]
        with torch.random.fork_rng():
            torch.manual_seed(0)
            net = PVNet(K, width=UNIT_STEP["net_width"])
            # torch's stubs of Module.to omit memory_format (documented and supported)
            net = net.to(memory_format=torch.channels_last).train()  # type: ignore[call-overload]
        opt = torch.optim.Adam(net.parameters(), 1e-3)
        x = torch.randn(B, 3, H, W, generator=g).contiguous(memory_format=torch.channels_last)
        mask = (torch.rand(B, H, W, generator=g) > 0.8).long()
        field = torch.nn.functional.normalize(torch.randn(B, 2 * K, H, W, generator=g), dim=1)
        times = []
        for i in range(warmup + steps):
            t = time.perf_counter()
            loss = pvnet_loss(net(x), mask, field)[0]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i >= warmup:
                times.append(time.perf_counter() - t)
        times.sort()
        return 1000.0 * times[len(times) // 2]
    finally:
        torch.set_num_threads(before)


def write_unit(runs: str | Path, unit_ms: float, measurements: list[float] | None = None) -> Path:
    """Record this machine's unit in ``RUNS/budget_unit.json`` (the ms, the CPU, the cores, when);
    ``measurements``: the single measurements (ms) that ``unit_ms`` is the mean of, recorded beside it."""
    from datagen.bop.files import atomic_write_bytes
    p = Path(runs) / UNIT_FILE
    rec = {"unit_ms": round(float(unit_ms), 1), "cpu": cpu_model(), "cores": available_cores(),
           "step": UNIT_STEP, "measured": time.strftime("%Y-%m-%dT%H:%M:%S")}
    if measurements:
        rec["measurements_ms"] = [round(float(m), 1) for m in measurements]
    atomic_write_bytes(p, (json.dumps(rec, indent=1) + "\n").encode())
    return p


def read_unit(runs: str | Path | None) -> dict | None:
    """The unit record of :func:`write_unit` in ``runs``, or None (no file, or not readable)."""
    if runs is None:
        return None
    try:
        rec = json.loads((Path(runs) / UNIT_FILE).read_text())
        return rec if float(rec.get("unit_ms", 0)) > 0 else None
    except (OSError, ValueError, TypeError, AttributeError):
        return None


def recorded_unit(runs: str | Path, device) -> float | None:
    """The budget unit (ms) of the runs folder ``runs`` on a CPU ``device``: the one ``RUNS/budget_unit.json``
    recorded on this CPU model, kept because it was measured when the folder's runs began (a unit measured later
    would convert their training time with another moment's speed of a shared machine); else measured now
    (:func:`measure_unit_ms`, about 10 s) and recorded. None on a GPU."""
    import torch
    if torch.device(device).type != "cpu":
        return None
    known = read_unit(runs)
    if known and known.get("cpu") == cpu_model():
        log.info("budget unit: %.0f ms, as recorded in %s", known["unit_ms"], runs)
        return float(known["unit_ms"])
    ms = measure_unit_ms()
    write_unit(runs, ms)
    log.info("budget unit on this machine: %.0f ms (eager fp32 channels_last PVNet step, 96x128, batch 16)", ms)
    return ms


def remeasure_unit(runs: str | Path, first_ms: float) -> float:
    """The unit measured again (at the end of a run's training) and recorded as the mean of ``first_ms`` and
    this measurement, both kept in the record: a shared machine's speed drifts over a run (on the 2-core AMD
    EPYC of this project the same step measured 566 ms at one run's start and 740-790 ms 30 minutes later), so a
    unit taken at one moment alone would misstate the run's budget in units. Returns the mean (ms)."""
    second = measure_unit_ms()
    mean = 0.5 * (float(first_ms) + second)
    write_unit(runs, mean, [first_ms, second])
    log.info("budget unit measured again: %.0f ms (at the start %.0f ms); the run's unit: their mean, %.0f ms",
             second, first_ms, mean)
    return mean


def budget_record(steps: int, train_s: float, threads: int, precision: str, compiled: bool, device: str,
                  batch_size: int, height: int, width: int, net_width: float, data_wait_s: float | None = None
                  ) -> dict:
    """A run's training budget: optimiser ``steps``, training time (s and minutes, validation excluded),
    intra-op ``threads``, ``precision``, whether the net was compiled, the device and CPU model, the step's
    shape (batch, height x width, net width) and, when measured, the time the steps waited for their batches."""
    rec = {"steps": int(steps), "train_s": round(float(train_s), 1), "minutes": round(float(train_s) / 60.0, 2),
           "threads": int(threads), "precision": precision, "compile": bool(compiled), "device": device,
           "cpu": cpu_model(), "batch_size": int(batch_size), "size": [int(height), int(width)],
           "net_width": float(net_width)}
    if data_wait_s is not None:
        rec["data_wait_s"] = round(float(data_wait_s), 1)
    return rec


def with_units(budget: dict | None, unit: dict | None) -> dict | None:
    """``budget`` with ``units`` (train_s / the unit) and ``unit_ms`` added where the unit is known and was
    measured on the CPU model the run trained on (a unit of another machine would mean nothing)."""
    if not budget:
        return budget
    out = dict(budget)
    if unit and unit.get("unit_ms") and unit.get("cpu") == budget.get("cpu") and \
            str(budget.get("device", "cpu")).startswith("cpu"):
        out["unit_ms"] = float(unit["unit_ms"])
        out["units"] = round(1000.0 * float(budget["train_s"]) / float(unit["unit_ms"]))
    return out


def format_budget(b: dict | None) -> str:
    """One line: '1,500 steps of 16 at 96x128, 24.1 min (1,580 units of 915 ms), 2 threads, fp32, eager, CPU'."""
    if not b:
        return "budget not recorded (a checkpoint from before budgets were kept)"
    units = f" ({b['units']:,} units of {b['unit_ms']:.0f} ms)" if b.get("units") is not None else ""
    h, w = b.get("size") or ["?", "?"]
    where = b.get("cpu") if str(b.get("device", "cpu")).startswith("cpu") else b.get("device")
    return (f"{b['steps']:,} steps of {b.get('batch_size', '?')} at {h}x{w}, {b['minutes']:.1f} min{units}, "
            f"{b['threads']} threads, {b['precision']}, {'compiled' if b.get('compile') else 'eager'}, {where}")
