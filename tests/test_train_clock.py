"""The training clock leaves out the time a run was stopped (SIGSTOP, a cluster's suspend): a budget counts the
minutes the run trained, not the minutes it was paused."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml
from bop_fixture import write_tiny_bop

from innovcnn.train.loop import Clock


def test_the_clock_leaves_out_the_time_since_its_last_mark_when_the_process_continues():
    c = Clock()
    time.sleep(0.05)
    c.mark()
    time.sleep(0.3)                       # as if stopped here
    c.continued()
    assert 0.3 <= c.stopped_s < 0.45
    assert c.train_s() < 0.2              # the 0.05 s before the mark and the time since the continue


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="no job-control signals on this platform")
def test_a_run_stopped_for_four_seconds_does_not_count_them(tmp_path):
    data = write_tiny_bop(tmp_path / "data", n_images=8, split="train_render", seed=1)
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "pvnet": {"max_steps": 400, "batch_size": 2, "height": 32, "width": 48,
                                           "net_width": 0.25, "num_workers": 0, "val_every": 0,
                                           "log_every": 1, "splits": ["train_render"]}}))
    runs = tmp_path / "runs"
    metrics = runs / "pvnet" / "obj_000001" / "metrics.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "innovcnn.cli", "-q", "train", str(p), "--model", "pvnet",
                             "--out", str(runs)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (metrics.is_file() and len(metrics.read_text().splitlines()) >= 5):
            assert proc.poll() is None and time.time() < deadline, proc.stderr.read() if proc.poll() else "slow"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(4.0)
        os.kill(proc.pid, signal.SIGCONT)
        assert proc.wait(timeout=300) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = [json.loads(x) for x in metrics.read_text().splitlines()]
    train_s = [r["train_s"] for r in lines if "train_s" in r and "loss" in r]
    assert len(train_s) > 20
    assert max(b - a for a, b in zip(train_s, train_s[1:])) < 2.0     # the 4 s stop is in no step's time
    done = json.loads((runs / "pvnet" / "obj_000001" / "done.json").read_text())
    assert done["stopped_s"] >= 3.9
