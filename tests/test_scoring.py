"""Known answers for the numbers the project reports: poses whose ADD, ADD-S and 2D projection are known in
closed form go through ``evaluate_object`` (the poses replace PVNet's, nothing else changes), and hand-made
per-image results go through ``summarize`` and ``write_report``, whose tables are parsed back.

Objects: two boxes of ``write_tiny_bop`` (8 corners as model points). Object 2 is declared symmetric in
``models_info.json`` (a half turn about its z axis, which maps a box's corners onto themselves), object 1 is
not. Cases, one per test image, each applied to both objects:

0. the truth: ADD = ADD-S = 0, projection 0;
1. the truth moved by 0.09 d along the model's x axis: ADD = ADD-S = 0.09 d (below the 0.1 d threshold);
2. moved by 0.11 d: ADD = ADD-S = 0.11 d (above it);
3. a half turn about the model's z axis: ADD-S = 0, ADD = 2 sqrt(hx^2 + hy^2) (every corner moves that far);
4. moved sideways (camera x) so that the mean pixel shift at the *source* resolution is 3 px;
5. the same for 8 px: fails the 5 px test at the source resolution, but would pass at the network's
   (8 times smaller) one.

For a sideways move dx in camera x the projections move by fx dx / z_i in x only, so the 2D projection error
is fx dx mean(1 / z_i), exactly. Along the model's x axis ADD-S equals the move because the nearest moved
corner of each corner is its own copy (corners are 2 h apart, h >= 15 mm; the move is at most 0.11 d).
"""
import json
import math
import re

import numpy as np
import pytest
import torch
from bop_fixture import LINEMOD_K, write_tiny_bop

import innovcnn.eval.evaluate as evaluate_mod
import innovcnn.infer.inference as inference_mod
from datagen.config.pipeline import to_dict
from innovcnn.config import EvaluateConfig, PVNetTrainConfig
from innovcnn.data.dataset import PoseDataset
from innovcnn.eval.report import markdown_tables, summarize, write_report
from innovcnn.nets.checkpoints import save_checkpoint
from innovcnn.nets.pvnet import PVNet

HW = (64, 80)               # network resolution; the source images are 480 x 640 (K 8 times larger)
N_CASES = 6
HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def scored_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("scoring")
    data = root / "data"
    write_tiny_bop(data, n_images=N_CASES, obj_ids=(1, 2), split="test", seed=11)
    info_path = data / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    sym = np.eye(4)
    sym[:3, :3] = HALF_TURN_Z
    info["2"]["symmetries_discrete"] = [sym.reshape(-1).tolist()]
    info_path.write_text(json.dumps(info))
    torch.manual_seed(0)
    tc = PVNetTrainConfig(height=HW[0], width=HW[1], net_width=0.25)
    ckpt = root / "pvnet.pt"
    save_checkpoint(ckpt, PVNet(num_keypoints=9, width=0.25), None,
                    {"kind": "pvnet", "obj_id": 1, "num_keypoints": 9, "train_config": to_dict(tc)})
    return data, ckpt


def _source_shift_mm(R, t, pts, px):
    """dx (mm, camera x) that moves the projections of ``pts`` by ``px`` source pixels on average."""
    z = (pts @ R.T + t)[:, 2]
    return px / (LINEMOD_K[0, 0] * np.mean(1.0 / z))


def _estimate(case, R, t, pts, diameter):
    if case == 0:
        return R, t
    if case in (1, 2):
        return R, t + (0.09 if case == 1 else 0.11) * diameter * R[:, 0]
    if case == 3:
        return R @ HALF_TURN_Z, t
    dx = _source_shift_mm(R, t, pts, 3.0 if case == 4 else 8.0)
    return R, t + np.array([dx, 0.0, 0.0])


def _proj_reference(R_est, t_est, R, t, pts):
    """Mean pixel distance of the two projections with the source camera, by cv2.projectPoints."""
    import cv2

    def project(R_, t_):
        uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(R_)[0], t_.reshape(3, 1), LINEMOD_K, None)
        return uv.reshape(-1, 2)
    return float(np.linalg.norm(project(R_est, t_est) - project(R, t), axis=1).mean())


