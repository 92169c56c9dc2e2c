"""Runs you can trust (training and evaluation lifecycle): a NaN in the data or the loss never ends in done.json, an
Innovation run is stale when its PVNet changes, a run folder is locked, a resumed run's metrics hold every step
once, image lists are checked in training, unreadable or empty run and data files are one line naming them, a full
disk keeps the old checkpoint and no temporary file, evaluation's output folders are checked before the work."""
import errno
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
import yaml
from bop_fixture import write_tiny_bop

import innovcnn.train.steps as steps_mod
from innovcnn.cli import main as innovcnn_main
from innovcnn.nets.checkpoints import file_digest, load_checkpoint

SMALL = {"max_steps": 4, "batch_size": 4, "height": 32, "width": 48, "net_width": 0.25, "num_workers": 0,
         "val_every": 0, "splits": ["train_render"], "log_every": 1}


@pytest.fixture()
def setup(tmp_path):
    """(data, runs, pipeline(**sections) -> yaml path): 8 training and 4 test images; 2 steps an epoch."""
    data = write_tiny_bop(tmp_path / "data", n_images=8, split="train_render", seed=3)
    write_tiny_bop(data, n_images=4, split="test", seed=3)
    (data / "dataset.yaml").write_text("seed: 1\n")

    def pipeline(pvnet=None, innov=None, **top):
        p = tmp_path / "p.yaml"
        p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                     "pvnet": {**SMALL, **(pvnet or {})},
                                     "innov": {**SMALL, "max_steps": 2, "T": 1, **(innov or {})},
                                     "evaluate": {"t_max": 1, "overlays": 0, "batch_size": 4}, **top}))
        return p
    return data, tmp_path / "runs", pipeline


def _train(p, runs, model="pvnet", *extra):
    return innovcnn_main(["-q", "train", str(p), "--model", model, "--out", str(runs), *extra])


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def _set_gt(data, split, key, value, im=0):
    f = data / split / "000000" / "scene_gt.json"
    gt = json.loads(f.read_text())
    gt[str(im)][0][key] = value
    f.write_text(json.dumps(gt))
    return f


PV = "pvnet/obj_000001"


# ------------------------------------------------------------------------------------- non-finite (4)

def test_nan_pose_in_training_data_is_refused_naming_file_scene_and_image(setup, capsys):
    data, runs, pipeline = setup
    f = _set_gt(data, "train_render", "cam_t_m2c", [0.0, float("nan"), 400.0], im=5)
    assert _train(pipeline(), runs) != 0
    err = _one_line(capsys)
    assert str(f) in err and "cam_t_m2c" in err and "image 5" in err
    assert not (runs / PV / "done.json").exists()


