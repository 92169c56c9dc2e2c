"""innovcnn.data.dataset.PoseDataset on tiny synthetic BOP datasets (tests/bop_fixture.py), and the vector-field
target (datagen.targets, innovcnn.fields) against a plain loop."""

import json
import math
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from bop_fixture import LINEMOD_K, write_tiny_bop
from torch.utils.data import DataLoader

from datagen.targets import vector_field
from innovcnn.config import AugmentConfig
from innovcnn.data.dataset import IMAGENET_MEAN, IMAGENET_STD, DatasetError, PoseDataset
from innovcnn.fields import vector_field_torch

GEOM_ONLY = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, blur_prob=0.0)
QUARTER = np.array([[0.25, 0, -0.375], [0, 0.25, -0.375]])


@pytest.fixture(scope="module")
def bop(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bop")
    write_tiny_bop(root, n_images=6, split="train_render", distance_mm=(350.0, 450.0))
    write_tiny_bop(root, n_images=6, obj_ids=(1, 2), split="train_fuse", distance_mm=(350.0, 450.0))
    return root


def _scene_kpts(root, split, im, inst):
    data = json.loads((root / split / "000000" / "scene_kpts.json").read_text())
    return np.array(data[str(im)][inst]["kpts_2d"], np.float64)


def _affine(M, pts):
    M = np.asarray(M, np.float64)
    return pts @ M[:, :2].T + M[:, 2]


# ------------------------------------------------------------------------------------------ vector field


def _field_loop(mask, kpts):
    H, W = mask.shape
    out = np.zeros((2 * len(kpts), H, W), np.float32)
    for y in range(H):
        for x in range(W):
            if not mask[y, x]:
                continue
            for k, (kx, ky) in enumerate(kpts):
                dx, dy = kx - x, ky - y
                n = math.hypot(dx, dy)
                if n > 0:
                    out[2 * k, y, x], out[2 * k + 1, y, x] = dx / n, dy / n
    return out


def test_vector_field_matches_plain_loop():
    rng = np.random.default_rng(0)
    mask = rng.random((7, 9)) > 0.4
    mask[3, 4] = True
    kpts = np.array([[4.0, 3.0], [-5.5, 2.25], [8.3, 11.7], [2.5, 2.5]])  # on a pixel, outside, half-pixel
    got = vector_field(mask, kpts)
    assert got.shape == (8, 7, 9) and got.dtype == np.float32
    np.testing.assert_allclose(got, _field_loop(mask, kpts), atol=1e-6)
    assert (got[:, ~mask] == 0).all() and (got[0:2, 3, 4] == 0).all()


def test_batch_vector_field_matches_the_per_sample_field(bop):
    rng = np.random.default_rng(1)
    mask = rng.random((2, 7, 9)) > 0.4
    mask[0, 3, 4] = True
    kpts = np.array([[[4.0, 3.0], [-5.5, 2.25], [8.3, 11.7]], [[0.5, 0.5], [1e4, -3e3], [6.0, 1.0]]])
    got = vector_field_torch(torch.from_numpy(mask), torch.from_numpy(kpts))
    assert got.shape == (2, 6, 7, 9) and got.dtype == torch.float32
    for b in range(2):
        np.testing.assert_allclose(got[b].numpy(), vector_field(mask[b], kpts[b]), atol=1e-6)
    # on real samples: the dataset's field (computed in the loader) and the batched one agree
    ds = PoseDataset(bop, augment=AugmentConfig(), seed=1)
    lean = PoseDataset(bop, augment=AugmentConfig(), seed=1, with_vertex=False)
    batch = [ds[i] for i in (1, 8)]
    lean_batch = [lean[i] for i in (1, 8)]
    assert "vertex" not in lean_batch[0]
    field = vector_field_torch(torch.stack([b["mask"] for b in lean_batch]),
                               torch.stack([b["kpts_2d"] for b in lean_batch]))
    # (kpts_2d is float32 in the sample: pixels next to a keypoint differ by ~1e-5 in direction)
    torch.testing.assert_close(field, torch.stack([b["vertex"] for b in batch]), rtol=0, atol=2e-4)


def _lsq_intersection(mask, field_k):
    """Point minimising the summed squared perpendicular distance to the lines (p, v_p) over mask pixels."""
    ys, xs = np.nonzero(mask)
    v = field_k[:, ys, xs].T.astype(np.float64)                # (P, 2)
    keep = np.linalg.norm(v, axis=1) > 0.5
    v, p = v[keep], np.stack([xs, ys], 1)[keep].astype(np.float64)
    proj = np.eye(2)[None] - v[:, :, None] * v[:, None, :]     # (P, 2, 2)
    return np.linalg.solve(proj.sum(0), (proj @ p[:, :, None]).sum(0)[:, 0])


# ------------------------------------------------------------------------------------------ the dataset


def test_field_points_at_the_transformed_keypoints(bop):
    ds = PoseDataset(bop, augment=AugmentConfig(), seed=3)
    checked = 0
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        for i in (0, 3, 7, 10):
            s = ds[i]
            info = ds.info(i)
            truth = _affine(s["affine"].numpy(), _scene_kpts(bop, info["split"], info["im_id"], info["inst"]))
            np.testing.assert_allclose(s["kpts_2d"].numpy(), truth, atol=1e-3)
            mask, field = s["mask"].numpy().astype(bool), s["vertex"].numpy()
            assert field.shape == (18, 120, 160) and (field[:, ~mask] == 0).all()
            if mask.sum() < 50:
                continue
            norms = np.linalg.norm(field.reshape(9, 2, 120, 160), axis=1)[:, mask]
            np.testing.assert_allclose(norms, 1.0, atol=1e-5)
            for k in range(9):
                assert np.linalg.norm(_lsq_intersection(mask, field[2 * k:2 * k + 2]) - truth[k]) < 0.5
            checked += 1
    assert checked >= 6


def test_sample_contents_and_projection_with_output_K(bop):
    ds = PoseDataset(bop, augment=AugmentConfig(), return_raw=True, num_keypoints=9)
    assert len(ds) == 12 and ds.num_keypoints == 9
    s = ds[4]
    shapes = {"img": (3, 120, 160), "mask": (120, 160), "vertex": (18, 120, 160), "kpts_2d": (9, 2),
              "kpts_3d": (9, 3), "K": (3, 3), "affine": (2, 3), "R_m2c": (3, 3), "t_m2c": (3,), "obj_id": (),
              "index": (), "img_raw": (3, 120, 160)}
    for k, shape in shapes.items():
        assert tuple(s[k].shape) == shape, k
    assert s["img"].dtype == torch.float32 and s["mask"].dtype == torch.uint8 and s["img_raw"].dtype == torch.uint8
    assert int(s["index"]) == 4 and int(s["obj_id"]) == 1
    raw = s["img_raw"].numpy().astype(np.float32) / 255
    ref = (raw - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]
    np.testing.assert_allclose(s["img"].numpy(), ref, atol=1e-5)
    # the affine-composed K projects the 3D keypoints with the original pose onto kpts_2d
    pc = s["kpts_3d"].double().numpy() @ s["R_m2c"].double().numpy().T + s["t_m2c"].double().numpy()
    uv = pc @ s["K"].double().numpy().T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], s["kpts_2d"].numpy(), atol=2e-3)


