"""BOP19 results: the CSV round trip returns the evaluated poses, a known pose scores the expected ADD, and
`innovcnn evaluate --bop-results` writes one file per method named as the BOP toolkit expects."""
import dataclasses
import json

import numpy as np
import pytest
import yaml
from bop_fixture import write_tiny_bop

from innovcnn.cli import main as innovcnn_main
from innovcnn.config import PVNetTrainConfig
from innovcnn.eval.bop_results import BopResultsError, read_bop19_csv, result_name, write_bop19_csv
from innovcnn.eval.evaluate import load_object_model
from innovcnn.metrics import add, add_correct
from innovcnn.train.loop import train


def test_result_name_follows_the_toolkit():
    assert result_name("pvnet", "lmo", "test") == "pvnet_lmo-test.csv"
    assert result_name("pvnet_innov", "my-data_set", "test") == "pvnet-innov_mydataset-test.csv"


def test_round_trip_and_known_add(tmp_path):
    root = write_tiny_bop(tmp_path / "d", n_images=2, split="test", seed=2)
    obj = load_object_model(root, 1)
    gt = json.loads((root / "test" / "000000" / "scene_gt.json").read_text())["0"][0]
    R_gt = np.array(gt["cam_R_m2c"], np.float64).reshape(3, 3)
    t_gt = np.array(gt["cam_t_m2c"], np.float64)
    shift = np.array([0.0, 0.0, 0.05 * obj.diameter])                 # 5% of the diameter along the optical axis
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rows = [{"scene_id": 0, "im_id": 0, "obj_id": 1, "score": 0.5, "R": R_gt, "t": t_gt + shift, "time": 0.25},
            {"scene_id": 0, "im_id": 1, "obj_id": 1, "score": 1.0, "R": q * np.sign(np.linalg.det(q)),
             "t": [1.0, 2.0, 3.0], "time": 0.125},
            {"scene_id": 0, "im_id": 1, "obj_id": 2, "R": None, "t": None, "time": 0.1}]      # no pose: left out
    p = write_bop19_csv(tmp_path / "r" / "m_d-test.csv", rows)
    assert p.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    back = read_bop19_csv(p)
    assert len(back) == 2
    for a, b in zip(rows, back):
        assert np.array_equal(np.asarray(a["R"], np.float64), b["R"])        # repr(float): exact
        assert np.array_equal(np.asarray(a["t"], np.float64), b["t"])
        assert (b["scene_id"], b["im_id"], b["obj_id"], b["score"], b["time"]) == \
            (a["scene_id"], a["im_id"], a["obj_id"], a["score"], a["time"])
    err = add(back[0]["R"], back[0]["t"], R_gt, t_gt, obj.pts)
    assert err == pytest.approx(0.05 * obj.diameter, rel=1e-9)            # a pure translation: ADD = |shift|
    assert add_correct(err, obj.diameter)


def test_bad_csv_is_one_line(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,1.0,1 2 3,0 0 0,0.1\n")
    with pytest.raises(BopResultsError, match="line 2"):
        read_bop19_csv(p)


def test_evaluate_writes_bop_results(tmp_path, capsys):
    data = tmp_path / "data"
    write_tiny_bop(data, n_images=16, split="train_render", seed=4)
    write_tiny_bop(data, n_images=6, split="test", seed=4)
    pv = PVNetTrainConfig(max_steps=1, batch_size=8, lr=3e-3, height=64, width=80, splits=["train_render"],
                          num_workers=0, val_every=0, net_width=0.25)     # near its random start: noisy masks
    pv.augment = dataclasses.replace(pv.augment, enable=False)
    runs = tmp_path / "runs"
    train("pvnet", data, runs, 1, pv, progress=False)
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "evaluate": {"t_max": 1, "overlays": 0, "batch_size": 3}}))
    assert innovcnn_main(["-q", "evaluate", str(p), "--runs", str(runs), "--no-innov",
                          "--bop-results", str(tmp_path / "bop"), "--bop-dataset", "tiny"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [f.rsplit("/", 1)[1] for f in out["bop_results"]] == ["pvnet_tiny-test.csv"]
    res = json.loads((runs / "report" / "results.json").read_text())["per_image"]["1"]["pvnet"]
    back = {(r["scene_id"], r["im_id"]): r for r in read_bop19_csv(out["bop_results"][0])}
    found = [r for r in res if r["R"] is not None]
    assert len(found) >= 1 and len(back) == len(found)
    for r in found:
        b = back[(r["scene_id"], r["im_id"])]
        assert np.allclose(b["R"], r["R"], atol=0, rtol=0) and np.allclose(b["t"], r["t"], atol=0, rtol=0)
        assert b["time"] > 0


def test_a_full_disk_keeps_the_previous_csv(tmp_path, monkeypatch):
    """The CSV is written whole or not at all; the failure is one BopResultsError naming the file."""
    from disk_full import disk_full
    row = {"scene_id": 0, "im_id": 0, "obj_id": 1, "score": 1.0, "R": np.eye(3), "t": [1.0, 2.0, 3.0], "time": 0.5}
    p = write_bop19_csv(tmp_path / "m_d-test.csv", [row])
    before = p.read_bytes()
    state = disk_full(monkeypatch, tmp_path, "m_d-test.csv*")
    with pytest.raises(BopResultsError) as err:
        write_bop19_csv(p, [row, {**row, "im_id": 1}])
    assert state["failed"] and str(p) in str(err.value) and "No space left on device" in str(err.value)
    assert p.read_bytes() == before and sorted(f.name for f in tmp_path.iterdir()) == ["m_d-test.csv"]
