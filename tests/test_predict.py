"""Prediction on new images: the same poses as the evaluation for the same models and images; `innovcnn
predict` writes JSON lines, a BOP19 CSV and overlays at the image's resolution, as one set that replaces an
earlier run's (a bad image skipped with a warning or, with --strict, stopping the run; a full disk leaving the
earlier files); bad K is one line naming the value at fault; a principal point outside the image warns."""
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from bop_fixture import LINEMOD_K, write_tiny_bop

from innovcnn.cli import main as innovcnn_main
from innovcnn.config import EvaluateConfig, InnovTrainConfig, PVNetTrainConfig
from innovcnn.data.dataset import PoseDataset
from innovcnn.eval.bop_results import read_bop19_csv
from innovcnn.eval.evaluate import evaluate_object
from innovcnn.predict import Predictor, parse_K
from innovcnn.train.loop import train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pred")
    data, runs = root / "data", root / "runs"
    write_tiny_bop(data, n_images=16, split="train_render", seed=4)
    write_tiny_bop(data, n_images=8, split="test", seed=4)
    common = dict(batch_size=8, lr=3e-3, height=64, width=80, splits=["train_render"], num_workers=0,
                  val_every=0, net_width=0.25)
    pv = PVNetTrainConfig(max_steps=1, **common)     # near its random start: noisy masks, some poses
    pv.augment = dataclasses.replace(pv.augment, enable=False)
    inn = InnovTrainConfig(max_steps=2, **common)
    inn.augment = pv.augment
    train("pvnet", data, runs, 1, pv, progress=False)
    train("innov", data, runs, 1, inn, pvnet_ckpt=runs / "pvnet" / "obj_000001" / "checkpoint.pt", progress=False)
    return data, runs


@pytest.mark.parametrize("refine", [False, True])
def test_predict_gives_the_evaluation_poses(trained, refine):
    data, runs = trained
    ev = EvaluateConfig(alpha=1e-4, t_max=2, batch_size=1, overlays=0)      # small steps: poses stay found
    res = evaluate_object(data, 1, runs / "pvnet" / "obj_000001" / "checkpoint.pt", ev, progress=False,
                          innov_ckpt=(runs / "innov" / "obj_000001" / "checkpoint.pt") if refine else None)
    rows = res["innov" if refine else "pvnet"]
    pred = Predictor(data, runs, [1], ev, refine=refine)
    ds = PoseDataset(data, splits=("test",), obj_id=1, out_hw=(64, 80), augment=None)
    compared = 0
    for i, r in enumerate(rows):
        info = ds.info(i)
        _, (e,) = pred.predict_file(info["rgb"], info["K"], seed_index=i)
        assert e["reason"] == r["reason"], i                # the same failure, e.g. "pnp: ... 7 keypoints"
        assert e["refined"] == refine
        if e["R"] is not None:            # one inference chain, the same cameras: the same bits
            assert np.array_equal(e["R"], r["R"]) and np.array_equal(e["t"], r["t"]), i
        if e["reason"] is None or e["reason"].startswith("pnp"):
            compared += 1                                   # voting ran on a field and placed keypoints
    assert compared >= 1                                  # not vacuous


@pytest.mark.parametrize("refine", [False, True])
def test_an_image_of_another_size_gives_the_same_pose(trained, refine):
    """The same scene at twice the training images' size (every pixel repeated 2 x 2, K scaled to match:
    u' = 2u + 0.5) gives the voted keypoints of the original mapped by that scaling (1e-3 px) and, where PnP
    finds one, its pose within 1e-4 rad and 1e-3 mm."""
    data, runs = trained
    ev = EvaluateConfig(alpha=1e-4, t_max=2, batch_size=1, overlays=0)
    pred = Predictor(data, runs, [1], ev, refine=refine)
    S = np.array([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]])
    voted = posed = 0
    for im in range(8):
        src = cv2.cvtColor(cv2.imread(str(data / "test" / "000000" / "rgb" / f"{im:06d}.jpg")), cv2.COLOR_BGR2RGB)
        big = cv2.resize(src, (2 * src.shape[1], 2 * src.shape[0]), interpolation=cv2.INTER_NEAREST)
        (a,) = pred(src, LINEMOD_K, seed_index=im)
        (b,) = pred(big, S @ LINEMOD_K, seed_index=im)
        assert a["reason"] == b["reason"] and a["inliers"] == b["inliers"]
        ka = np.asarray(a["kpts_2d"])
        if np.isfinite(ka).any():                 # voting ran: its keypoints, in each image's own pixels
            assert np.allclose(ka @ S[:2, :2].T + S[:2, 2], b["kpts_2d"], atol=1e-3, equal_nan=True)
            voted += 1
        if a["R"] is not None:
            dR = cv2.Rodrigues(np.asarray(a["R"]).T @ np.asarray(b["R"]))[0]
            assert np.linalg.norm(dR) < 1e-4 and np.abs(np.subtract(a["t"], b["t"])).max() < 1e-3
            posed += 1
    # the near-random model votes on some images and finds few poses; the comparison is not vacuous
    assert voted >= 1, (voted, posed)


