"""The zoomed second pass, end to end: with oracle networks in place of PVNet and the Innovation CNN,
`innovcnn evaluate` and `innovcnn predict` must give back the true poses (ADD(-S) and 2D projection 100%, errors
near zero), so every camera, affine and keypoint transform between the networks and PnP is the right one.

An oracle network sees, for each input image, the geometry it was made with: every network input of the
evaluation and of prediction is an image warped by ``innovcnn.data.augment.warp_image`` (the dataset's first pass,
the zoomed crop, the predictor's resize), so the test wraps that function to record, for each output image,
the source -> input affine A and which test image it came from. From the ground-truth pose (R, t) and the
source camera K of that image, the oracle computes the truth in the input image with nothing of the library:
the silhouette by the reference rasteriser (tests/raster_reference.py) with the camera ``A @ K``, the keypoints
by projecting ``keypoints.json`` with that camera, and the unit vectors from each pixel centre to them. The
oracle PVNet outputs that mask (as logits) and that field; the oracle Innovation CNN outputs ``X - X_true``
(zero at the truth, so the refinement keeps the true field).

A fault that builds the PnP camera (or the keypoints scored) from the wrong affine, e.g. the first pass's
instead of the crop's, moves the poses by far more than the bounds here.
"""
import hashlib
import json
import shutil

import numpy as np
import pytest
import torch
import trimesh
import yaml
from bop_fixture import LINEMOD_K, write_tiny_bop
from raster_reference import project, rasterize

import innovcnn.data.augment as augment_mod
import innovcnn.eval.evaluate as evaluate_mod
import innovcnn.infer.inference as inference_mod
import innovcnn.predict as predict_mod
from datagen.config.pipeline import to_dict
from innovcnn.cli import main as innovcnn_main
from innovcnn.config import InnovTrainConfig, PVNetTrainConfig, ZoomConfig
from innovcnn.data.dataset import normalize_image, read_image
from innovcnn.eval.bop_results import read_bop19_csv
from innovcnn.nets.checkpoints import save_checkpoint

HW = (64, 80)             # network input; the source images are 480 x 640
N_IMAGES = 4
NUM_KPTS = 9


def _key(arr) -> str:
    return hashlib.sha1(np.ascontiguousarray(arr, np.float32).tobytes()).hexdigest()


