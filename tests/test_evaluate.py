"""Evaluation: no ground truth reaches inference; reports are written in the paper's layout."""
import dataclasses
import json

import pytest
import torch
from bop_fixture import write_tiny_bop

from innovcnn.config import EvaluateConfig, InnovTrainConfig, PVNetTrainConfig
from innovcnn.eval.evaluate import evaluate_models, evaluate_object, scored_samples
from innovcnn.eval.report import write_report
from innovcnn.infer.inference import load_models
from innovcnn.train.loop import train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("ev")
    data = root / "data"
    write_tiny_bop(data, n_images=16, split="train_render", seed=4)
    write_tiny_bop(data, n_images=6, split="test", seed=4)
    common = dict(epochs=50, batch_size=8, lr=3e-3, height=64, width=80, splits=["train_render"], num_workers=0,
                  val_every=0, net_width=0.25)
    pv = PVNetTrainConfig(max_steps=1, **common)     # near its random start: masks are non-empty noise
    pv.augment = dataclasses.replace(pv.augment, enable=False)
    inn = InnovTrainConfig(max_steps=2, init="pvnet", **common)
    inn.augment = pv.augment
    train("pvnet", data, root / "runs", 1, pv, progress=False)
    ck = root / "runs" / "pvnet" / "obj_000001" / "checkpoint.pt"
    train("innov", data, root / "runs", 1, inn, pvnet_ckpt=ck, progress=False)
    return data, ck, root / "runs" / "innov" / "obj_000001" / "checkpoint.pt"


def _rows(res):
    keep = ("index", "reason", "add", "proj", "add_ok", "proj_ok", "sd")
    return json.dumps({k: [{kk: r[kk] for kk in keep} for r in res[k]] for k in ("pvnet", "innov")})


def test_shuffled_true_masks_change_nothing(trained):
    data, pv, inn = trained
    ev = EvaluateConfig(alpha=0.05, t_max=4, record_every=2, batch_size=3, overlays=0)
    a = evaluate_object(data, 1, pv, ev, innov_ckpt=inn, progress=False)
    gen = torch.Generator().manual_seed(0)

    class ShuffledMasks:
        """The scored samples with their true masks shuffled: inference never reads them."""

        def __init__(self, ds):
            self.ds = ds

        def __getitem__(self, i):
            s = self.ds[i]
            m = s["mask"]
            s["mask"] = m[torch.randperm(m.shape[0], generator=gen)][:, torch.randperm(m.shape[1], generator=gen)]
            return s

        def info(self, i):
            return self.ds.info(i)
    models = load_models(pv, ev, inn)
    ds, order, obj = scored_samples(data, 1, models, ev)
    b = evaluate_models(models, ShuffledMasks(ds), order, obj, ev, progress=False)
    assert _rows(a) == _rows(b)
    assert sum(r["reason"] != "empty mask" for r in a["pvnet"]) >= 1      # the comparison is not vacuous
    assert sum(r["add"] is not None for r in a["innov"]) >= 1
    assert a["curve"]["t"] == [0, 1, 2, 4] and len(a["curve"]["sd"]) == 4     # every 2, plus the overlay times


def test_failures_are_scored_with_a_reason(trained):
    data, pv, inn = trained
    ev = EvaluateConfig(alpha=0.05, t_max=2, batch_size=6, overlays=0)
    res = evaluate_object(data, 1, pv, ev, progress=False)
    assert res["innov"] is None and len(res["pvnet"]) == 6
    for r in res["pvnet"]:
        assert (r["reason"] is None) == (r["add"] is not None)
        if r["reason"]:
            assert not r["add_ok"] and not r["proj_ok"]


def test_report_files(trained, tmp_path):
    data, pv, inn = trained
    ev = EvaluateConfig(alpha=0.05, t_max=3, batch_size=6, overlays=2)
    res = evaluate_object(data, 1, pv, ev, innov_ckpt=inn, overlay_dir=tmp_path / "ov", progress=False)
    rep = write_report([res], tmp_path, {"note": "test"}, names={1: "box"})
    md = (tmp_path / "report.md").read_text()
    assert "| box | " in md and "PVNet + Innovation" in md and "**Average**" in md and "2D projection" in md
    assert "State Distance" in md
    js = json.loads((tmp_path / "results.json").read_text())
    s = js["objects"][0]
    assert s["improvement"]["add_s"] == pytest.approx(s["innov"]["add_s"] - s["pvnet"]["add_s"])
    assert len(list((tmp_path / "ov").glob("*.png"))) == 2
    assert (tmp_path / "curves.png").is_file()
    assert rep["summaries"][0]["images"] == 6


def test_bop_test_targets_restrict_the_images(trained, tmp_path):
    data, pv, inn = trained
    targets = tmp_path / "test_targets_bop19.json"
    targets.write_text(json.dumps([{"scene_id": 0, "im_id": 1, "obj_id": 1, "inst_count": 1},
                                   {"scene_id": 0, "im_id": 4, "obj_id": 1, "inst_count": 1},
                                   {"scene_id": 0, "im_id": 5, "obj_id": 2, "inst_count": 1}]))
    ev = EvaluateConfig(t_max=1, batch_size=4, overlays=0, test_targets=str(targets))
    res = evaluate_object(data, 1, pv, ev, progress=False)
    assert res["images"] == 2 and [r["index"] for r in res["pvnet"]] == [1, 4]


def test_pvnet_scores_do_not_depend_on_the_refinement(trained):
    """PVNet's column is the same whether the Innovation CNN is evaluated after it or not, and however long."""
    data, pv, inn = trained
    ev = EvaluateConfig(alpha=0.05, t_max=3, batch_size=3, overlays=0)
    alone = evaluate_object(data, 1, pv, ev, progress=False)
    both = evaluate_object(data, 1, pv, ev, innov_ckpt=inn, progress=False)
    longer = evaluate_object(data, 1, pv, dataclasses.replace(ev, t_max=6), innov_ckpt=inn, progress=False)
    keep = ("index", "reason", "add", "proj", "sd")
    rows = [json.dumps([{k: r[k] for k in keep} for r in res["pvnet"]]) for res in (alone, both, longer)]
    assert rows[0] == rows[1] == rows[2]                                  # (as text: NaN State Distances)
    assert len(alone["pvnet"]) == 6 and sum(r["add"] is not None for r in alone["pvnet"]) >= 1
