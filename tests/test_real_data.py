"""Real BOP data in: training sources mixed by weight (a generated split beside a downloaded-like BOP split),
keypoints made by FPS when no dataset has any, evaluation on a real test split with a targets file and the
visibility filter, LINEMOD image lists, and one-line errors for bad sources and targets."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml
from bop_fixture import write_downloaded_bop, write_tiny_bop

from datagen.bop.format import load_json
from datagen.config.pipeline import ConfigError, load_pipeline
from innovcnn.cli import main as innovcnn_main
from innovcnn.config import PVNetTrainConfig, load_sections, parse_train_sources
from innovcnn.data.dataset import PoseDataset
from innovcnn.data.selection import SelectionError, read_image_list, target_indices
from innovcnn.data.sources import MixedDataset, training_sources
from innovcnn.nets.checkpoints import load_checkpoint
from innovcnn.train.loader import epoch_batches
from innovcnn.train.loop import train

SEED = 5


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """A generated dataset (keypoints.json, scene_kpts.json, JPEG) and a downloaded-like BOP dataset of the
    same two objects."""
    base = tmp_path_factory.mktemp("real")
    gen = write_tiny_bop(base / "gen", n_images=6, obj_ids=(1, 2), split="train_render", seed=SEED)
    real = write_downloaded_bop(base / "lm", seed=SEED)
    return {"gen": gen, **real}


def _tc(**kw):
    tc = PVNetTrainConfig(max_steps=2, batch_size=4, height=64, width=80, num_workers=0, val_every=0,
                          net_width=0.25, **kw)
    tc.augment = dataclasses.replace(tc.augment, enable=False)
    return tc


def test_real_split_projects_keypoints_with_each_images_own_camera(datasets):
    """No scene_kpts.json: the 2D keypoints are projections with each image's K (the two test scenes' K
    differ), and they equal the generated fixture's own cv2.projectPoints where both exist."""
    kp = {1: np.asarray(json.loads((datasets["gen"] / "keypoints.json").read_text())["1"]["fps"] +
                        [json.loads((datasets["gen"] / "keypoints.json").read_text())["1"]["center"]])}
    ds = PoseDataset(datasets["root"], splits=("test",), obj_id=1, keypoints=kp[1], out_hw=(64, 80))
    Ks = {ds.info(i)["scene_id"]: ds.info(i)["K"] for i in range(len(ds))}
    assert not np.allclose(Ks[0], Ks[1])
    for i in range(len(ds)):
        w = ds.info(i)
        pc = kp[1] @ w["R_m2c"].T + w["t_m2c"]
        uv = pc @ w["K"].T
        assert np.allclose(w["kpts_2d"], uv[:, :2] / uv[:, 2:], atol=1e-9)
    assert ds.info(0)["rgb"].endswith(".png")
    # two instances of object 1 per image
    per_image = {}
    for i in range(len(ds)):
        w = ds.info(i)
        per_image.setdefault((w["scene_id"], w["im_id"]), []).append(w["inst"])
    assert all(v == [0, 2] for v in per_image.values()) and len(per_image) == 8


def test_mixed_sources_train_and_keypoints_come_from_the_generated_data(datasets, tmp_path):
    srcs = [{"root": None, "split": "train_render", "weight": 1.0},
            {"root": str(datasets["root"]), "split": "train", "weight": 3.0}]
    tc = _tc(train_sources=srcs)
    runs = tmp_path / "runs"
    summary = train("pvnet", datasets["gen"], runs, 1, tc, progress=False)
    assert summary["steps"] == 2
    rdir = runs / "pvnet" / "obj_000001"
    gen_kp = json.loads((datasets["gen"] / "keypoints.json").read_text())["1"]
    run_kp = json.loads((rdir / "keypoints.json").read_text())["1"]
    assert np.allclose(run_kp["fps"], gen_kp["fps"], atol=0) and np.allclose(run_kp["center"], gen_kp["center"])
    assert not (datasets["root"] / "keypoints.json").exists()          # nothing written into the user's data
    rec = yaml.safe_load((rdir / "config.yaml").read_text())
    assert [(s["split"], s["weight"], s["samples"]) for s in rec["sources"]["sources"]] == \
        [("train_render", 1.0, 6), ("train", 3.0, 8)]
    ck = load_checkpoint(rdir / "checkpoint.pt", "pvnet")
    assert np.allclose(ck["meta"]["kpts_3d"], gen_kp["fps"] + [gen_kp["center"]])