def test_no_augmentation_is_the_exact_quarter_resize(bop):
    ds = PoseDataset(bop, splits=("train_render",), augment=None, return_raw=True)
    s = ds[2]
    np.testing.assert_allclose(s["affine"].numpy(), QUARTER)
    np.testing.assert_allclose(s["kpts_2d"].numpy(), _scene_kpts(bop, "train_render", 2, 0) / 4 - 0.375, atol=1e-4)
    K = LINEMOD_K
    np.testing.assert_allclose(s["K"].numpy(), [[K[0, 0] / 4, 0, K[0, 2] / 4 - 0.375],
                                                [0, K[1, 1] / 4, K[1, 2] / 4 - 0.375], [0, 0, 1]], rtol=1e-6)
    full = cv2.imread(str(bop / "train_render/000000/mask_visib/000002_000000.png"), cv2.IMREAD_GRAYSCALE) > 0
    # nearest sampling at source 4u + 1.5 picks pixel 4u + 2
    np.testing.assert_array_equal(s["mask"].numpy(), full[2::4, 2::4])
    rgb = cv2.cvtColor(cv2.imread(str(bop / "train_render/000000/rgb/000002.jpg")), cv2.COLOR_BGR2RGB)
    area = cv2.resize(rgb, (160, 120), interpolation=cv2.INTER_AREA).transpose(2, 0, 1).astype(float)
    assert np.abs(s["img_raw"].numpy() - area).mean() < 2.0