def _evaluate_with_known_poses(data, ckpt, obj_id, monkeypatch):
    """evaluate_object with PVNet's voting + PnP replaced by the case poses of each test image."""
    obj = evaluate_mod.load_object_model(data, obj_id)
    ds = PoseDataset(data, splits=("test",), obj_id=obj_id, out_hw=HW, augment=None)
    assert len(ds) == N_CASES and [ds.info(i)["im_id"] for i in range(N_CASES)] == list(range(N_CASES))
    truth = [(ds[i]["R_m2c"].double().numpy(), ds[i]["t_m2c"].double().numpy()) for i in range(N_CASES)]
    served = []

    def known_poses(mask, X, kpts_3d, K_list, ev, generator=None):
        out = []
        for _ in range(mask.shape[0]):
            i = len(served)
            R, t = _estimate(ds.info(i)["im_id"], *truth[i], obj.pts, obj.diameter)
            served.append(i)
            out.append({"R": R, "t": t, "kpts_2d": np.zeros((9, 2)), "reason": None})
        return out

    monkeypatch.setattr(inference_mod, "pose_from_field", known_poses)
    ev = EvaluateConfig(batch_size=4, overlays=0, device="cpu")
    res = evaluate_mod.evaluate_object(data, obj_id, ckpt, ev, progress=False)
    assert served == list(range(N_CASES)) and [r["index"] for r in res["pvnet"]] == served
    return res, obj, truth, ds


@pytest.mark.parametrize("obj_id, symmetric", [(1, False), (2, True)])
def test_evaluation_scores_known_poses(scored_data, monkeypatch, obj_id, symmetric):
    data, ckpt = scored_data
    res, obj, truth, ds = _evaluate_with_known_poses(data, ckpt, obj_id, monkeypatch)
    assert res["symmetric"] is symmetric and obj.symmetric is symmetric      # from models_info.json
    d = obj.diameter
    h = obj.pts.max(0)
    assert len(obj.pts) == 8 and np.allclose(np.abs(obj.pts), h)            # the box's corners
    rows = {ds.info(r["index"])["im_id"]: r for r in res["pvnet"]}
    dx = {c: _source_shift_mm(*truth[c], obj.pts, px) for c, px in ((4, 3.0), (5, 8.0))}

    # ADD(-S), mm
    assert rows[0]["add"] == pytest.approx(0.0, abs=1e-9)
    assert rows[1]["add"] == pytest.approx(0.09 * d, rel=1e-6)
    assert rows[2]["add"] == pytest.approx(0.11 * d, rel=1e-6)
    if symmetric:
        assert rows[3]["add"] == pytest.approx(0.0, abs=1e-6)             # ADD-S: the half turn is a symmetry
        assert rows[4]["add"] <= dx[4] * (1 + 1e-9) and rows[5]["add"] <= dx[5] * (1 + 1e-9)
    else:
        assert rows[3]["add"] == pytest.approx(2 * math.hypot(h[0], h[1]), rel=1e-6)   # ADD
        assert rows[4]["add"] == pytest.approx(dx[4], rel=1e-6)
        assert rows[5]["add"] == pytest.approx(dx[5], rel=1e-6)
    # the threshold is 0.1 d, strictly: 0.09 d passes, 0.11 d fails
    assert [rows[c]["add_ok"] for c in range(4)] == [True, True, False, symmetric]
    assert rows[4]["add_ok"] is bool(rows[4]["add"] < 0.1 * d) and rows[4]["add_ok"]      # 3 px: about 4 mm
    assert rows[5]["add_ok"] is bool(rows[5]["add"] < 0.1 * d)

    # 2D projection, px at the source resolution (480 x 640), not the network's (64 x 80)
    assert rows[0]["proj"] == pytest.approx(0.0, abs=1e-9)
    assert rows[4]["proj"] == pytest.approx(3.0, rel=1e-5)
    assert rows[5]["proj"] == pytest.approx(8.0, rel=1e-5)
    for c in range(N_CASES):
        R_est, t_est = _estimate(c, *truth[c], obj.pts, d)
        assert rows[c]["proj"] == pytest.approx(_proj_reference(R_est, t_est, *truth[c], obj.pts), rel=1e-5), c
        assert rows[c]["proj_ok"] is bool(rows[c]["proj"] < 5.0)
    assert rows[0]["proj_ok"] and rows[4]["proj_ok"] and not rows[5]["proj_ok"] and not rows[3]["proj_ok"]

    # the rates of the summary are those flags, exactly
    s = summarize(res)["pvnet"]
    n_add = sum(rows[c]["add_ok"] for c in range(N_CASES))
    n_proj = sum(rows[c]["proj_ok"] for c in range(N_CASES))
    assert s["add_s"] == pytest.approx(100.0 * n_add / N_CASES, abs=1e-12)
    assert s["proj"] == pytest.approx(100.0 * n_proj / N_CASES, abs=1e-12)
    # hand-set: the flags of this seed (object 1: d = 100.7 mm; object 2: d = 89.1 mm)
    add_ok, proj_ok = {False: ([1, 1, 0, 0, 1, 0], [1, 0, 0, 0, 1, 0]),
                       True: ([1, 1, 0, 1, 1, 0], [1, 1, 0, 0, 1, 0])}[symmetric]
    assert [int(rows[c]["add_ok"]) for c in range(N_CASES)] == add_ok
    assert [int(rows[c]["proj_ok"]) for c in range(N_CASES)] == proj_ok
    assert (s["add_s"], s["proj"]) == pytest.approx((100 * sum(add_ok) / 6, 100 * sum(proj_ok) / 6), abs=1e-12)


