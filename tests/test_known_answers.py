"""Known answers for the error statistics that `innovcnn evaluate` writes (results.json, report.md, the BOP19
CSV): the AUC of ADD(-S) over 0 .. 0.5 d, the median ADD(-S) in mm and in d, the median keypoint error at the
network's and at the source's resolution, the failure counts, the 2D projection rate.

The command runs in this process on a tiny dataset of 5 test images (480 x 640, object 1 a box) with a PVNet
checkpoint at 48 x 64 (no zoom: the network input is the image scaled by exactly 1/10, pixel centres at
integers, so x_net = x / 10 - 0.45). Voting + PnP (``pose_from_field``) is replaced by hand-set estimates, one
per image in order:

===== ============================= ====================================
image pose (ADD, d the diameter)     voted keypoints (network px)
===== ============================= ====================================
0     the truth: 0                  the true ones
1     moved 0.05 d along model x    true + (3, 4): 5 px off
2     moved 0.25 d                  true + (0, 2): 2 px off
3     moved 0.60 d                  true + (6, 8): 10 px off
4     none ("pnp: ...")             true + (1, 0): 1 px off
===== ============================= ====================================

A move along the model's x axis moves every model point by that much, so ADD is the move. Hence:
ADD(-S) = 2 / 5 = 40% (< 0.1 d); AUC = mean(max(0, 1 - e / 0.5)) = (1 + 0.9 + 0.5 + 0 + 0) / 5 = 0.48 (the 0.6 d
pose and the failure add nothing); median ADD(-S) = 0.25 d (failures count as infinite); median keypoint
error = median(0, 5, 2, 10, 1) = 2 px at the network's resolution, 20 px at the source's.
"""
import json

import cv2
import numpy as np
import pytest
import torch
import trimesh
import yaml
from bop_fixture import write_tiny_bop

import innovcnn.eval.evaluate as evaluate_mod
import innovcnn.infer.inference as inference_mod
from datagen.config.pipeline import to_dict
from innovcnn.cli import main as innovcnn_main
from innovcnn.config import PVNetTrainConfig
from innovcnn.eval.bop_results import read_bop19_csv
from innovcnn.eval.report import write_report
from innovcnn.nets.checkpoints import save_checkpoint
from innovcnn.nets.pvnet import PVNet

HW = (48, 64)                          # 480 x 640 scaled by 1/10
MOVES = [0.0, 0.05, 0.25, 0.60, None]  # fractions of the diameter; None: no pose
KPT_OFFSETS = [(0, 0), (3, 4), (0, 2), (6, 8), (1, 0)]
EXPECTED = {"add_s": 40.0, "auc": 0.48, "median_add_d": 0.25, "median_kpt_err": 2.0, "median_kpt_err_src": 20.0}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("known")
    data, runs = root / "data", root / "runs"
    write_tiny_bop(data, n_images=len(MOVES), split="test", seed=13)
    torch.manual_seed(0)
    tc = PVNetTrainConfig(height=HW[0], width=HW[1], net_width=0.25)
    save_checkpoint(runs / "pvnet" / "obj_000001" / "checkpoint.pt", PVNet(num_keypoints=9, width=0.25), None,
                    {"kind": "pvnet", "obj_id": 1, "num_keypoints": 9, "train_config": to_dict(tc)})
    p = root / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "name": "box", "mesh": "unused.ply"}],
                                 "evaluate": {"batch_size": 3, "overlays": 0, "device": "cpu"}}))
    scene = data / "test" / "000000"
    gt = json.loads((scene / "scene_gt.json").read_text())
    kp = json.loads((scene / "scene_kpts.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    truth = [{"R": np.asarray(gt[str(i)][0]["cam_R_m2c"], np.float64).reshape(3, 3),
              "t": np.asarray(gt[str(i)][0]["cam_t_m2c"], np.float64),
              "K": np.asarray(cam[str(i)]["cam_K"], np.float64).reshape(3, 3),
              "kpts": np.asarray(kp[str(i)][0]["kpts_2d"], np.float64)} for i in range(len(MOVES))]
    d = float(json.loads((data / "models" / "models_info.json").read_text())["1"]["diameter"])
    pts = np.asarray(trimesh.load(data / "models" / "obj_000001.ply", process=False).vertices, np.float64)
    return {"data": data, "runs": runs, "pipeline": p, "truth": truth, "d": d, "pts": pts}


