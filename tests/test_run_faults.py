"""Fault injection over the run lifecycle: ``innovcnn run`` killed with SIGKILL (the whole process group, loader
and generation workers included) in each of its stages (generation, PVNet, the Innovation CNN, evaluation), each
kill followed by a rerun. After every kill no run file is unreadable; the final results equal those of an
uninterrupted run of the same pipeline (timings aside)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from gen_fixture import OBJECTS, SMALL_CAM, small_pipeline

from innovcnn.nets.budget import write_unit
from innovcnn.nets.checkpoints import load_checkpoint

TINY = {"max_steps": 6, "batch_size": 4, "height": 32, "width": 48, "net_width": 0.25, "num_workers": 0,
        "val_every": 0, "log_every": 1}
# what differs between two runs of the same settings: wall-clock times, and the digests of checkpoints
# (whose metadata holds the training time), the date the budget unit was measured
VOLATILE = {"seconds", "timings", "train_s", "minutes", "data_wait_s", "data_s", "units", "time", "time_s",
            "sha1", "validation_seconds", "measured"}


def _strip(o):
    if isinstance(o, dict):
        return {k: _strip(v) for k, v in o.items() if k not in VOLATILE}
    if isinstance(o, list):
        return [_strip(v) for v in o]
    return o


def _run(p: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "innovcnn.cli", "-q", "run", str(p)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _check_readable(data: Path, runs: Path) -> None:
    """Every file a run writes and a later one trusts parses: run JSON and YAML, metrics lines, checkpoints."""
    for f in [data / "dataset.yaml", *runs.rglob("*.json"), *runs.rglob("*.yaml")]:
        if f.is_file():
            text = f.read_text()
            json.loads(text) if f.suffix == ".json" else yaml.safe_load(text)
    for f in runs.rglob("metrics.jsonl"):
        for line in f.read_text().splitlines():
            json.loads(line)
    for f in runs.rglob("checkpoint.pt"):
        load_checkpoint(f)


# a stage has begun once its first file is there
STAGES = {"generation": lambda d, r: any((d / "train_render").rglob("*.png")) if (d / "train_render").is_dir() else False,
          "pvnet": lambda d, r: (r / "pvnet/obj_000001/metrics.jsonl").is_file(),
          "innov": lambda d, r: (r / "innov/obj_000001/metrics.jsonl").is_file(),
          "evaluation": lambda d, r: (r / "report").is_dir()}


def test_kill_9_in_every_stage_then_rerun_gives_the_uninterrupted_results(tmp_path):
    p = small_pipeline(tmp_path, rendered=8, fused=4, test=3, objects=OBJECTS[:1], camera=SMALL_CAM,
                       pvnet={**TINY, "splits": ["train_render", "train_fuse"]}, innov={**TINY, "max_steps": 4, "T": 1},
                       evaluate={"t_max": 2, "overlays": 1, "batch_size": 3})
    data = tmp_path / "out"
    runs = tmp_path / "out_runs"
    write_unit(runs, 250.0)                   # the budget unit recorded, as a first run does: not measured again
    t = time.perf_counter()
    ref = _run(p)
    assert ref.wait(timeout=600) == 0, ref.stderr.read()
    t_ref = time.perf_counter() - t
    expected = _strip(json.loads((runs / "report/results.json").read_text()))
    shutil.rmtree(data)
    shutil.rmtree(runs)
    write_unit(runs, 250.0)
    rng = np.random.default_rng(7)
    hit = []
    for stage, begun in STAGES.items():
        proc = _run(p)
        deadline = time.perf_counter() + 2 * t_ref + 60
        while not begun(data, runs) and proc.poll() is None and time.perf_counter() < deadline:
            time.sleep(0.02)
        if proc.poll() is None:
            time.sleep(float(rng.uniform(0.0, 0.4)))
            os.killpg(proc.pid, signal.SIGKILL)
            hit.append(stage)
        proc.wait(timeout=60)
        _check_readable(data, runs)
    assert len(hit) >= 3, hit                 # the kills landed inside the stages, not after the run
    final = _run(p)
    assert final.wait(timeout=600) == 0, final.stderr.read()
    _check_readable(data, runs)
    got = _strip(json.loads((runs / "report/results.json").read_text()))
    assert got["objects"] == expected["objects"] and got["per_image"] == expected["per_image"]
    differ = {k for k in set(got["settings"]) | set(expected["settings"])
              if got["settings"].get(k) != expected["settings"].get(k)}
    assert not differ, {k: (expected["settings"].get(k), got["settings"].get(k)) for k in differ}
    for kind, steps in (("pvnet", 6), ("innov", 4)):      # every step logged once, however often it was cut
        lines = [json.loads(x) for x in (runs / kind / "obj_000001/metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in lines if "loss" in r] == list(range(1, steps + 1)), kind
