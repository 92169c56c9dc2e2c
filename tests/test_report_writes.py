"""Evaluation reports on a full disk: results.json, report.md, curves.png and the overlays are written whole or
not at all (the previous file stays), and the failure is one error naming the file."""
import json

import numpy as np
import pytest
from disk_full import disk_full

from innovcnn.errors import InnovcnnError
from innovcnn.eval.report import write_overlays, write_report


def _result(shift: float = 0.0) -> dict:
    """A small evaluate_object result (two images, PVNet and PVNet + Innovation, with a curve)."""
    def rows(add):
        return [{"scene_id": 0, "im_id": i, "index": i, "reason": None, "add": a, "add_ok": a < 10.0,
                 "proj_ok": a < 5.0, "sd": 0.5 - 0.1 * i, "kpt_err": 1.0 + i, "kpt_err_src": 2.0 + i,
                 "R": np.eye(3), "t": np.array([0.0, 0.0, 500.0])} for i, a in enumerate(add)]
    return {"obj_id": 1, "images": 2, "symmetric": False, "diameter": 100.0,
            "pvnet": rows([4.0 + shift, 12.0]), "innov": rows([3.0 + shift, 11.0]),
            "curve": {"t": [0, 1], "rho": [0.0, 0.05], "sd": [0.5, 0.4], "add_acc": [50.0, 50.0]}, "budget": {}}


@pytest.fixture
def earlier_report(tmp_path):
    """A report folder holding an earlier run's results.json, report.md and curves.png (their bytes)."""
    write_report([_result()], tmp_path, {"run": "earlier"})
    return {n: (tmp_path / n).read_bytes() for n in ("results.json", "report.md", "curves.png")}


@pytest.mark.parametrize("name", ["results.json", "report.md", "curves.png"])
def test_a_full_disk_keeps_the_previous_report_file(tmp_path, monkeypatch, earlier_report, name):
    state = disk_full(monkeypatch, tmp_path, name + "*")
    with pytest.raises(InnovcnnError) as err:
        write_report([_result(shift=1.0)], tmp_path, {"run": "later"})
    assert state["failed"], "the simulated full disk was not reached"
    msg = str(err.value)
    assert str(tmp_path / name) in msg and "No space left on device" in msg and "\n" not in msg
    assert (tmp_path / name).read_bytes() == earlier_report[name]          # intact, not cut short
    assert not list(tmp_path.glob("*.tmp"))                                 # no stray temporary file


def _overlay_input(tmp_path):
    """(object model of a tiny dataset, one overlay record of a pose at 700 mm) for write_overlays."""
    from bop_fixture import LINEMOD_K, write_tiny_bop

    from innovcnn.eval.evaluate import load_object_model
    obj = load_object_model(write_tiny_bop(tmp_path / "d", n_images=1, split="test", seed=2), 1)
    pose = {"R": np.eye(3), "t": np.array([0.0, 0.0, 700.0])}
    return obj, {"image": np.zeros((48, 64, 3), np.uint8), "K": LINEMOD_K / [[10], [10], [1]],
                 "gt": (np.eye(3), pose["t"]), "steps": [(0, pose)], "kpts": [(0, np.zeros((9, 2)))],
                 "kpts_gt": np.zeros((9, 2))}


def test_a_full_disk_leaves_no_partial_overlay(tmp_path, monkeypatch):
    obj, ov = _overlay_input(tmp_path)
    out = tmp_path / "ov"
    state = disk_full(monkeypatch, out, "obj_000001_001.png*")
    with pytest.raises(InnovcnnError) as err:
        write_overlays([ov, ov], obj, out, 1)
    assert state["failed"]
    assert str(out / "obj_000001_001.png") in str(err.value)
    assert [p.name for p in out.iterdir()] == ["obj_000001_000.png"]          # the good one, no partial file
    assert (out / "obj_000001_000.png").stat().st_size > 0


def test_report_is_written_whole(tmp_path, earlier_report):
    write_report([_result(shift=1.0)], tmp_path, {"run": "later"})
    assert json.loads((tmp_path / "results.json").read_text())["settings"] == {"run": "later"}
    assert (tmp_path / "report.md").read_text().startswith("# Evaluation report")
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_earlier_evaluations_further_overlays_are_removed(tmp_path):
    obj, ov = _overlay_input(tmp_path)
    out = tmp_path / "ov"
    write_overlays([ov, ov, ov], obj, out, 1)
    write_overlays([ov], obj, out, 2)
    (out / "mine.png").write_bytes(b"x")
    write_overlays([ov], obj, out, 1)                      # fewer this time: 001 and 002 are the earlier run's
    assert sorted(p.name for p in out.iterdir()) == ["mine.png", "obj_000001_000.png", "obj_000002_000.png"]