def _estimate(case, truth, d):
    g = truth[case]
    if MOVES[case] is None:
        return None, None
    return g["R"], g["t"] + MOVES[case] * d * g["R"][:, 0]


def _proj_reference(R, t, g, pts) -> float:
    def uv(R_, t_):
        return cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(R_)[0], t_.reshape(3, 1), g["K"], None)[0]
    return float(np.linalg.norm((uv(R, t) - uv(g["R"], g["t"])).reshape(-1, 2), axis=1).mean())


def _table_row(md: str, title_start: str, label: str) -> list[str]:
    """The cells after the label of row ``label`` in the table under the '### title_start...' heading."""
    section = md.split("### " + title_start, 1)[1].split("###", 1)[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|")]
    hits = [r[1:] for r in rows if r[0] == label]
    assert len(hits) == 1, (label, rows)
    return hits[0]


def test_evaluate_writes_the_known_error_statistics(dataset, monkeypatch, tmp_path, capsys):
    truth, d = dataset["truth"], dataset["d"]
    served = []

    def known_poses(mask, X, kpts_3d, K_list, ev, generator=None):
        out = []
        for _ in range(mask.shape[0]):
            case = len(served)
            served.append(case)
            R, t = _estimate(case, truth, d)
            kpts = truth[case]["kpts"] / 10.0 - 0.45 + np.asarray(KPT_OFFSETS[case], np.float64)
            out.append({"R": R, "t": t, "kpts_2d": kpts, "reason": None if R is not None else "pnp: 3 keypoints"})
        return out

    monkeypatch.setattr(inference_mod, "pose_from_field", known_poses)
    rep_dir, bop_dir = tmp_path / "rep", tmp_path / "bop"
    assert innovcnn_main(["-q", "evaluate", str(dataset["pipeline"]), "--runs", str(dataset["runs"]), "--no-innov",
                          "--out", str(rep_dir), "--bop-results", str(bop_dir)]) == 0
    capsys.readouterr()
    assert served == list(range(len(MOVES)))
    js = json.loads((rep_dir / "results.json").read_text())
    (s,) = js["objects"]
    rows = js["per_image"]["1"]["pvnet"]
    assert [r["im_id"] for r in rows] == list(range(len(MOVES)))           # scored in the order served

    # per image: ADD is the move, exactly (up to the float32 truth the evaluation holds)
    for case, r in enumerate(rows):
        if MOVES[case] is None:
            assert r["add"] is None and r["reason"] == "pnp: 3 keypoints" and not r["add_ok"]
        else:
            assert r["add"] == pytest.approx(MOVES[case] * d, abs=1e-3)
        assert r["kpt_err"] == pytest.approx(float(np.hypot(*KPT_OFFSETS[case])), abs=1e-4)
        assert r["kpt_err_src"] == pytest.approx(10.0 * np.hypot(*KPT_OFFSETS[case]), abs=1e-3)
    # the summary: hand-computed above
    pv = s["pvnet"]
    assert pv["add_s"] == EXPECTED["add_s"]
    assert pv["auc"] == pytest.approx(EXPECTED["auc"], abs=1e-6)
    assert pv["median_add_d"] == pytest.approx(EXPECTED["median_add_d"], abs=1e-6)
    assert pv["median_add_mm"] == pytest.approx(EXPECTED["median_add_d"] * d, abs=1e-3)
    assert pv["median_kpt_err"] == pytest.approx(EXPECTED["median_kpt_err"], abs=1e-4)
    assert pv["median_kpt_err_src"] == pytest.approx(EXPECTED["median_kpt_err_src"], abs=1e-3)
    assert pv["failures"] == {"pnp": 1}
    proj_ok = [MOVES[c] is not None and _proj_reference(*_estimate(c, truth, d), truth[c], dataset["pts"]) < 5.0
               for c in range(len(MOVES))]
    assert proj_ok[0] and not proj_ok[4] and not all(proj_ok[:4])           # the 2D test is not vacuous
    assert pv["proj"] == pytest.approx(100.0 * sum(proj_ok) / len(MOVES), abs=1e-9)

    # report.md shows the same numbers
    md = (rep_dir / "report.md").read_text()
    assert _table_row(md, "ADD(-S) (", "box") == ["40.00"]
    assert _table_row(md, "2D projection", "box") == [f"{100.0 * sum(proj_ok) / len(MOVES):.2f}"]
    assert _table_row(md, "Errors", "box") == ["PVNet", "0.48", f"{0.25 * d:.2f}", "0.25", "2.00", "20.00"]

    # the BOP19 CSV holds the estimated poses, the failure left out
    (csv_file,) = bop_dir.glob("pvnet_*.csv")
    back = read_bop19_csv(csv_file)
    assert [b["im_id"] for b in back] == [c for c in range(len(MOVES)) if MOVES[c] is not None]
    for b in back:
        R, t = _estimate(b["im_id"], truth, d)
        assert np.array_equal(b["R"], R) and np.array_equal(b["t"], t)
        assert (b["scene_id"], b["obj_id"], b["score"]) == (0, 1, 1.0) and b["time"] > 0


def _row(add, reason=None):
    return {"index": 0, "scene_id": 0, "im_id": 0, "reason": reason, "add": add, "proj": None if add is None else 1.0,
            "add_ok": add is not None and add < 10.0, "proj_ok": add is not None, "sd": 0.5,
            "kpt_err": 1.0, "kpt_err_src": 4.0, "R": None, "t": None}


def test_report_auc_of_both_models_and_its_improvement(tmp_path):
    """write_report (what `innovcnn evaluate` calls) on hand-made rows of a 100 mm object: PVNet errors
    0, 5 mm and a failure give AUC (1 + 0.9 + 0) / 3; PVNet + Innovation 0, 0, 25 mm give (1 + 1 + 0.5) / 3;
    the improvement is their difference, 0.2."""
    res = {"obj_id": 7, "images": 3, "symmetric": False, "diameter": 100.0, "curve": None,
           "pvnet": [_row(0.0), _row(5.0), _row(None, "empty mask")],
           "innov": [_row(0.0), _row(0.0), _row(25.0)]}
    write_report([res], tmp_path, {"note": "hand-made"}, names={7: "cup"})
    (s,) = json.loads((tmp_path / "results.json").read_text())["objects"]
    assert s["pvnet"]["auc"] == pytest.approx(1.9 / 3, abs=1e-12)
    assert s["innov"]["auc"] == pytest.approx(2.5 / 3, abs=1e-12)
    assert s["improvement"]["auc"] == pytest.approx(0.2, abs=1e-12)
    assert (s["pvnet"]["median_add_mm"], s["innov"]["median_add_mm"]) == (5.0, 0.0)
    assert (s["pvnet"]["median_add_d"], s["innov"]["median_add_d"]) == (0.05, 0.0)
    md = (tmp_path / "report.md").read_text()
    section = md.split("### Errors", 1)[1].split("###", 1)[0]
    assert "| cup | PVNet | 0.63 | 5.00 | 0.05 | 1.00 | 4.00 |" in section
    assert "| cup | PVNet + Innovation | 0.83 | 0.00 | 0.00 | 1.00 | 4.00 |" in section


def _flags_result(obj_id, innov_ok):
    pv = [_row(0.0) for _ in innov_ok]
    inn = [_row(1.0 if ok else 50.0) for ok in innov_ok]
    return {"obj_id": obj_id, "images": len(innov_ok), "symmetric": False, "diameter": 100.0, "curve": None,
            "pvnet": pv, "innov": inn}


def test_ablation_table_is_the_mean_add_s_of_each_variant(tmp_path, monkeypatch, capsys):
    """`innovcnn ablate` with training left out and the evaluation replaced by hand-set results per variant
    and object: each variant's figure is the mean over the objects of PVNet + Innovation's ADD(-S) rate."""
    import innovcnn.pipeline as pipeline_mod
    hand = {("pipeline", 1): [True, False, False, False], ("pipeline", 2): [True, True, False],   # 25, 66.67
            ("no_ae", 1): [True, True, True, False], ("no_ae", 2): [False, False, False]}          # 75, 0
    expected = {"pipeline": (25.0 + 200.0 / 3) / 2, "no_ae": 37.5}
    trained = []
    monkeypatch.setattr(pipeline_mod, "train_stage", lambda cfg, kind, data, runs, **kw: trained.append(runs))

    def hand_results(data, oid, pvnet_ckpt, ev, innov_ckpt=None, **kw):
        parts = innov_ckpt.parts
        variant = parts[parts.index("ablation") + 1] if "ablation" in parts else "pipeline"
        return _flags_result(oid, hand[(variant, oid)])
    monkeypatch.setattr(evaluate_mod, "evaluate_object", hand_results)
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(tmp_path / "data"), "objects": [
        {"id": 1, "name": "a", "mesh": "unused.ply"}, {"id": 2, "name": "b", "mesh": "unused.ply"}],
        "ablation": {"no_ae": {"autoencoder": False}}}))
    runs = tmp_path / "runs"
    assert innovcnn_main(["-q", "ablate", str(p), "--runs", str(runs)]) == 0
    capsys.readouterr()
    assert trained == [runs, runs / "ablation" / "no_ae"]
    table = json.loads((runs / "report" / "ablation.json").read_text())
    assert {k: v["add_s"] for k, v in table.items()} == pytest.approx(expected, abs=1e-9)
    assert table["no_ae"]["settings"]["autoencoder"] is False and table["pipeline"]["settings"]["autoencoder"]
    md = (runs / "report" / "ablation.md").read_text()
    rows = {r[0]: r[-1] for r in ([c.strip() for c in line.strip().strip("|").split("|")]
                                  for line in md.splitlines() if line.startswith("| ") and "---" not in line)}
    assert rows["pipeline"] == "45.83" and rows["no_ae"] == "37.50"


def test_bop19_time_is_the_whole_images_time(tmp_path):
    """The BOP19 CSV's time (what `innovcnn evaluate --bop-results` writes through rows_from_evaluation): an
    image's seconds over every object evaluated on it, the same on each of its lines; no line without a pose."""
    from innovcnn.eval.bop_results import rows_from_evaluation, write_bop19_csv
    R, t = np.eye(3), np.array([1.0, 2.0, 500.0])

    def row(im, seconds, posed=True):
        return {"scene_id": 3, "im_id": im, "time_s": seconds, "R": R if posed else None, "t": t if posed else None}
    results = [{"obj_id": 1, "pvnet": [row(0, 0.25), row(1, 0.5)]},
               {"obj_id": 2, "pvnet": [row(1, 0.125), row(2, 1.0, posed=False)]}]
    write_bop19_csv(tmp_path / "r.csv", rows_from_evaluation(results, "pvnet"))
    back = [(b["scene_id"], b["im_id"], b["obj_id"], b["time"]) for b in read_bop19_csv(tmp_path / "r.csv")]
    assert back == [(3, 0, 1, 0.25), (3, 1, 1, 0.625), (3, 1, 2, 0.625)]