def test_reduced_decode_agrees_with_full_decode(tmp_path):
    root = write_tiny_bop(tmp_path, n_images=2, distance_mm=(300.0, 350.0))
    scene = root / "train_render/000000"
    # image 0: bright dots exactly at its keypoints, set to a 3x3 grid around the object (well separated)
    m = cv2.imread(str(scene / "mask_visib/000000_000000.png"), cv2.IMREAD_GRAYSCALE)
    ys, xs = np.nonzero(m)
    gx, gy = np.meshgrid([-48.0, 0.0, 48.0], [-48.0, 0.0, 48.0])
    kp = np.stack([gx.ravel() + xs.mean() + 0.3, gy.ravel() + ys.mean() - 0.2], 1)
    f = scene / "scene_kpts.json"
    data = json.loads(f.read_text())
    data["0"][0]["kpts_2d"] = kp.tolist()
    f.write_text(json.dumps(data))
    yy, xx = np.mgrid[0:480, 0:640]
    img = np.zeros((480, 640), np.float64)
    for x, y in kp:
        img += 250 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 5.0 ** 2))
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    cv2.imwrite(str(scene / "rgb/000000.jpg"), np.dstack([img] * 3), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cfg = AugmentConfig(**GEOM_ONLY, min_visible=0.95)
    reduced = PoseDataset(root, splits=("train_render",), augment=cfg, return_raw=True, seed=5)
    full = PoseDataset(root, splits=("train_render",), augment=cfg, return_raw=True, seed=5, reduced_decode=False)
    assert reduced.decode_reduction(reduced.info(0)["rgb"], (480, 640)) == 4
    assert full.decode_reduction(full.info(0)["rgb"], (480, 640)) == 1
    n = 0
    for epoch in range(4):
        reduced.set_epoch(epoch)
        full.set_epoch(epoch)
        a, b = reduced[0], full[0]
        np.testing.assert_array_equal(a["affine"].numpy(), b["affine"].numpy())
        np.testing.assert_allclose(a["kpts_2d"].numpy(), _affine(a["affine"].numpy(), kp), atol=1e-3)
        ia, ib = a["img_raw"].numpy()[0].astype(float), b["img_raw"].numpy()[0].astype(float)
        assert np.abs(ia - ib).mean() < 1.0
        for x, y in a["kpts_2d"].numpy():
            if 5 <= x <= 154 and 5 <= y <= 114:
                for im in (ia, ib):
                    wy, wx = np.mgrid[round(y) - 4:round(y) + 5, round(x) - 4:round(x) + 5]
                    w = im[wy, wx]
                    c = np.array([(w * wx).sum(), (w * wy).sum()]) / w.sum()
                    assert np.linalg.norm(c - (x, y)) < 0.2
                n += 1
    assert n >= 12


def test_other_objects_are_background(bop):
    ds = PoseDataset(bop, splits=("train_fuse",), obj_id=2, augment=None)
    assert len(ds) == 6
    info = json.loads((bop / "train_fuse/000000/scene_gt_info.json").read_text())
    for i in range(len(ds)):
        assert ds.info(i)["inst"] == 1
        n_vis = info[str(ds.info(i)["im_id"])][1]["px_count_visib"]
        assert abs(int(ds[i]["mask"].sum()) - n_vis / 16) <= 0.15 * n_vis / 16 + 4


def test_min_visib_fract_filters_instances(bop):
    info = json.loads((bop / "train_fuse/000000/scene_gt_info.json").read_text())
    fr = sorted(v[0]["visib_fract"] for v in info.values())
    thr = (fr[0] + fr[-1]) / 2 if fr[0] < fr[-1] else fr[0]
    ds = PoseDataset(bop, splits=("train_fuse",), obj_id=1, min_visib_fract=thr)
    assert len(ds) == sum(f >= thr for f in fr)
    with pytest.raises(DatasetError, match="visib_fract >= 1.01"):
        PoseDataset(bop, splits=("train_fuse",), obj_id=1, min_visib_fract=1.01)


def test_real_bop_split_without_scene_kpts_png_and_gray(tmp_path):
    root = write_tiny_bop(tmp_path, n_images=3, split="train", rgb_ext="png", with_scene_kpts=False)
    scene = root / "train/000000"
    assert not (scene / "scene_kpts.json").exists()
    kp = json.loads((root / "keypoints.json").read_text())["1"]
    pts = np.array(kp["fps"] + [kp["center"]], np.float64)
    gt = json.loads((scene / "scene_gt.json").read_text())
    ds = PoseDataset(root, splits=("train",), augment=None)
    for i in range(3):
        g = gt[str(ds.info(i)["im_id"])][0]
        rvec, _ = cv2.Rodrigues(np.array(g["cam_R_m2c"]).reshape(3, 3))
        uv, _ = cv2.projectPoints(pts, rvec, np.array(g["cam_t_m2c"]), LINEMOD_K, None)
        np.testing.assert_allclose(ds[i]["kpts_2d"].numpy(), uv.reshape(-1, 2) / 4 - 0.375, atol=1e-3)
    # a gray split (BOP gray/<id>.tif) loads as 3 equal channels
    (scene / "gray").mkdir()
    for p in sorted((scene / "rgb").glob("*.png")):
        cv2.imwrite(str(scene / "gray" / (p.stem + ".tif")), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
    shutil.rmtree(scene / "rgb")
    s = PoseDataset(root, splits=("train",), augment=AugmentConfig(), return_raw=True)[1]
    raw = s["img_raw"].numpy()
    assert raw.std() > 5
    hsv_free = AugmentConfig(**{**GEOM_ONLY, "brightness": 0.1})
    raw = PoseDataset(root, splits=("train",), augment=hsv_free, return_raw=True)[1]["img_raw"].numpy()
    np.testing.assert_array_equal(raw[0], raw[1])
    np.testing.assert_array_equal(raw[1], raw[2])


# --------------------------------------------------------------------------------------------- errors


def test_errors_name_the_problem(bop, tmp_path):
    with pytest.raises(DatasetError, match="no split 'test'.*train_fuse"):
        PoseDataset(bop, splits=("train_render", "test"))
    with pytest.raises(DatasetError, match=r"object 7 not in .*objects there: \[1, 2\]"):
        PoseDataset(bop, obj_id=7, splits=("train_render", "train_fuse"))
    with pytest.raises(DatasetError, match="keypoints.json.*9 keypoints.*asks for 8"):
        PoseDataset(bop, num_keypoints=8)
    with pytest.raises(DatasetError, match="dataset folder not found"):
        PoseDataset(tmp_path / "nowhere")

    root = write_tiny_bop(tmp_path / "a", n_images=2)
    img = root / "train_render/000000/rgb/000001.jpg"
    img.unlink()
    with pytest.raises(DatasetError, match=f"image file not found: {img}"):
        PoseDataset(root, splits=("train_render",))
    ds = PoseDataset(root, splits=("train_render",), check_files=False)
    ds[0]
    with pytest.raises(DatasetError, match=f"image file not found: {img}"):
        ds[1]
    with pytest.raises(IndexError):
        ds[2]
    root = write_tiny_bop(tmp_path / "c", n_images=2)
    mask = root / "train_render/000000/mask_visib/000000_000000.png"
    mask.unlink()
    with pytest.raises(DatasetError, match=f"mask file not found: {mask}"):
        PoseDataset(root, splits=("train_render",))

    root = write_tiny_bop(tmp_path / "b", n_images=2)
    f = root / "train_render/000000/scene_kpts.json"
    data = json.loads(f.read_text())
    data["1"][0]["kpts_2d"] = data["1"][0]["kpts_2d"][:8]
    f.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match="scene_kpts.json: image 1 instance 0 has 8 keypoints"):
        PoseDataset(root, splits=("train_render",))
    (root / "keypoints.json").unlink()
    with pytest.raises(DatasetError, match="keypoints.json: file not found"):
        PoseDataset(root, splits=("train_render",))


# ---------------------------------------------------------------------------------------- workers, seeds


def _batches(ds, workers):
    dl = DataLoader(ds, batch_size=4, shuffle=False, num_workers=workers)
    return [b for b in dl]


def test_dataloader_workers_do_not_change_batches(bop):
    ds = PoseDataset(bop, augment=AugmentConfig(), seed=11)
    ds.set_epoch(2)
    b0, b2 = _batches(ds, 0), _batches(ds, 2)
    assert len(b0) == len(b2) == 3
    for x, y in zip(b0, b2):
        assert x.keys() == y.keys()
        for k in x:
            torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)
    ds.set_epoch(3)
    other = ds[0]
    assert not torch.equal(other["affine"], b0[0]["affine"][0])
    ds.set_epoch(2)
    torch.testing.assert_close(ds[0]["img"], b0[0]["img"][0], rtol=0, atol=0)
    clone = pickle.loads(pickle.dumps(ds))
    torch.testing.assert_close(clone[5]["vertex"], b0[1]["vertex"][1], rtol=0, atol=0)
