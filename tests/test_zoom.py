"""The zoomed second pass: training crops and test-time crops share one geometry, the crop's camera makes the
pose exact, and the crop is where the first pass's mask says."""
import dataclasses

import numpy as np
import pytest
import torch
from bop_fixture import write_tiny_bop

from datagen.targets import vector_field
from innovcnn.config import AugmentConfig, EvaluateConfig, ZoomConfig
from innovcnn.data.augment import mask_box, transform_points, warp_image, warp_mask, zoom_affine
from innovcnn.data.dataset import PoseDataset, read_image, read_mask
from innovcnn.eval.evaluate import load_object_model, score_pose
from innovcnn.infer.inference import pose_from_field, zoom_affines


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("zoom")
    write_tiny_bop(root, n_images=6, split="test", seed=11)
    return root


def test_zoom_affine_centres_and_fills():
    M = zoom_affine([300.0, 200.0], [100.0, 50.0], (96, 128), fill=0.5)
    # the box's centre lands on the output centre, its width (the binding side) on 0.5 x 128 px
    assert transform_points(M, [[300.0, 200.0]])[0] == pytest.approx([63.5, 47.5])
    assert M[0, 0] * 100.0 == pytest.approx(64.0) and M[1, 1] == M[0, 0] and M[0, 1] == 0.0
    tall = zoom_affine([0.0, 0.0], [10.0, 100.0], (96, 128), fill=0.5)
    assert tall[1, 1] * 100.0 == pytest.approx(48.0)                     # the height binds here


def test_mask_box_pixel_extents():
    m = np.zeros((20, 30), np.uint8)
    m[5:9, 10:20] = 1
    c, s = mask_box(m)
    assert c.tolist() == [14.5, 6.5] and s.tolist() == [10.0, 4.0]
    assert mask_box(np.zeros((4, 4), np.uint8)) is None


def test_training_crops_keep_the_pose_exact(data):
    """Zoomed samples: K @ (R X + t) projects to kpts_2d exactly, and the object's box is centred and fills
    ``fill`` of the output within the configured jitter."""
    aug = dataclasses.replace(AugmentConfig(), rotation_deg=0.0, blur_prob=0.0)
    z = ZoomConfig(prob=1.0, fill=0.6, fill_jitter=[0.9, 1.1], shift=0.05)
    ds = PoseDataset(data, splits=("test",), obj_id=1, out_hw=(96, 128), augment=aug, zoom=z, seed=3)
    plain = PoseDataset(data, splits=("test",), obj_id=1, out_hw=(96, 128), augment=None)
    for i in range(len(ds)):
        s = ds[i]
        pc = s["kpts_3d"].double() @ s["R_m2c"].double().T + s["t_m2c"].double()
        uv = pc @ s["K"].double().T
        assert torch.allclose(uv[:, :2] / uv[:, 2:], s["kpts_2d"].double(), atol=1e-3)
        c, size = mask_box(s["mask"].numpy())
        assert np.abs(c - [63.5, 47.5]).max() <= 0.05 * 128 + 1.0          # shift +- 5% of the box, 1 px edge
        fill = max(size[0] / 128, size[1] / 96)
        assert 0.6 * 0.9 - 0.03 <= fill <= 0.6 * 1.1 + 0.03
        # and bigger than the full-frame view of the same instance
        assert s["mask"].sum() > 2 * plain[i]["mask"].sum()


def test_test_time_crop_follows_the_first_pass_mask(data):
    """zoom_affines from a first-pass mask at network resolution gives the crop in which the object sits
    centred at ``fill``; the true field of that crop with the crop's camera gives the true pose back."""
    ds = PoseDataset(data, splits=("test",), obj_id=1, out_hw=(96, 128), augment=None)
    obj = load_object_model(data, 1)
    ev = EvaluateConfig()
    for i in range(3):
        s, info = ds[i], ds.info(i)
        A1 = np.vstack([s["affine"].double().numpy(), [0, 0, 1]])
        (A2,) = zoom_affines(s["mask"].unsqueeze(0) > 0, [A1], (96, 128), 0.7)
        src_mask = read_mask(info["mask_visib"])
        crop_mask = warp_mask(src_mask, A2, (96, 128))
        c, size = mask_box(crop_mask)
        assert np.abs(c - [63.5, 47.5]).max() <= 3.0               # a 96x128 mask box is +-0.5 px of 5 px
        assert max(size[0] / 128, size[1] / 96) == pytest.approx(0.7, abs=0.06)
        img = warp_image(read_image(info["rgb"]), A2, (96, 128))
        assert img.shape == (96, 128, 3) and img[crop_mask > 0].mean() > 0
        kp = transform_points(A2, info["kpts_2d"])
        K_crop = A2 @ info["K"]
        X = torch.from_numpy(vector_field(crop_mask.astype(bool), kp))[None]
        m = torch.from_numpy(crop_mask.astype(bool))[None]
        (p,) = pose_from_field(m, X, obj.kpts_3d, [K_crop], ev, torch.Generator().manual_seed(0))
        sc = score_pose(p["R"], p["t"], info["R_m2c"], info["t_m2c"], info["K"], obj)
        assert sc["add"] < 1e-3 * obj.diameter and sc["proj"] < 0.05          # exact up to voting's sub-pixel