def test_predict_cli(trained, tmp_path, capsys):
    data, runs = trained
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "evaluate": {"t_max": 2, "alpha": 0.05}}))
    img_dir = tmp_path / "imgs"
    img_dir.mkdir()
    src = cv2.imread(str(data / "test" / "000000" / "rgb" / "000000.jpg"))
    cv2.imwrite(str(img_dir / "a.png"), src)
    cv2.imwrite(str(img_dir / "b.png"), cv2.resize(src, (320, 240), interpolation=cv2.INTER_AREA))
    k = LINEMOD_K
    assert innovcnn_main(["-q", "predict", str(p), str(img_dir), "--runs", str(runs), "--out", str(tmp_path / "o"),
                          "--K", f"{k[0, 0]},{k[1, 1]},{k[0, 2]},{k[1, 2]}"]) == 0
    recs = [json.loads(x) for x in (tmp_path / "o" / "predictions.jsonl").read_text().splitlines()]
    assert [(r["im_id"], r["obj_id"], r["refined"]) for r in recs] == [(0, 1, True), (1, 1, True)]
    for r in recs:
        assert set(r) >= {"R", "t", "score", "inliers", "seconds"} and r["seconds"] > 0
    csv_rows = read_bop19_csv(tmp_path / "o" / "predictions_bop19.csv")
    assert len(csv_rows) == sum(r["R"] is not None for r in recs)
    ov = sorted((tmp_path / "o" / "overlays").glob("*.png"))
    assert [cv2.imread(str(f)).shape[:2] for f in ov] == [(480, 640), (240, 320)]     # each image's own size
    assert innovcnn_main(["-q", "predict", str(p), str(img_dir), "--runs", str(runs), "--out",
                          str(tmp_path / "o2"), "--K", "1,2,3"]) != 0
    assert "--K" in capsys.readouterr().err


def test_parse_K(tmp_path):
    assert parse_K("500,510,320,240").tolist() == [[500, 0, 320], [0, 510, 240], [0, 0, 1]]
    f = tmp_path / "camera.json"
    f.write_text(json.dumps({"fx": 1.0, "fy": 2.0, "cx": 3.0, "cy": 4.0, "width": 8, "height": 6}))
    assert parse_K(str(f))[1, 2] == 4.0
    f.write_text(json.dumps({"cam_K": [5, 0, 1, 0, 5, 2, 0, 0, 1]}))
    assert parse_K(str(f))[0, 0] == 5.0
    with pytest.raises(ValueError, match="positive"):
        parse_K("0,1,2,3")


def _predict_setup(trained, tmp_path):
    """A pipeline file, the --K flag of the test images and a writer of PNG image folders."""
    data, runs = trained
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "evaluate": {"t_max": 1, "alpha": 0.05}}))
    k = LINEMOD_K
    src = cv2.imread(str(data / "test" / "000000" / "rgb" / "000000.jpg"))
    small = cv2.resize(src, (160, 120), interpolation=cv2.INTER_AREA)

    def folder(name, files):
        d = tmp_path / name
        d.mkdir()
        for f in files:
            if f.startswith("bad"):
                (d / f).write_bytes(b"\x89PNG\r\n\x1a\n not really a PNG")      # undecodable
            else:
                cv2.imwrite(str(d / f), small)
        return d

    def predict(images, out, *flags):
        return innovcnn_main(["-q", "predict", str(p), str(images), "--runs", str(runs), "--out", str(out),
                              "--K", f"{k[0, 0] / 4},{k[1, 1] / 4},{k[0, 2] / 4},{k[1, 2] / 4}", *flags])
    return folder, predict


def _snapshot(out):
    """Every file under ``out`` with its bytes."""
    return {str(f.relative_to(out)): f.read_bytes() for f in sorted(out.rglob("*")) if f.is_file()}


def _consistent(out):
    """predictions.jsonl, predictions_bop19.csv and overlays/ describe the same images; returns the jsonl rows."""
    recs = [json.loads(x) for x in (out / "predictions.jsonl").read_text().splitlines()]
    csv_ids = {r["im_id"] for r in read_bop19_csv(out / "predictions_bop19.csv")}
    assert csv_ids == {r["im_id"] for r in recs if r["R"] is not None}
    overlays = {f.name for f in (out / "overlays").glob("*.png")}
    assert overlays == {f"{r['im_id']:06d}_{Path(r['image']).stem}.png" for r in recs}
    return recs


def test_predict_skips_a_bad_image_and_replaces_the_earlier_run(trained, tmp_path, caplog):
    """Item 3 of issue 23: an undecodable image among good ones into a folder of earlier predictions."""
    folder, predict = _predict_setup(trained, tmp_path)
    out = tmp_path / "out"
    assert predict(folder("first", ["a.png", "b.png", "c.png"]), out) == 0
    (out / "overlays" / "my notes.txt").write_text("mine")                  # the user's files stay
    (out / "mine.png").write_bytes(b"mine")
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert predict(folder("second", ["a.png", "bad.png", "z.png"]), out) == 0
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len([m for m in warned if "bad.png" in m]) == 1, warned
    recs = _consistent(out)
    assert [(r["im_id"], Path(r["image"]).name) for r in recs] == [(0, "a.png"), (2, "z.png")]
    assert sorted(f.name for f in (out / "overlays").iterdir()) == ["000000_a.png", "000002_z.png", "my notes.txt"]
    assert (out / "mine.png").read_bytes() == b"mine" and not list(out.glob(".*"))