def test_sampling_follows_the_weights(datasets, tmp_path):
    tc = _tc(train_sources=[{"root": None, "split": "train_render", "weight": 1.0},
                            {"root": str(datasets["root"]), "split": "train", "weight": 3.0}])
    ds, note = training_sources(datasets["gen"], 1, tc, tmp_path, write=False)
    assert isinstance(ds, MixedDataset) and len(ds) == 14
    assert ds.probabilities[:6].sum() == pytest.approx(0.25) and ds.probabilities[6:].sum() == pytest.approx(0.75)
    drawn = np.concatenate([np.concatenate(epoch_batches(len(ds), 7, 0, e, 0, 1, ds.probabilities))
                            for e in range(400)])
    assert np.mean(drawn >= 6) == pytest.approx(0.75, abs=0.02)
    # a sample of the second source is that source's sample, with the shared keypoints projected
    s = ds[(0, 6)]
    assert s["img"].shape == (3, 64, 80) and torch.equal(s["kpts_3d"], ds.parts[1][(0, 0)]["kpts_3d"])
    assert ds.info(6)["source"].endswith("/train") and ds.info(6)["rgb"].endswith(".png")


def test_a_source_image_list_selects_the_real_training_images(datasets, tmp_path):
    """LINEMOD's real training images are a listed subset of a split: ``image_lists`` per object."""
    lst = tmp_path / "train.txt"
    lst.write_text("000000\n000002\n")
    raw = [{"root": str(datasets["root"]), "split": "train", "image_lists": {1: str(lst)}}]
    tc = _tc(train_sources=parse_train_sources(raw, tmp_path, "p.yaml", "pvnet.train_sources"))
    ds, note = training_sources(datasets["gen"], 1, tc, tmp_path, write=False)
    assert sorted(ds.info(i)["im_id"] for i in range(len(ds))) == [0, 0, 2, 2]      # two instances an image
    ds2, _ = training_sources(datasets["gen"], 2, tc, tmp_path, write=False)         # no list: every image
    assert len(ds2) == 4


def test_keypoints_by_fps_when_no_dataset_has_any(datasets, tmp_path):
    """Only the downloaded-like source: keypoints.json is made from its model as `datagen keypoints` makes it,
    written next to the run."""
    tc = _tc(train_sources=[{"root": str(datasets["root"]), "split": "train", "weight": 1.0}])
    empty = tmp_path / "nothing_generated"
    train("pvnet", empty, tmp_path / "runs", 1, tc, progress=False, fps=(4, True))
    run_kp = json.loads((tmp_path / "runs" / "pvnet" / "obj_000001" / "keypoints.json").read_text())["1"]
    ply = datasets["root"] / "models_eval" / "obj_000001.ply"
    ref = subprocess.run([sys.executable, "-m", "datagen.cli", "-q", "keypoints", str(ply), "--num-fps", "4",
                          "--units", "mm", "--json"], capture_output=True, text=True, check=True)
    want = json.loads(ref.stdout)
    assert np.allclose(run_kp["fps"], want["fps"], atol=1e-12) and np.allclose(run_kp["center"], want["center"])
    assert not (datasets["root"] / "keypoints.json").exists()


def _pipeline(tmp_path, datasets, evaluate: dict) -> str:
    p = tmp_path / "real.yaml"
    p.write_text(yaml.safe_dump({"output": str(datasets["gen"]), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "evaluate": {"t_max": 1, "overlays": 0, "batch_size": 4, **evaluate}}))
    return str(p)


