"""Prediction on new images: the same poses as the evaluation for the same models and images; `innovcnn
predict` writes JSON lines, a BOP19 CSV and overlays at the image's resolution; bad K is one line."""
import dataclasses
import json

import cv2
import numpy as np
import pytest
import yaml
from bop_fixture import LINEMOD_K, write_tiny_bop

from innovcnn.bop_results import read_bop19_csv
from innovcnn.cli import main as innovcnn_main
from innovcnn.config import EvaluateConfig, InnovTrainConfig, PVNetTrainConfig
from innovcnn.data import PoseDataset
from innovcnn.evaluate import evaluate_object
from innovcnn.predict import Predictor, parse_K
from innovcnn.train import train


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
        if e["R"] is not None:
            np.testing.assert_allclose(e["R"], r["R"], atol=1e-6)
            np.testing.assert_allclose(e["t"], r["t"], atol=1e-4)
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
