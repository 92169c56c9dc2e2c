"""Training speed settings and budgets: a compiled step gives the eager step's loss, the thread setting is what a
training run observes, and every run's budget reaches results.json and the report (in units where known)."""
import dataclasses
import json
import shutil
import threading

import pytest
import torch
from bop_fixture import write_tiny_bop

from innovcnn.config import EvaluateConfig, PVNetTrainConfig
from innovcnn.eval.evaluate import evaluate_object
from innovcnn.eval.report import write_report
from innovcnn.nets import budget as B
from innovcnn.train.loader import _prefetched
from innovcnn.train.loop import train


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("budget")
    write_tiny_bop(root, n_images=8, split="train_render", seed=2, size=(120, 160))
    write_tiny_bop(root, n_images=4, split="test", seed=2, size=(120, 160))
    return root


def _cfg(**kw):
    base = dict(epochs=5, batch_size=4, lr=3e-3, height=32, width=40, splits=["train_render"], num_workers=0,
                val_every=0, net_width=0.125, max_steps=3, log_every=1)
    base.update(kw)
    c = PVNetTrainConfig(**base)
    c.augment = dataclasses.replace(c.augment, enable=False)
    return c


def _metrics(runs):
    return [json.loads(line) for line in (runs / "pvnet" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]


def _compiler_missing() -> str | None:
    if not hasattr(torch, "compile"):
        return "this torch has no torch.compile"
    if not (shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")):
        return "no C++ compiler on PATH (torch.compile's CPU backend needs one)"
    return None


@pytest.mark.skipif(_compiler_missing() is not None, reason=str(_compiler_missing()))
def test_training_with_compile_gives_the_eager_losses(tiny_data, tmp_path):
    """``compile: true`` through train(): the same weights and the same batches (a fixed batch order from the
    seed, no augmentation) give the eager run's loss at every step within 1e-3 relative (the compiler may reorder
    fp32 reductions; nothing else may differ), and the checkpoint holds plain (uncompiled) parameter names.
    One test: compiling even this tiny net takes a minute of C++ builds."""
    eager = train("pvnet", tiny_data, tmp_path / "e", 1, _cfg(num_threads=1), progress=False)
    comp = train("pvnet", tiny_data, tmp_path / "c", 1, _cfg(num_threads=1, compile=True), progress=False)
    le = [m["loss"] for m in _metrics(tmp_path / "e") if "loss" in m]
    lc = [m["loss"] for m in _metrics(tmp_path / "c") if "loss" in m]
    assert len(le) == len(lc) == 3 and lc == pytest.approx(le, rel=1e-3)
    assert comp["budget"]["compile"] is True and eager["budget"]["compile"] is False
    sd = torch.load(comp["checkpoint"], weights_only=True)["model"]
    assert not any(k.startswith("_orig_mod") for k in sd)


@pytest.mark.parametrize("num_threads", [1, 3])
def test_thread_setting_is_what_the_run_observes(tiny_data, tmp_path, num_threads):
    before = torch.get_num_threads()
    s = train("pvnet", tiny_data, tmp_path, 1, _cfg(num_threads=num_threads), progress=False)
    seen = {m["threads"] for m in _metrics(tmp_path) if "loss" in m}
    assert seen == {num_threads} and s["threads"] == num_threads and s["budget"]["threads"] == num_threads
    assert torch.get_num_threads() == before                   # restored after the run


def test_auto_threads_are_the_cores_less_the_loader_workers(tiny_data, tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    monkeypatch.setattr(B, "available_cores", lambda: 3)
    assert (B.resolve_threads(0, 0), B.resolve_threads(0, 1), B.resolve_threads(0, 5), B.resolve_threads(2, 1)) == \
        (3, 2, 1, 2)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "3")                 # three ranks on this machine: one core each
    assert B.resolve_threads(0, 0) == 1
    monkeypatch.delenv("LOCAL_WORLD_SIZE")
    monkeypatch.setenv("OMP_NUM_THREADS", "2")                  # an explicit OMP_NUM_THREADS caps auto
    assert B.resolve_threads(0, 0) == 2 and B.resolve_threads(3, 0) == 3
    monkeypatch.delenv("OMP_NUM_THREADS")
    s = train("pvnet", tiny_data, tmp_path, 1, _cfg(num_threads=0), progress=False)      # 3 cores, no workers
    assert s["threads"] == 3 and {m["threads"] for m in _metrics(tmp_path) if "loss" in m} == {3}


def test_budget_reaches_results_json_and_the_report(tiny_data, tmp_path):
    s = train("pvnet", tiny_data, tmp_path / "runs", 1, _cfg(num_threads=1), progress=False)
    b = s["budget"]
    assert (b["steps"], b["threads"], b["precision"], b["compile"], b["batch_size"], b["size"]) == \
        (3, 1, "fp32", False, 4, [32, 40])
    assert b["cpu"] == B.cpu_model() and b["train_s"] > 0 and b["minutes"] == pytest.approx(b["train_s"] / 60, abs=0.01)
    assert 0 <= b["data_wait_s"] <= b["train_s"]
    ev = EvaluateConfig(t_max=2, batch_size=4, overlays=0)
    res = evaluate_object(tiny_data, 1, s["checkpoint"], ev, progress=False)
    write_report([res], tmp_path / "rep", {}, names={1: "box"})
    js = json.loads((tmp_path / "rep" / "results.json").read_text())
    got = js["objects"][0]["budget"]["pvnet"]
    assert got == json.loads(json.dumps(b))                      # the checkpoint's record, whole
    md = (tmp_path / "rep" / "report.md").read_text()
    assert md.count("Trained: box: PVNet 3 steps of 4 at 32x40") == 3   # under each accuracy table
    # units: train_s / the unit measured on the same CPU; none for a unit of another CPU
    unit = {"unit_ms": 250.0, "cpu": b["cpu"]}
    assert B.with_units(b, unit)["units"] == round(1000 * b["train_s"] / 250.0)
    assert "units" not in B.with_units(b, {"unit_ms": 250.0, "cpu": "another CPU"})
    n = round(1000 * b["train_s"] / 250.0)
    assert f"({n:,} units of 250 ms)" in B.format_budget(B.with_units(b, unit))


def test_unit_file_round_trip(tmp_path):
    p = B.write_unit(tmp_path, 912.34)
    rec = B.read_unit(tmp_path)
    assert p.name == B.UNIT_FILE and rec["unit_ms"] == 912.3 and rec["cpu"] == B.cpu_model()
    assert rec["step"] == B.UNIT_STEP and B.read_unit(tmp_path / "none") is None


def test_prefetch_thread_gives_the_same_losses(tiny_data, tmp_path):
    """Loading the next batch in a thread (prefetch 1, the default) trains on exactly what loading in the step
    does (prefetch 0): the same losses to the bit, and the time the steps waited for data is recorded."""
    a = train("pvnet", tiny_data, tmp_path / "a", 1, _cfg(num_threads=1, prefetch=0, max_steps=4), progress=False)
    b = train("pvnet", tiny_data, tmp_path / "b", 1, _cfg(num_threads=1, prefetch=1, max_steps=4), progress=False)
    la = [m["loss"] for m in _metrics(tmp_path / "a") if "loss" in m]
    lb = [m["loss"] for m in _metrics(tmp_path / "b") if "loss" in m]
    assert len(la) == 4 and la == lb
    assert a["data_wait_s"] >= 0 and b["data_wait_s"] >= 0
    # the run's prefetch thread has ended with it
    assert not any(t.name == "innovcnn-prefetch" and t.is_alive() for t in threading.enumerate())


def test_prefetched_raises_where_the_item_failed_and_stops_early():

    def make(i):
        if i == 2:
            raise ValueError("bad item 2")
        return i * 10

    got = []
    with pytest.raises(ValueError, match="bad item 2"):
        for v in _prefetched(make, range(5), 1):
            got.append(v)
    assert got == [0, 10]
    def alive():
        return sum(t.name == "innovcnn-prefetch" and t.is_alive() for t in threading.enumerate())

    before = alive()
    for n_items in (1000, 3):                 # stopped while the thread still loads, or after it has finished
        gen = _prefetched(lambda i: i, range(n_items), 2)
        assert [next(gen), next(gen)] == [0, 1]
        gen.close()                                               # the consumer stops: the thread ends
        assert alive() == before


def test_the_unit_of_a_runs_folder_is_kept(tmp_path, monkeypatch):
    """`innovcnn run` measures the unit once per runs folder: a unit recorded on this CPU model is kept (a later
    measurement of a shared machine would convert the same training time with another speed); a unit of
    another CPU model is measured again."""
    B.write_unit(tmp_path, 1152.7)
    monkeypatch.setattr(B, "measure_unit_ms", lambda: pytest.fail("measured again"))
    assert B.recorded_unit(tmp_path, "cpu") == 1152.7
    rec = json.loads((tmp_path / B.UNIT_FILE).read_text())
    rec["cpu"] = "another CPU"
    (tmp_path / B.UNIT_FILE).write_text(json.dumps(rec))
    monkeypatch.setattr(B, "measure_unit_ms", lambda: 500.0)
    assert B.recorded_unit(tmp_path, "cpu") == 500.0 and B.read_unit(tmp_path)["cpu"] == B.cpu_model()


def test_the_unit_measured_again_is_the_mean_of_both(tmp_path, monkeypatch):
    """A run that measured the unit at its start measures it again after training and records the mean, with
    both measurements beside it, and the runs that follow read the mean."""
    B.write_unit(tmp_path, 500.0)
    monkeypatch.setattr(B, "measure_unit_ms", lambda: 700.0)
    assert B.remeasure_unit(tmp_path, 500.0) == 600.0
    rec = B.read_unit(tmp_path)
    assert rec["unit_ms"] == 600.0 and rec["measurements_ms"] == [500.0, 700.0]
    monkeypatch.setattr(B, "measure_unit_ms", lambda: pytest.fail("measured again"))
    assert B.recorded_unit(tmp_path, "cpu") == 600.0