def _expected(root, targets, obj_id, min_visib):
    """(scene, im, inst) of ``obj_id`` in the targeted images with visib_fract >= min_visib, from the raw JSON."""
    want = []
    for s, im, o in targets:
        if o != obj_id:
            continue
        sdir = root / "test" / f"{s:06d}"
        gt, info = load_json(sdir / "scene_gt.json"), load_json(sdir / "scene_gt_info.json")
        for j, (g, inf) in enumerate(zip(gt[str(im)], info[str(im)])):
            if g["obj_id"] == obj_id and inf["visib_fract"] >= min_visib:
                want.append((s, im, j))
    return sorted(want)


def test_evaluation_on_a_real_split_scores_exactly_the_targeted_visible_instances(datasets, tmp_path, capsys):
    runs = tmp_path / "runs"
    train("pvnet", datasets["gen"], runs, 1, _tc(splits=["train_render"]), progress=False)
    pipe = _pipeline(tmp_path, datasets, {"data": {"root": str(datasets["root"]), "split": "test"},
                                          "test_targets": str(datasets["root"] / "test_targets_bop19.json")})
    assert innovcnn_main(["-q", "evaluate", pipe, "--runs", str(runs), "--no-innov",
                          "--bop-results", str(tmp_path / "bop")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [f.rsplit("/", 1)[1] for f in out["bop_results"]] == ["pvnet_lm-test.csv"]
    res = json.loads((runs / "report" / "results.json").read_text())
    rows = res["per_image"]["1"]["pvnet"]
    # the filter reads visib_fract (default 0.1 on a real set): the 0.05 instance is out, its twin is in
    want = _expected(datasets["root"], datasets["targets"], 1, 0.1)
    assert datasets["low"] not in want and (0, 1, 2) in want
    ds = PoseDataset(datasets["root"], splits=("test",), obj_id=1, min_visib_fract=0.1,
                     keypoints=np.zeros((9, 3)))
    got = sorted((ds.info(i)["scene_id"], ds.info(i)["im_id"], ds.info(i)["inst"])
                 for i in target_indices(ds, 1, str(datasets["root"] / "test_targets_bop19.json")))
    assert got == want
    assert sorted((r["scene_id"], r["im_id"]) for r in rows) == sorted((s, i) for s, i, _ in want)
    sc = res["settings"]["scored"]
    assert sc["root"] == str(datasets["root"]) and sc["split"] == "test" and sc["min_visib_fract"] == 0.1
    assert not sc["generated"] and sc["instances"] == {"1": len(want)}
    assert "Scored: split `test` of" in (runs / "report" / "report.md").read_text()
    # the same from the command line, on a pipeline that names no test data
    plain = _pipeline(tmp_path, datasets, {})
    assert innovcnn_main(["-q", "evaluate", plain, "--runs", str(runs), "--no-innov", "--out", str(tmp_path / "r2"),
                          "--test-data", str(datasets["root"]), "--targets",
                          str(datasets["root"] / "test_targets_bop19.json"), "--objects", "1"]) == 0
    capsys.readouterr()
    res2 = json.loads((tmp_path / "r2" / "results.json").read_text())
    assert [(r["scene_id"], r["im_id"], r["R"]) for r in res2["per_image"]["1"]["pvnet"]] == \
        [(r["scene_id"], r["im_id"], r["R"]) for r in rows]


def test_min_visib_fract_and_image_lists(datasets, tmp_path):
    ds = PoseDataset(datasets["root"], splits=("test",), obj_id=1, min_visib_fract=0.0, keypoints=np.zeros((9, 3)))
    assert len(ds) == 16                                   # 8 images x 2 instances, the 0.05 one included
    lst = tmp_path / "test.txt"
    lst.write_text("# LINEMOD split\n000001\nrgb/000003.png\n\n")
    assert read_image_list(lst) == {1, 3}
    got = sorted((ds.info(i)["scene_id"], ds.info(i)["im_id"]) for i in target_indices(ds, 1, None, str(lst)))
    assert got == sorted([(s, i) for s in (0, 1) for i in (1, 3)] * 2)
    bad = tmp_path / "bad.txt"
    bad.write_text("000001\nseven\n")
    with pytest.raises(SelectionError, match=r"bad.txt:2: 'seven' is not an image id"):
        read_image_list(bad)
    missing = tmp_path / "missing.txt"
    missing.write_text("17\n")
    with pytest.raises(SelectionError, match=r"missing.txt: names image 17, which the split 'test'"):
        target_indices(ds, 1, None, str(missing))


def _one_line_error(capsys, argv) -> str:
    rc = innovcnn_main(argv)
    err = capsys.readouterr().err.strip()
    assert rc != 0 and len(err.splitlines()) == 1, err
    return err


def test_bad_sources_and_targets_are_one_line(datasets, tmp_path, capsys):
    not_bop = tmp_path / "photos"
    not_bop.mkdir()
    (not_bop / "train").mkdir()

    def pipe(sources=None, evaluate=None, name="p.yaml"):
        p = tmp_path / name
        p.write_text(yaml.safe_dump({"output": str(datasets["gen"]), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                     "pvnet": {"max_steps": 1, "batch_size": 2, "height": 64, "width": 80,
                                               "net_width": 0.25, "num_workers": 0, "val_every": 0,
                                               **({"train_sources": sources} if sources else {})},
                                     "evaluate": {"t_max": 1, "overlays": 0, **(evaluate or {})}}))
        return str(p)

    err = _one_line_error(capsys, ["-q", "train", pipe([{"root": str(not_bop), "split": "train"}]),
                                   "--model", "pvnet", "--out", str(tmp_path / "r1")])
    assert "train_sources[0]" in err and "not a BOP dataset" in err and str(not_bop) in err
    err = _one_line_error(capsys, ["-q", "train", pipe([{"root": str(datasets["root"]), "split": "train_pbr"}]),
                                   "--model", "pvnet", "--out", str(tmp_path / "r2")])
    assert "no split 'train_pbr'" in err and str(datasets["root"]) in err
    err = _one_line_error(capsys, ["-q", "train", pipe([{"split": "train_render", "weight": 0}]),
                                   "--model", "pvnet", "--out", str(tmp_path / "r3")])
    assert "pvnet.train_sources[0].weight" in err
    # an object the source does not show
    lonely = write_tiny_bop(tmp_path / "lonely", n_images=2, obj_ids=(2,), split="train", seed=SEED)
    err = _one_line_error(capsys, ["-q", "train", pipe([{"split": "train_render"}, {"root": str(lonely),
                                                                                    "split": "train"}]),
                                   "--model", "pvnet", "--out", str(tmp_path / "r4")])
    assert "train_sources[1]" in err and "object 1 not in train" in err

    runs = tmp_path / "runs"
    train("pvnet", datasets["gen"], runs, 1, _tc(splits=["train_render"]), progress=False)
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([{"scene_id": 0, "im_id": 42, "obj_id": 1, "inst_count": 1}]))
    err = _one_line_error(capsys, ["-q", "evaluate", pipe(evaluate={
        "data": {"root": str(datasets["root"]), "split": "test"}, "test_targets": str(targets)}),
        "--runs", str(runs), "--no-innov"])
    assert "targets.json: names image 42 of scene 0" in err
    # an object id the models do not have
    three = tmp_path / "three.yaml"
    three.write_text(yaml.safe_dump({"output": str(datasets["gen"]), "objects": [{"id": 3, "mesh": "u.ply"}],
                                     "evaluate": {"data": {"root": str(datasets["root"])}}}))
    (runs / "pvnet" / "obj_000003").mkdir(parents=True)
    (runs / "pvnet" / "obj_000003" / "checkpoint.pt").write_bytes(
        (runs / "pvnet" / "obj_000001" / "checkpoint.pt").read_bytes())
    err = _one_line_error(capsys, ["-q", "evaluate", str(three), "--runs", str(runs), "--no-innov"])
    assert "models_info.json: no object 3" in err
    # evaluate.data that is not a mapping
    with pytest.raises(ConfigError, match="'evaluate.data' must be a mapping"):
        load_sections(load_pipeline(pipe(evaluate={"data": "lm"}, name="q.yaml")))
