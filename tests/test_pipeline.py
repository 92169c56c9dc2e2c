"""innovcnn's stages on tiny data: train both models, evaluate, report, ablation; stages resume."""
import json
import math
import subprocess
import sys

import pytest
import yaml
from bop_fixture import write_tiny_bop

from datagen.config.pipeline import load_pipeline
from innovcnn.nets.budget import write_unit
from innovcnn.nets.checkpoints import load_checkpoint
from innovcnn.pipeline import ablation_stage, evaluate_stage, runs_root, train_stage

TINY = {"epochs": 20, "max_steps": 2, "batch_size": 4, "height": 64, "width": 80, "net_width": 0.25,
        "num_workers": 0, "val_every": 1, "val_images": 4, "splits": ["train_render"], "log_every": 1}


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pipe")
    data = tmp / "data"
    write_tiny_bop(data, n_images=8, split="train_render", seed=6)
    write_tiny_bop(data, n_images=4, split="test", seed=6)
    p = tmp / "tiny.yaml"
    p.write_text(yaml.safe_dump({
        "output": str(data), "objects": [{"id": 1, "name": "box", "mesh": "unused.ply", "units": "mm"}],
        "pvnet": TINY, "innov": {**TINY, "T": 2}, "evaluate": {"t_max": 2, "overlays": 1, "batch_size": 4},
        "ablation": {"no_autoencoder": {"autoencoder": False}, "backprop_end": {"backprop": "end"}}}))
    return p


def test_stages_report_and_resume(pipeline):
    cfg = load_pipeline(pipeline)
    runs = runs_root(cfg)
    data = cfg.output
    train_stage(cfg, "pvnet", data, runs, progress=False)
    train_stage(cfg, "innov", data, runs, progress=False)
    ck = runs / "innov" / "obj_000001" / "checkpoint.pt"
    mtime = ck.stat().st_mtime_ns
    train_stage(cfg, "innov", data, runs, progress=False)            # done.json: not trained again
    assert ck.stat().st_mtime_ns == mtime
    lines = [json.loads(l) for l in (runs / "pvnet" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    steps = [l for l in lines if "loss" in l]                      # log_every 1: one line per optimiser step
    assert [l["step"] for l in steps] == [1, 2] and all(math.isfinite(l["loss"]) for l in steps), lines
    write_unit(runs, 250.0)                                        # as `innovcnn run` records it
    rep = evaluate_stage(cfg, data, runs, progress=False)
    md = (runs / "report" / "report.md").read_text()
    assert "| box |" in md and "ADD(-S)" in md and "Settings" in md
    # the training budget beside the figures: each run's own record, in units of the recorded unit
    js = json.loads((runs / "report" / "results.json").read_text())
    for kind in ("pvnet", "innov"):
        done = json.loads((runs / kind / "obj_000001" / "done.json").read_text())["budget"]
        got = js["objects"][0]["budget"][kind]
        assert got["steps"] == done["steps"] == 2 and got["train_s"] == done["train_s"]
        assert got["units"] == round(1000 * done["train_s"] / 250.0) and got["unit_ms"] == 250.0
    assert js["settings"]["budget_unit"]["unit_ms"] == 250.0
    assert "Trained: box: PVNet 2 steps of 4 at 64x80" in md and "; Innovation CNN 2 steps of 4" in md
    assert list((runs / "report" / "overlays").glob("obj_000001_*.png"))
    assert rep["summaries"][0]["images"] == 4
    table = ablation_stage(cfg, data, runs, progress=False)
    assert set(table) == {"pipeline", "no_autoencoder", "backprop_end"}
    assert table["no_autoencoder"]["settings"]["autoencoder"] is False
    assert "| no_autoencoder |" in (runs / "report" / "ablation.md").read_text()
    # what each variant was trained with, read from its own checkpoint (not from the report's table)
    trained = {name: load_checkpoint((runs if name == "pipeline" else runs / "ablation" / name) / "innov" /
                                     "obj_000001" / "checkpoint.pt", "innov") for name in table}
    for name, ck in trained.items():
        tc = ck["meta"]["train_config"]
        assert (tc["autoencoder"], tc["backprop"]) == {"pipeline": (True, "each"), "no_autoencoder": (False, "each"),
                                                       "backprop_end": (True, "end")}[name], name
        assert any(k.startswith("autoencoder.") for k in ck["model"]) is tc["autoencoder"], name
        # max_steps 2 with T = 2: 'each' steps twice on the first batch, 'end' once per batch (two batches)
        assert (ck["meta"]["step"], ck["meta"]["batch_in_epoch"]) == (2, 1 if tc["backprop"] == "each" else 2), name


def test_cli_missing_checkpoint_is_one_line(pipeline, tmp_path):
    r = subprocess.run([sys.executable, "-m", "innovcnn.cli", "-q", "evaluate", str(pipeline), "--runs",
                        str(tmp_path / "none")], capture_output=True, text=True)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "checkpoint not found" in lines[0], r.stderr


def test_cli_bad_section_key(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"objects": [{"id": 1, "mesh": "x.ply"}], "innov": {"gama": 3}}))
    r = subprocess.run([sys.executable, "-m", "innovcnn.cli", "-q", "train", str(p), "--model", "innov"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "unknown key 'innov.gama'" in r.stderr, r.stderr