def test_score_pose_threshold_is_a_tenth_of_the_diameter():
    """score_pose alone: ADD just below / at / above 0.1 d, on a point set with a known diameter."""
    pts = np.array([[-50.0, 0, 0], [50.0, 0, 0], [0, -20.0, 0], [0, 20.0, 0], [0, 0, -10.0], [0, 0, 10.0]])
    obj = evaluate_mod.ObjectModel(obj_id=1, pts=pts, kpts_3d=pts, diameter=100.0, symmetric=False)
    R, t = np.eye(3), np.array([0.0, 0.0, 800.0])
    for dz, ok in ((9.0, True), (9.999, True), (10.0, False), (11.0, False)):
        s = evaluate_mod.score_pose(R, t + [0.0, 0.0, dz], R, t, LINEMOD_K, obj)
        assert s["add"] == pytest.approx(dz, rel=1e-12) and s["add_ok"] is ok, (dz, s)
    s = evaluate_mod.score_pose(None, None, R, t, LINEMOD_K, obj)
    assert s == {"add": None, "proj": None, "add_ok": False, "proj_ok": False}


# ------------------------------------------------------------------------------------------ summaries


def _row(add_ok, proj_ok, sd=0.5, reason=None):
    return {"index": 0, "reason": reason, "add": None if reason else 1.0, "proj": None if reason else 1.0,
            "add_ok": add_ok, "proj_ok": proj_ok, "sd": sd, "R": None, "t": None}


def _result(obj_id, symmetric, pv, inn):
    return {"obj_id": obj_id, "images": len(pv), "symmetric": symmetric, "diameter": 100.0,
            "pvnet": [_row(*r) for r in pv], "innov": None if inn is None else [_row(*r) for r in inn],
            "curve": None}


def _hand_results():
    """Two objects with hand-set flags: PVNet and PVNet + Innovation differ everywhere."""
    a = _result(1, False,
                pv=[(True, False, 0.4), (False, False, 0.6), (False, True, 0.8), (False, False, 1.0, "pnp: x")],
                inn=[(True, True, 0.2), (True, False, 0.3), (False, True, 0.4), (False, False, 0.5, "pnp: x")])
    b = _result(2, True,
                pv=[(True, True, 0.9), (True, False, float("nan")), (False, False, 0.3, "empty mask"),
                    (False, False, 0.3, "empty mask"), (False, False, 0.6)],
                inn=[(True, True, 0.45), (True, True, float("nan")), (False, False, 0.15, "empty mask"),
                     (False, False, 0.15, "empty mask"), (True, False, 0.3)])
    return [a, b]


# hand-computed from _hand_results (percent correct; SD is the mean over finite values)
EXPECTED = {
    1: {"pvnet": {"add_s": 25.0, "proj": 25.0, "sd": 0.7}, "innov": {"add_s": 50.0, "proj": 50.0, "sd": 0.35},
        "improvement": {"add_s": 25.0, "proj": 25.0}},
    2: {"pvnet": {"add_s": 40.0, "proj": 20.0, "sd": 0.525}, "innov": {"add_s": 60.0, "proj": 40.0, "sd": 0.2625},
        "improvement": {"add_s": 20.0, "proj": 20.0}},
}
AVERAGE = {"add_s": (32.5, 55.0, 22.5), "proj": (22.5, 45.0, 22.5)}      # PVNet, + Innovation, improvement


