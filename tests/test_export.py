"""``datagen export-pvnet``: clean-pvnet's custom format, metres throughout: the exported model projected
with the exported pose and camera lands on the exported mask; counts, bytes and bad input."""
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh
from gen_fixture import small_config

from datagen.bop import format as bop
from datagen.config.pipeline import LINEMOD_K
from datagen.run.generate import generate
from datagen.tools.export import ExportError, export_pvnet

pytestmark = pytest.mark.gl


def _scaled_K(s):
    (fx, _, cx), (_, fy, cy), _ = LINEMOD_K
    return [[fx * s, 0.0, (cx + 0.5) * s - 0.5], [0.0, fy * s, (cy + 0.5) * s - 0.5], [0.0, 0.0, 1.0]]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    cfg = small_config(tmp, rendered=6, fused=6, test=2,
                       camera={"width": 320, "height": 240, "K": _scaled_K(0.5)})
    generate(cfg, out=tmp / "ds", progress=False)
    return tmp / "ds", cfg


def _shown(root, split, obj_id):
    """Records of ``split`` where ``obj_id`` has visible pixels, with that instance."""
    out = []
    if not (root / split).is_dir():
        return out
    for rec in bop.iter_split(root / split):
        inst = next((i for i in rec.instances if i.obj_id == obj_id), None)
        if inst is not None and (cv2.imread(str(inst.mask_visib), cv2.IMREAD_GRAYSCALE) > 0).any():
            out.append((rec, inst))
    return out


def _project(pts_m, pose, K):
    rvec, _ = cv2.Rodrigues(pose[:, :3])
    uv, _ = cv2.projectPoints(pts_m, rvec, pose[:, 3], K, None)
    return uv.reshape(-1, 2)


def _fraction_inside(uv, mask):
    px = np.round(uv).astype(int)
    H, W = mask.shape
    ok = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0     # 1 px for the rasteriser
    return float(np.mean(grown[px[ok, 1], px[ok, 0]])) if ok.any() else 0.0


def _box_iou(uv, mask):
    """IoU of the projected points' bounding box with the mask's (a wrong scale shrinks or blows it up)."""
    ys, xs = np.nonzero(mask)
    a = np.r_[uv.min(0), uv.max(0)]
    b = np.array([xs.min(), ys.min(), xs.max(), ys.max()], float)
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_export_layout_units_and_projection(dataset, tmp_path):
    root, cfg = dataset
    out = tmp_path / "pvnet1"
    n = export_pvnet(root, 1, out)
    rendered, fused = _shown(root, "train_render", 1), _shown(root, "train_fuse", 1)
    assert n == len(rendered) + len(fused) and len(rendered) == 6 and n > 6
    assert sorted(p.name for p in out.iterdir()) == ["camera.txt", "diameter.txt", "mask", "model.ply", "pose",
                                                     "rgb"]
    assert sorted(p.name for p in (out / "rgb").iterdir()) == sorted(f"{i}.jpg" for i in range(n))
    assert sorted(p.name for p in (out / "mask").iterdir()) == sorted(f"{i}.png" for i in range(n))
    assert sorted(p.name for p in (out / "pose").iterdir()) == sorted(f"pose{i}.npy" for i in range(n))
    assert not out.with_name(out.name + ".tmp").exists()

    K = np.loadtxt(out / "camera.txt")
    np.testing.assert_allclose(K, np.asarray(cfg.camera.K), rtol=0, atol=1e-12)
    info = bop.load_models_info(root / "models" / "models_info.json")
    assert float((out / "diameter.txt").read_text()) == pytest.approx(info[1]["diameter"] / 1000.0, rel=1e-8)
    assert b"comment units m\n" in (out / "model.ply").read_bytes()[:200]
    model_m = np.asarray(trimesh.load(out / "model.ply", process=False).vertices, np.float64)
    model_mm = np.asarray(trimesh.load(root / "models" / "obj_000001.ply", process=False).vertices, np.float64)
    np.testing.assert_allclose(model_m, model_mm / 1000.0, rtol=1e-6, atol=1e-7)
    extent = model_m.max(0) - model_m.min(0)
    assert 0.01 < np.linalg.norm(extent) < 1.0                                   # metres, not mm

    fractions, ious = [], []
    for i, (rec, inst) in enumerate(rendered + fused):
        assert (out / "rgb" / f"{i}.jpg").read_bytes() == rec.rgb.read_bytes()
        m3 = cv2.imread(str(out / "mask" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
        src = cv2.imread(str(inst.mask_visib), cv2.IMREAD_GRAYSCALE) > 0
        assert m3.shape == src.shape + (3,) and set(np.unique(m3)) <= {0, 255}
        assert (m3[..., 0] == m3[..., 1]).all() and (m3[..., 0] == m3[..., 2]).all()
        assert np.array_equal(m3[..., 0] > 0, src)
        pose = np.load(out / "pose" / f"pose{i}.npy")
        assert pose.shape == (3, 4) and pose.dtype == np.float64
        R, t = pose[:, :3], pose[:, 3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        np.testing.assert_allclose(t, inst.t_m2c / 1000.0, rtol=0, atol=1e-12)
        lo, hi = cfg.poses.distance_mm
        assert lo / 1000 - 1e-9 <= np.linalg.norm(t) <= hi / 1000 + 1e-9           # metres
        uv = _project(model_m, pose, K)
        fractions.append(_fraction_inside(uv, m3[..., 0] > 0))
        if i < len(rendered):
            ious.append(_box_iou(uv, m3[..., 0] > 0))
    # a rendered instance is whole: every model point projects onto its mask, and covers it (units consistent)
    assert min(fractions[:len(rendered)]) > 0.99, fractions
    assert min(ious) > 0.85, ious
    # fused instances may be partly covered by the other object
    assert np.median(fractions[len(rendered):]) > 0.6, fractions


def test_export_one_split_other_object(dataset, tmp_path):
    root, _ = dataset
    n = export_pvnet(root, 2, tmp_path / "o2", splits=["train_render"])
    assert n == len(_shown(root, "train_render", 2)) == 6


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "datagen.cli", "-q", *map(str, args)], capture_output=True,
                          text=True)


def _one_line_error(r, needle):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr


def test_cli_and_bad_input(dataset, tmp_path):
    root, _ = dataset
    r = _cli("export-pvnet", root, "--object", 2, "--out", tmp_path / "cli")
    assert r.returncode == 0, r.stderr
    n2 = len(_shown(root, "train_render", 2)) + len(_shown(root, "train_fuse", 2))
    assert json.loads(r.stdout)["exported"] == n2
    _one_line_error(_cli("export-pvnet", root, "--object", 9, "--out", tmp_path / "x"),
                    "object 9 not in the dataset (objects: [1, 2])")
    _one_line_error(_cli("export-pvnet", root, "--object", 1, "--out", tmp_path / "cli"), "not empty")
    _one_line_error(_cli("export-pvnet", tmp_path, "--object", 1, "--out", tmp_path / "y"),
                    "not a datagen/BOP dataset")
    with pytest.raises(ExportError, match="none of the splits"):
        export_pvnet(root, 1, tmp_path / "z", splits=["val"])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


def test_failed_export_leaves_nothing(dataset, tmp_path):
    root, _ = dataset
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / "train_render" / "001001" / "mask_visib" / "000001_000000.png").unlink()   # object 1's
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="mask file missing"):
        export_pvnet(broken, 1, out)
    assert not out.exists() and not out.with_name("out.tmp").exists()