def test_predict_strict_stops_at_a_bad_image_and_writes_nothing(trained, tmp_path, capsys):
    """Items 3 and 14 of issue 23: --strict stops at the first bad image (after a good one); the earlier run's
    files stay as they were, and a fresh folder gets no predictions at all."""
    folder, predict = _predict_setup(trained, tmp_path)
    out = tmp_path / "out"
    assert predict(folder("first", ["a.png", "c.png"]), out) == 0
    before = _snapshot(out)
    images = folder("second", ["a.png", "bad.png", "z.png"])
    capsys.readouterr()
    assert predict(images, out, "--strict") != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(images / "bad.png") in err[0], err
    assert _snapshot(out) == before and not list(out.glob(".*"))
    fresh = tmp_path / "fresh"
    assert predict(images, fresh, "--strict") != 0
    assert _snapshot(fresh) == {}


@pytest.mark.parametrize("victim", ["predictions.jsonl*", "predictions_bop19.csv*", "0*.png*"])
def test_predict_on_a_full_disk_keeps_the_earlier_run(trained, tmp_path, monkeypatch, capsys, victim):
    """Item 14 of issue 23: a write of predict failing (disk full) leaves the earlier predictions as they were
    and says which file could not be written, in one line."""
    from disk_full import disk_full
    folder, predict = _predict_setup(trained, tmp_path)
    out = tmp_path / "out"
    assert predict(folder("first", ["a.png", "c.png"]), out) == 0
    before = _snapshot(out)
    images = folder("second", ["b.png", "d.png"])
    state = disk_full(monkeypatch, out, victim)
    capsys.readouterr()
    assert predict(images, out) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert state["failed"], "the simulated full disk was not reached"
    assert len(err) == 1 and "No space left on device" in err[0] and str(out) in err[0], err
    assert _snapshot(out) == before and not list(out.glob(".*"))
    monkeypatch.undo()
    assert predict(images, out) == 0                                        # and the next run completes it
    assert [Path(r["image"]).name for r in _consistent(out)] == ["b.png", "d.png"]


def test_predict_with_no_readable_image_fails(trained, tmp_path, capsys):
    folder, predict = _predict_setup(trained, tmp_path)
    capsys.readouterr()
    assert predict(folder("bad", ["bad1.png", "bad2.png"]), tmp_path / "out") != 0
    assert "no image could be read" in capsys.readouterr().err


def test_a_principal_point_outside_the_image_warns_once(trained, caplog):
    """Item 9 of issue 23: a K whose principal point lies outside the image gives a warning (once per camera and
    image size), and a plausible K none."""
    data, runs = trained
    pred = Predictor(data, runs, [1], EvaluateConfig(t_max=1, overlays=0), refine=False)
    src = cv2.cvtColor(cv2.imread(str(data / "test" / "000000" / "rgb" / "000000.jpg")), cv2.COLOR_BGR2RGB)
    with caplog.at_level("WARNING"):
        pred(src, LINEMOD_K)
        assert not [r for r in caplog.records if r.levelname == "WARNING"]
        outside = LINEMOD_K.copy()
        outside[0, 2] = 700.0                                               # the image is 640 wide
        pred(src, outside)
        pred(src, outside)
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and "principal point" in warned[0] and "700" in warned[0] and "640x480" in warned[0]
    caplog.clear()
    with caplog.at_level("WARNING"):
        below = LINEMOD_K.copy()
        below[1, 2] = -3.0
        pred(src, below)
    assert any("principal point" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("spec, what", [("143,143,nan,60.5", "cx is not finite (nan)"),
                                        ("143,143,60.5,inf", "cy is not finite (inf)"),
                                        ("143,-2,60.5,60.5", "fy must be positive (got -2"),
                                        ("0,143,60.5,60.5", "fx must be positive (got 0"),
                                        ("143,143,abc,60.5", "cx is not a number ('abc')")])
def test_parse_K_names_the_faulty_value(spec, what):
    """Item 17 of issue 23: the message names the value at fault and its place."""
    with pytest.raises(ValueError) as err:
        parse_K(spec)
    assert what in str(err.value) and spec in str(err.value)
    if "cx" in what or "cy" in what:
        assert "fx" not in str(err.value) and "fy" not in str(err.value)


def test_parse_K_of_a_file_names_the_faulty_value(tmp_path):
    f = tmp_path / "K.json"
    f.write_text(json.dumps({"K": [[500, 0, 320], [0, 500, float("nan")], [0, 0, 1]]}))
    with pytest.raises(ValueError, match=r"cy is not finite \(nan\)"):
        parse_K(str(f))