def _image_key(img: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()


class Truth:
    """The test images' ground truth (from the dataset's JSON files), and the inputs made from them."""

    def __init__(self, root, split="test"):
        self.mesh = trimesh.load(root / "models" / "obj_000001.ply", process=False)
        kp = json.loads((root / "keypoints.json").read_text())["1"]
        self.kpts_3d = np.concatenate([np.asarray(kp["fps"], np.float64), np.asarray(kp["center"], np.float64)[None]])
        scene = root / split / "000000"
        gt = json.loads((scene / "scene_gt.json").read_text())
        cam = json.loads((scene / "scene_camera.json").read_text())
        self.images = []
        for im in sorted(gt, key=int):
            (g,) = gt[im]
            self.images.append({"rgb": scene / "rgb" / f"{int(im):06d}.jpg",
                                "R": np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                                "t": np.asarray(g["cam_t_m2c"], np.float64),
                                "K": np.asarray(cam[im]["cam_K"], np.float64).reshape(3, 3)})
        # each test image as the evaluation and the predictor decode it: whole, or at 1/2, 1/4, 1/8 (JPEG)
        self.sources = {_image_key(read_image(str(r["rgb"]), f)): i
                        for i, r in enumerate(self.images) for f in (1, 2, 4, 8)}
        self.inputs = {}               # key of a network input -> (A source -> input (3, 3), image index)
        self.seen = []                 # (image index, A) of every input the oracles were given

    def recording(self, real_warp):
        def warp(img, M, out_hw, reduction=1):
            out = real_warp(img, M, out_hw, reduction)
            i = self.sources.get(_image_key(img))
            if i is not None:
                A = np.eye(3)
                A[:2] = np.asarray(M, np.float64)[:2]
                self.inputs[_key(normalize_image(out))] = (A, i)
            return out
        return warp

    def in_input(self, x: torch.Tensor):
        """(mask (h, w) bool, field (2K, h, w) float32 on every pixel) of network input ``x`` (3, h, w)."""
        key = _key(x.detach().float().cpu().contiguous().numpy())
        assert key in self.inputs, "an oracle was given an image not made by warp_image from a test image"
        A, i = self.inputs[key]
        self.seen.append((i, A))
        r = self.images[i]
        h, w = x.shape[-2:]
        K_in = A @ r["K"]
        mask, _ = rasterize(self.mesh.vertices, self.mesh.faces, r["R"], r["t"], K_in, w, h)
        uv, _ = project(self.kpts_3d, r["R"], r["t"], K_in)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        d = np.stack([uv[:, 0, None, None] - xs, uv[:, 1, None, None] - ys], axis=1)      # (K, 2, h, w)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return mask, d.reshape(-1, h, w).astype(np.float32)


def rotate_field(field: np.ndarray, degrees: float) -> np.ndarray:
    """Each keypoint's 2-vector of a (2K, h, w) field turned by ``degrees`` (x towards y)."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    x, y = field[0::2], field[1::2]
    out = np.empty_like(field)
    out[0::2], out[1::2] = c * x - s * y, s * x + c * y
    return out


class OraclePVNet(torch.nn.Module):
    """The true mask, and the true field (every vector turned by ``rotate_deg``: a known wrong X(0))."""

    def __init__(self, truth, rotate_deg: float = 0.0):
        super().__init__()
        self.truth, self.rotate_deg = truth, rotate_deg

    def forward(self, img):
        masks, fields = zip(*(self.truth.in_input(x) for x in img))
        m = torch.from_numpy(np.stack(masks)).float()
        seg = torch.stack([1.0 - m, m], dim=1)                  # logits: class 1 (the object) inside the mask
        field = np.stack([rotate_field(f, self.rotate_deg) for f in fields]) if self.rotate_deg else np.stack(fields)
        return {"seg": seg.to(img.device), "vertex": torch.from_numpy(field).to(img.device)}


class OracleInnovation(torch.nn.Module):
    def __init__(self, truth):
        super().__init__()
        self.truth = truth

    def forward(self, img, X):
        fields = torch.from_numpy(np.stack([self.truth.in_input(x)[1] for x in img])).to(X.device)
        return {"innov": X.float() - fields}                     # the gradient of |X - X_true|^2 / 2


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracle")
    data, runs = root / "data", root / "runs"
    write_tiny_bop(data, n_images=N_IMAGES, split="test", seed=21)
    write_tiny_bop(data, n_images=N_IMAGES, split="val", seed=21)
    zoom = ZoomConfig(prob=0.5, fill=0.6)
    for kind, cls in (("pvnet", PVNetTrainConfig), ("innov", InnovTrainConfig)):
        tc = cls(height=HW[0], width=HW[1], net_width=0.25, zoom=zoom)
        save_checkpoint(runs / kind / "obj_000001" / "checkpoint.pt", torch.nn.Module(), None,
                        {"kind": kind, "obj_id": 1, "num_keypoints": NUM_KPTS, "train_config": to_dict(tc)})
    p = root / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "name": "box", "mesh": "unused.ply"}],
                                 "evaluate": {"t_max": 4, "alpha": 0.1, "overlays": 0, "batch_size": 3,
                                              "device": "cpu"}}))
    return data, runs, p


def _install(monkeypatch, truth, rotate_deg=0.0):
    for mod in (augment_mod, inference_mod, predict_mod):
        monkeypatch.setattr(mod, "warp_image", truth.recording(augment_mod.warp_image))
    nets = {"pvnet": OraclePVNet(truth, rotate_deg), "innov": OracleInnovation(truth)}
    monkeypatch.setattr(inference_mod, "model_from_checkpoint", lambda obj, device: nets[obj["meta"]["kind"]])
    return nets


@pytest.fixture
def oracles(setup, monkeypatch):
    truth = Truth(setup[0])
    _install(monkeypatch, truth)
    return truth


def _zoomed(truth) -> int:
    """How many oracle inputs were zoomed crops (a scale well above the 1/8 of the full-frame resize)."""
    return sum(np.sqrt(abs(np.linalg.det(A[:2, :2]))) > 0.2 for _, A in truth.seen)


def test_evaluate_with_oracle_networks_scores_every_pose(setup, oracles, tmp_path, capsys):
    data, runs, p = setup
    assert innovcnn_main(["-q", "evaluate", str(p), "--runs", str(runs), "--out", str(tmp_path / "rep"),
                          "--bop-results", str(tmp_path / "bop")]) == 0
    out = json.loads(capsys.readouterr().out)
    js = json.loads((tmp_path / "rep" / "results.json").read_text())
    (s,) = js["objects"]
    d = float(json.loads((data / "models" / "models_info.json").read_text())["1"]["diameter"])
    # every test image was seen whole and zoomed, by both networks
    assert {i for i, _ in oracles.seen} == set(range(N_IMAGES)) and _zoomed(oracles) >= 2 * N_IMAGES
    for model in ("pvnet", "innov"):
        assert s[model]["add_s"] == 100.0 and s[model]["proj"] == 100.0, (model, s[model])
        # measured: ADD(-S) below 1e-4 mm (1e-6 d), keypoints within 1e-5 px, SD 2e-13 (float32 voting)
        assert s[model]["auc"] > 1 - 1e-4 and s[model]["median_add_d"] < 1e-4
        assert s[model]["median_kpt_err"] < 1e-3 and s[model]["median_kpt_err_src"] < 1e-2
        assert s[model]["sd"] < 1e-8 and s[model]["failures"] == {}
        rows = js["per_image"]["1"][model]
        assert sorted(r["im_id"] for r in rows) == list(range(N_IMAGES))
        for r in rows:
            gt = oracles.images[r["im_id"]]
            assert r["reason"] is None and r["add"] < 1e-4 * d and r["proj"] < 1e-3, r
            assert r["kpt_err"] < 1e-3 and r["kpt_err_src"] < 1e-2 and r["sd"] < 1e-8, r
            dR = np.asarray(r["R"]) @ gt["R"].T
            assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1e-3
            assert np.abs(np.asarray(r["t"]) - gt["t"]).max() < 0.01            # mm, at 600-900 mm
    assert s["improvement"] == {"add_s": 0.0, "proj": 0.0, "auc": pytest.approx(0.0, abs=1e-6)}
    assert all(r["iterations"] == 0 and r["converged"] for r in js["per_image"]["1"]["innov"])
    c = s["curve"]
    assert c["rho"] == pytest.approx([0.1 * t for t in c["t"]]) and c["add_acc"] == [100.0] * len(c["t"])
    assert max(c["sd"]) < 1e-8
    # the BOP19 files hold those poses
    for name, model in (("pvnet_data-test.csv", "pvnet"), ("pvnet-innov_data-test.csv", "innov")):
        assert any(f.endswith(name) for f in out["bop_results"])
        back = {r["im_id"]: r for r in read_bop19_csv(tmp_path / "bop" / name)}
        assert sorted(back) == list(range(N_IMAGES))
        for r in js["per_image"]["1"][model]:
            assert np.array_equal(back[r["im_id"]]["R"], np.asarray(r["R"])) and \
                np.array_equal(back[r["im_id"]]["t"], np.asarray(r["t"]))
    # and the report shows the 100%
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| box | 100.00 | 100.00 | 0.00 |" in md


@pytest.mark.parametrize("refine", [False, True])
def test_predict_with_oracle_networks_gives_the_true_poses(setup, oracles, tmp_path, refine):
    data, runs, p = setup
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i, r in enumerate(oracles.images):
        shutil.copy(r["rgb"], imgs / f"img_{i}.jpg")
    k = LINEMOD_K
    assert all(np.array_equal(r["K"], k) for r in oracles.images)
    args = ["-q", "predict", str(p), str(imgs), "--runs", str(runs), "--out", str(tmp_path / "o"),
            "--K", ",".join(repr(float(v)) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))] + ([] if refine else ["--no-refine"])
    assert innovcnn_main(args) == 0
    assert _zoomed(oracles) >= (2 if refine else 1) * N_IMAGES
    recs = [json.loads(x) for x in (tmp_path / "o" / "predictions.jsonl").read_text().splitlines()]
    assert [r["im_id"] for r in recs] == list(range(N_IMAGES))
    obj = evaluate_mod.load_object_model(data, 1)
    for r in recs:
        gt = oracles.images[r["im_id"]]
        assert r["reason"] is None and r["refined"] is refine
        assert r["inliers"] == NUM_KPTS and r["score"] == 1.0
        s = evaluate_mod.score_pose(np.asarray(r["R"]), np.asarray(r["t"]), gt["R"], gt["t"], gt["K"], obj)
        assert s["add"] < 1e-4 * obj.diameter and s["proj"] < 1e-3, (r["im_id"], s)
    csv_rows = {c["im_id"]: c for c in read_bop19_csv(tmp_path / "o" / "predictions_bop19.csv")}
    assert sorted(csv_rows) == list(range(N_IMAGES))
    for r in recs:
        assert np.array_equal(csv_rows[r["im_id"]]["R"], np.asarray(r["R"])) and csv_rows[r["im_id"]]["score"] == 1.0


def test_refinement_of_a_known_wrong_field_has_the_known_state_distances(setup, monkeypatch, tmp_path):
    """PVNet's field turned by 60 degrees: |R u - u|^2 = 2 - 2 cos 60 = 1 per keypoint, so SD(0) = K = 9. The
    oracle innovation F = X - X_true with alpha = 0.5 halves the error at every step: X(t) - X_true =
    0.5^t (X(0) - X_true), SD(t) = 9 x 0.25^t, |F| = 0.5^t > tol for t <= 8 (no early stop), and X(8) points
    at the true keypoints within 0.5^8 x 60 degrees' worth: the refined pose is right."""
    data, runs, _ = setup
    truth = Truth(data)
    _install(monkeypatch, truth, rotate_deg=60.0)
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "name": "box", "mesh": "unused.ply"}],
                                 "evaluate": {"t_max": 8, "alpha": 0.5, "tol": 1e-3, "overlays": 0,
                                              "batch_size": 4, "device": "cpu"}}))
    assert innovcnn_main(["-q", "evaluate", str(p), "--runs", str(runs), "--out", str(tmp_path / "rep")]) == 0
    js = json.loads((tmp_path / "rep" / "results.json").read_text())
    (s,) = js["objects"]
    c = s["curve"]
    assert c["t"] == list(range(9)) and c["rho"] == pytest.approx([0.5 * t for t in range(9)])
    # measured: within 2e-6 (relative) of 9 x 0.25^t
    assert c["sd"] == pytest.approx([9.0 * 0.25 ** t for t in range(9)], rel=1e-4)
    assert s["pvnet"]["sd"] == pytest.approx(9.0, rel=1e-4)
    assert s["innov"]["sd"] == pytest.approx(9.0 * 0.25 ** 8, rel=1e-4)
    d = float(json.loads((data / "models" / "models_info.json").read_text())["1"]["diameter"])
    for r in js["per_image"]["1"]["pvnet"]:
        assert r["sd"] == pytest.approx(9.0, rel=1e-4) and not r["add_ok"]     # keypoints ~30 px off
    for r in js["per_image"]["1"]["innov"]:
        assert r["iterations"] == 8 and not r["converged"]
        assert r["sd"] == pytest.approx(9.0 * 0.25 ** 8, rel=1e-4)
        # measured: ADD(-S) at most 0.11 mm (1e-3 d), 2D projection 0.05 px
        assert r["reason"] is None and r["add"] < 5e-3 * d and r["proj"] < 0.2, r
    assert s["innov"]["add_s"] == 100.0 and c["add_acc"][-1] == 100.0
    assert s["pvnet"]["add_s"] == 0.0 and s["improvement"]["add_s"] == 100.0
    # the report's State Distance table: 9.00 -> 0.00 (-100.0%)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| box | 9.00 | 0.00 | -100.0% |" in md.split("### State Distance", 1)[1]


def test_validation_with_an_oracle_pvnet_scores_every_pose(setup, monkeypatch):
    """Training's validation (the val figures of metrics.jsonl) through the evaluation's path, zoom included,
    with the oracle PVNet: every pose right, the field cosine 1 on the true mask, the mask IoU near 1."""
    from innovcnn.train.steps import PVNetStep
    data = setup[0]
    truth = Truth(data, split="val")
    nets = _install(monkeypatch, truth)
    tc = PVNetTrainConfig(height=HW[0], width=HW[1], net_width=0.25, zoom=ZoomConfig(prob=0.5, fill=0.6),
                          batch_size=2, val_images=N_IMAGES)
    res = PVNetStep(tc, NUM_KPTS, torch.device("cpu")).validate(nets["pvnet"], data, 1)
    assert res["images"] == N_IMAGES and _zoomed(truth) == N_IMAGES
    assert res["add_s"] == 100.0 and res["proj"] == 100.0
    assert res["auc"] > 1 - 1e-4 and res["median_add_d"] < 1e-4 and res["median_kpt_err"] < 1e-3
    assert res["field_cos"] == pytest.approx(1.0, abs=1e-5)
    assert res["mask_iou"] > 0.9                          # the nearest-warped mask file against the silhouette