def test_nan_pose_in_evaluated_data_names_the_file(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0
    f = _set_gt(data, "test", "cam_R_m2c", [float("nan")] * 9, im=2)
    assert innovcnn_main(["-q", "evaluate", str(pipeline()), "--runs", str(runs), "--no-innov"]) != 0
    err = _one_line(capsys)
    assert str(f) in err and "cam_R_m2c" in err and "image 2" in err


def test_non_finite_loss_stops_without_done_and_keeps_the_finite_checkpoint(setup, capsys, monkeypatch):
    data, runs, pipeline = setup
    real, calls = steps_mod.pvnet_loss, []

    def nan_at_step_3(*a, **k):
        loss, parts = real(*a, **k)
        calls.append(1)
        return (loss * float("nan"), parts) if len(calls) == 3 else (loss, parts)
    monkeypatch.setattr(steps_mod, "pvnet_loss", nan_at_step_3)
    # caught at step 3's metrics line, and at the checkpoint of step 4 when no line is due
    for log_every, at in ((1, 3), (50, 4)):
        calls.clear()
        assert _train(pipeline(pvnet={"log_every": log_every}), runs, "pvnet", "--restart") != 0
        err = _one_line(capsys)
        assert f"diverged at step {at}" in err and str(runs / PV) in err
        assert not (runs / PV / "done.json").exists()
        ck = load_checkpoint(runs / PV / "checkpoint.pt")            # the end of epoch 0: finite
        assert ck["meta"]["step"] == 2
        assert all(bool(torch.isfinite(v).all()) for v in ck["model"].values() if v.is_floating_point())


# ------------------------------------------------------------------------------- stale Innovation (5)

def test_innovation_run_is_stale_when_its_pvnet_is_retrained(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0 and _train(pipeline(), runs, "innov") == 0
    assert _train(pipeline(), runs, "innov") == 0                    # same PVNet: reused
    capsys.readouterr()
    assert _train(pipeline(pvnet={"lr": 3e-3}), runs, "pvnet", "--restart") == 0
    assert _train(pipeline(pvnet={"lr": 3e-3}), runs, "innov") != 0
    err = _one_line(capsys)
    assert "PVNet it starts from" in err and "--restart" in err
    assert _train(pipeline(pvnet={"lr": 3e-3}), runs, "innov", "--restart") == 0
    rec = yaml.safe_load((runs / "innov/obj_000001/config.yaml").read_text())
    assert rec["pvnet_sha1"] == file_digest(runs / PV / "checkpoint.pt")
    # evaluation says which checkpoints its figures are of
    assert innovcnn_main(["-q", "evaluate", str(pipeline(pvnet={"lr": 3e-3})), "--runs", str(runs)]) == 0
    made = json.loads((runs / "report/results.json").read_text())["settings"]["checkpoints"]["1"]
    assert made["pvnet"]["sha1"] == file_digest(runs / PV / "checkpoint.pt")
    assert made["innov"]["sha1"] == file_digest(runs / "innov/obj_000001/checkpoint.pt")


def test_interrupted_innovation_run_does_not_resume_on_another_pvnet(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0 and _train(pipeline(), runs, "innov") == 0
    (runs / "innov/obj_000001/done.json").unlink()                   # as if interrupted
    assert _train(pipeline(pvnet={"lr": 3e-3}), runs, "pvnet", "--restart") == 0
    capsys.readouterr()
    assert _train(pipeline(pvnet={"lr": 3e-3}), runs, "innov", "--resume") != 0
    assert "another PVNet" in _one_line(capsys)


# ------------------------------------------------------------------------------------- run lock (6)

def test_a_run_folder_in_use_is_refused_and_a_killed_holder_leaves_no_lock(setup, capsys):
    data, runs, pipeline = setup
    rdir = runs / PV
    code = ("import sys, time; from innovcnn.nets.checkpoints import run_lock\n"
            f"with run_lock({str(rdir)!r}):\n    print('held', flush=True); time.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert _train(pipeline(), runs) != 0
        err = _one_line(capsys)
        assert str(rdir) in err and "in use" in err and f"pid {holder.pid}" in err
        assert not (rdir / "checkpoint.pt").exists() and not (rdir / "metrics.jsonl").exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert _train(pipeline(), runs) == 0                             # the kernel dropped the dead holder's lock


# ----------------------------------------------------------------------------- metrics on resume (7)

def test_resumed_run_logs_every_step_once(setup, monkeypatch):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs / "ref") == 0
    ref = [json.loads(x) for x in (runs / "ref" / PV / "metrics.jsonl").read_text().splitlines()]
    real, calls = steps_mod.pvnet_loss, []

    def die_at_step_4(*a, **k):       # after step 3's line, past the checkpoint of step 2
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*a, **k)
    monkeypatch.setattr(steps_mod, "pvnet_loss", die_at_step_4)
    assert _train(pipeline(), runs) != 0                             # the CLI's "interrupted"
    assert load_checkpoint(runs / PV / "checkpoint.pt")["meta"]["step"] == 2
    m = runs / PV / "metrics.jsonl"
    with open(m, "a") as fh:
        fh.write('{"epoch": 1, "step": 4, "lo')                     # a line cut by the kill
    monkeypatch.setattr(steps_mod, "pvnet_loss", real)
    assert _train(pipeline(), runs, "pvnet", "--resume") == 0
    got = [json.loads(x) for x in m.read_text().splitlines()]
    key = [(r["step"], "loss" in r, "epoch_loss" in r) for r in got]
    assert key == [(r["step"], "loss" in r, "epoch_loss" in r) for r in ref]
    assert [r["loss"] for r in got if "loss" in r] == pytest.approx([r["loss"] for r in ref if "loss" in r])


def test_fresh_start_after_a_kill_before_the_first_checkpoint_drops_the_old_lines(setup):
    data, runs, pipeline = setup
    m = runs / PV / "metrics.jsonl"
    m.parent.mkdir(parents=True)
    m.write_text('{"epoch": 0, "step": 1, "loss": 9.0}\n')           # a killed run's line, no checkpoint
    assert _train(pipeline(), runs) == 0
    assert [json.loads(x)["step"] for x in m.read_text().splitlines() if "loss" in x][:2] == [1, 2]
    assert 9.0 not in [json.loads(x).get("loss") for x in m.read_text().splitlines()]


# ------------------------------------------------------------------------ image lists in training (8)

def _sources_pipeline(pipeline, data, lst):
    return pipeline(pvnet={"train_sources": [{"root": str(data), "split": "train_render",
                                              "image_lists": {1: str(lst)}}]})


def test_training_image_list_naming_a_missing_image_is_an_error(setup, capsys, tmp_path):
    data, runs, pipeline = setup
    lst = tmp_path / "train.txt"
    lst.write_text("000001\n000099\n")
    assert _train(_sources_pipeline(pipeline, data, lst), runs) != 0
    err = _one_line(capsys)
    assert str(lst) in err and "image 99" in err
    lst.write_text("# nothing\n")
    assert _train(_sources_pipeline(pipeline, data, lst), runs) != 0
    err = _one_line(capsys)
    assert str(lst) in err and "empty" in err and "object" not in err.split("empty")[0].split(str(lst))[-1]
    lst.write_text("000001\n000002\n000003\n000004\n")
    assert _train(_sources_pipeline(pipeline, data, lst), runs) == 0


# ------------------------------------------------------------------------------------- ablation (9)

def test_ablation_variant_named_pipeline_is_refused(setup, capsys):
    data, runs, pipeline = setup
    p = pipeline(ablation={"pipeline": {"T": 3}})
    assert innovcnn_main(["-q", "ablate", str(p), "--runs", str(runs)]) != 0
    assert "ablation.pipeline" in _one_line(capsys)
    assert not (runs / "innov").exists()


# ------------------------------------------------------------------------------- empty images (10)

def test_zero_byte_image_or_mask_is_one_line_naming_it(setup, capsys):
    data, runs, pipeline = setup
    rgb = next((data / "train_render/000000/rgb").iterdir())
    rgb.write_bytes(b"")
    assert _train(pipeline(), runs) != 0
    err = _one_line(capsys)
    assert str(rgb) in err and "empty" in err
    assert not (runs / PV / "done.json").exists()
    write_tiny_bop(data, n_images=8, split="train_render", seed=3)
    assert _train(pipeline(), runs, "pvnet", "--restart") == 0
    mask = sorted((data / "test/000000/mask_visib").iterdir())[1]
    mask.write_bytes(b"")
    assert innovcnn_main(["-q", "evaluate", str(pipeline()), "--runs", str(runs), "--no-innov"]) != 0
    err = _one_line(capsys)
    assert str(mask) in err and "empty" in err


# ------------------------------------------------------------------------- unreadable run files (12, 17)

def test_truncated_done_json_and_unreadable_config_are_one_line(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0
    done = runs / PV / "done.json"
    done.write_text(done.read_text()[:20])
    assert _train(pipeline(), runs) != 0
    err = _one_line(capsys)
    assert str(done) in err and "--restart" in err
    assert _train(pipeline(), runs, "pvnet", "--restart") == 0
    assert json.loads(done.read_text())["steps"] == 4 and not (runs / PV / "done.json.tmp").exists()
    cfg = runs / PV / "config.yaml"
    cfg.write_text("train: [unclosed\n")
    assert _train(pipeline(), runs) != 0
    err = _one_line(capsys)
    assert str(cfg) in err and "unreadable" in err and "->" not in err


class _Payload:
    def __reduce__(self):
        return (print, ("code ran",))


def test_pickle_payload_checkpoint_is_refused_in_plain_words(setup, capsys, tmp_path):
    data, runs, pipeline = setup
    bad = tmp_path / "evil.pt"
    torch.save({"format": "innovcnn-checkpoint", "model": _Payload()}, bad)
    assert innovcnn_main(["-q", "evaluate", str(pipeline()), "--pvnet", str(bad), "--no-innov",
                          "--out", str(tmp_path / "rep")]) != 0
    out = capsys.readouterr()
    assert "code ran" not in out.out
    lines = out.err.strip().splitlines()
    assert lines == [f"innovcnn: error: {bad}: not a checkpoint written by innovcnn (refused: unsafe pickle)"]


# ------------------------------------------------------------------------------------- full disk (13)

def test_full_disk_while_checkpointing_keeps_the_old_one_and_no_tmp(setup, capsys, monkeypatch):
    data, runs, pipeline = setup
    import datagen.bop.files as files
    real_fdopen, seen = os.fdopen, []

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, b):
            self.fh.write(b[: len(b) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

    def fdopen(fd, *a, **k):
        fh = real_fdopen(fd, *a, **k)
        if os.readlink(f"/proc/self/fd/{fd}").endswith("checkpoint.pt.tmp"):
            seen.append(1)
            if len(seen) == 2:       # the second checkpoint (step 4): the first (step 2) is on disk
                return Full(fh)
        return fh
    monkeypatch.setattr(files.os, "fdopen", fdopen)
    assert _train(pipeline(), runs) != 0
    err = _one_line(capsys)
    ck = runs / PV / "checkpoint.pt"
    assert str(ck) in err and "No space left" in err
    assert not (runs / PV / "checkpoint.pt.tmp").exists()
    assert load_checkpoint(ck)["meta"]["step"] == 2 and not (runs / PV / "done.json").exists()
    monkeypatch.setattr(files.os, "fdopen", real_fdopen)
    assert _train(pipeline(), runs, "pvnet", "--resume") == 0
    assert load_checkpoint(ck)["meta"]["step"] == 4


# --------------------------------------------------------------------- outputs checked first (15)

def test_bop_results_at_a_file_fails_before_the_evaluation(setup, capsys, tmp_path):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0
    f = tmp_path / "taken"
    f.write_text("mine")
    t = time.perf_counter()
    assert innovcnn_main(["-q", "evaluate", str(pipeline()), "--runs", str(runs), "--no-innov",
                          "--bop-results", str(f)]) != 0
    err = _one_line(capsys)
    assert str(f) in err and "--bop-results" in err
    assert not (runs / "report" / "results.json").exists() and f.read_text() == "mine"
    assert time.perf_counter() - t < 30