def test_summarize_hand_made_results():
    for res in _hand_results():
        s = summarize(res)
        exp = EXPECTED[res["obj_id"]]
        for name in ("pvnet", "innov"):
            for key, v in exp[name].items():
                assert s[name][key] == pytest.approx(v, abs=1e-12), (res["obj_id"], name, key)
        for key, v in exp["improvement"].items():
            assert s["improvement"][key] == pytest.approx(v, abs=1e-12), (res["obj_id"], key)
        assert s["images"] == res["images"] and s["symmetric"] is res["symmetric"]
    s1, s2 = (summarize(r) for r in _hand_results())
    assert s1["pvnet"]["failures"] == {"pnp": 1} and s2["pvnet"]["failures"] == {"empty mask": 2}
    alone = summarize({**_hand_results()[0], "innov": None})
    assert "innov" not in alone and "improvement" not in alone and alone["pvnet"]["add_s"] == 25.0


def _parse_tables(md: str) -> dict:
    """{section title: {row label: [numbers or None per column]}} of the Markdown tables."""
    tables, title = {}, None
    for line in md.splitlines():
        if line.startswith("### "):
            title = line[4:]
            tables[title] = {}
        elif title and line.startswith("|") and not line.startswith("|---") and not line.startswith("| Object"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            vals = []
            for c in cells[1:]:
                try:
                    vals.append(None if c == "-" else float(c.rstrip("%")))
                except ValueError:
                    vals.append(c)                        # a text cell (another table's second label)
            tables[title][cells[0]] = vals
    return tables


def test_report_numbers_agree_with_results_json(tmp_path):
    rep = write_report(_hand_results(), tmp_path, {"note": "hand-made"}, names={1: "box", 2: "can"})
    md = (tmp_path / "report.md").read_text()
    js = json.loads((tmp_path / "results.json").read_text())
    objs = {o["obj_id"]: o for o in js["objects"]}
    assert rep["summaries"][0]["obj_id"] == 1 and set(objs) == {1, 2}
    tables = _parse_tables(md)
    add_t = next(v for k, v in tables.items() if k.startswith("ADD(-S)"))
    proj_t = next(v for k, v in tables.items() if k.startswith("2D projection"))
    sd_t = next(v for k, v in tables.items() if k.startswith("State Distance"))
    assert set(add_t) == set(proj_t) == {"box", "can*", "**Average**"}       # the symmetric object is starred
    for metric, table in (("add_s", add_t), ("proj", proj_t)):
        for oid, label in ((1, "box"), (2, "can*")):
            pv, inn, imp = table[label]
            # number by number: the report shows what results.json holds (to the report's 2 decimals) ...
            assert pv == pytest.approx(objs[oid]["pvnet"][metric], abs=0.005)
            assert inn == pytest.approx(objs[oid]["innov"][metric], abs=0.005)
            assert imp == pytest.approx(objs[oid]["improvement"][metric], abs=0.005)
            # ... and both hold the hand-computed values
            assert (pv, inn, imp) == pytest.approx((EXPECTED[oid]["pvnet"][metric], EXPECTED[oid]["innov"][metric],
                                                    EXPECTED[oid]["improvement"][metric]), abs=0.005)
            assert objs[oid]["improvement"][metric] == pytest.approx(EXPECTED[oid]["improvement"][metric], abs=1e-9)
        assert table["**Average**"] == pytest.approx(list(AVERAGE[metric]), abs=0.005)
    for oid, label in ((1, "box"), (2, "can")):
        a, b = EXPECTED[oid]["pvnet"]["sd"], EXPECTED[oid]["innov"]["sd"]
        assert sd_t[label] == pytest.approx([a, b, -50.0], abs=0.05)                  # change in percent
        assert (objs[oid]["pvnet"]["sd"], objs[oid]["innov"]["sd"]) == pytest.approx((a, b), abs=1e-12)
    per = js["per_image"]["1"]
    assert [r["add_ok"] for r in per["innov"]] == [True, True, False, False]
    assert [r["add_ok"] for r in per["pvnet"]] == [True, False, False, False]


def test_report_without_innovation_has_one_column():
    md = markdown_tables([summarize({**r, "innov": None}) for r in _hand_results()], names={1: "box", 2: "can"})
    add_t = next(v for k, v in _parse_tables(md).items() if k.startswith("ADD(-S)"))
    assert add_t == {"box": [25.0], "can*": [40.0], "**Average**": [32.5]}
    assert "PVNet + Innovation" not in md and not re.search(r"State Distance", md)
