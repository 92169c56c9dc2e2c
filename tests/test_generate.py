"""The rendered split in BOP format: files read back, keys and shapes follow BOP, keypoints are projections,
and bad input fails with one line before anything is written."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml
from gen_fixture import OBJECTS, small_config, small_pipeline

from datagen.bop import format as bop
from datagen.bop.runlock import GenerationError
from datagen.run.generate import generate
from datagen.run.shards import plan_shards

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gen")
    cfg = small_config(tmp, rendered=6, test=2)
    summary = generate(cfg, out=tmp / "out", progress=False)
    return tmp / "out", cfg, summary


def test_summary_and_layout(dataset):
    root, cfg, summary = dataset
    assert summary["images"] == {"train_render": 12, "test": 2}
    assert sorted(p.name for p in (root / "train_render").iterdir()) == ["001000", "001001", "002000", "002001"]
    assert not list(root.rglob("*.tmp")) and not list(root.rglob(".done_*"))
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    assert meta["seed"] == 5 and meta["config"]["train_render"]["count"] == 6
    assert {"numpy", "trimesh", "pyrender"} <= set(meta["versions"])


def test_bop_keys_shapes_and_readback(dataset):
    root, cfg, _ = dataset
    cam = json.loads((root / "camera.json").read_text())
    assert {"fx", "fy", "cx", "cy", "width", "height", "depth_scale"} <= set(cam)
    info = bop.load_models_info(root / "models" / "models_info.json")
    assert set(info) == {1, 2}
    for scene in bop.list_scenes(root / "train_render") + bop.list_scenes(root / "test"):
        gt = json.loads((scene / "scene_gt.json").read_text())
        camj = json.loads((scene / "scene_camera.json").read_text())
        ginfo = json.loads((scene / "scene_gt_info.json").read_text())
        kp = json.loads((scene / "scene_kpts.json").read_text())
        assert set(gt) == set(camj) == set(ginfo) == set(kp)
        for im, insts in gt.items():
            assert len(camj[im]["cam_K"]) == 9 and isinstance(camj[im]["depth_scale"], float)
            assert len(ginfo[im]) == len(kp[im]) == len(insts)
            rgb = cv2.imread(str(scene / "rgb" / f"{int(im):06d}.jpg"))
            depth = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (480, 640, 3) and depth.dtype == np.uint16 and depth.shape == (480, 640)
            for j, g in enumerate(insts):
                assert len(g["cam_R_m2c"]) == 9 and len(g["cam_t_m2c"]) == 3 and isinstance(g["obj_id"], int)
                R = np.array(g["cam_R_m2c"]).reshape(3, 3)
                assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
                lo, hi = cfg.poses.distance_mm                              # millimetres, along the ray
                assert lo - 1e-6 <= np.linalg.norm(g["cam_t_m2c"]) <= hi + 1e-6
                assert set(ginfo[im][j]) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid",
                                             "px_count_visib", "visib_fract"}
                m = cv2.imread(str(bop.mask_path(scene, int(im), j)), cv2.IMREAD_GRAYSCALE) > 0
                mv = cv2.imread(str(bop.mask_visib_path(scene, int(im), j)), cv2.IMREAD_GRAYSCALE) > 0
                assert m.sum() == ginfo[im][j]["px_count_all"] and mv.sum() == ginfo[im][j]["px_count_visib"]
                assert not (mv & ~m).any()
                # depth (stored x depth_scale = mm) is set on the visible mask
                d_mm = depth.astype(np.float64) * camj[im]["depth_scale"]
                assert (d_mm[mv] > 300).all()


def test_keypoints_are_projections(dataset):
    root, cfg, _ = dataset
    kp3 = bop.load_keypoints(root / "keypoints.json")
    for rec in bop.load_split(root / "train_render") + bop.load_split(root / "test"):
        for inst in rec.instances:
            rvec, _ = cv2.Rodrigues(inst.R_m2c)
            ref, _ = cv2.projectPoints(kp3[inst.obj_id], rvec, inst.t_m2c, rec.K, None)
            assert np.abs(ref.reshape(-1, 2) - inst.kpts_2d).max() < 1e-6
            assert inst.kpts_2d.shape == (9, 2)


def test_test_split_has_every_object_with_true_occlusion(dataset):
    root, _, _ = dataset
    for rec in bop.load_split(root / "test"):
        assert sorted(i.obj_id for i in rec.instances) == [1, 2]
        masks = [cv2.imread(str(i.mask_visib), cv2.IMREAD_GRAYSCALE) > 0 for i in rec.instances]
        assert not (masks[0] & masks[1]).any()                      # visible masks are disjoint


def test_bop_toolkit_style_reading(dataset):
    """bop_toolkit's inout.load_scene_gt / load_scene_camera convert with np.array(...).reshape((3, 3)) /
    ((3, 1)) and int(im_id): read that way, every split gives the poses, cameras and keypoints that datagen's
    own reader gives, and rotations that are rotations."""
    root, _, _ = dataset
    cam = json.loads((root / "camera.json").read_text())
    K_file = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], np.float64)
    kp3 = bop.load_keypoints(root / "keypoints.json")
    checked = 0
    for split in ("train_render", "test"):
        ours = {(r.scene_id, r.im_id): r for r in bop.load_split(root / split)}
        for scene in bop.list_scenes(root / split):
            raw_gt = json.loads((scene / "scene_gt.json").read_text())
            raw_cam = json.loads((scene / "scene_camera.json").read_text())
            for im, insts in raw_gt.items():
                rec = ours[(int(scene.name), int(im))]
                K = np.array(raw_cam[im]["cam_K"], np.float64).reshape((3, 3))
                assert np.array_equal(K, rec.K) and np.allclose(K, K_file, rtol=0, atol=1e-9)
                assert [g["obj_id"] for g in insts] == [i.obj_id for i in rec.instances]
                for g, inst in zip(insts, rec.instances):
                    R = np.array(g["cam_R_m2c"], np.float64).reshape((3, 3))
                    t = np.array(g["cam_t_m2c"], np.float64).reshape((3, 1))
                    assert np.array_equal(R, inst.R_m2c) and np.array_equal(t[:, 0], inst.t_m2c)
                    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
                    uv, _ = cv2.projectPoints(kp3[g["obj_id"]], cv2.Rodrigues(R)[0], t, K, None)
                    assert np.abs(uv.reshape(-1, 2) - inst.kpts_2d).max() < 1e-6
                    checked += 1
    assert checked == 12 + 2 * 2                                    # 6 rendered x 2 objects, 2 test x 2


def test_shard_plan_covers_every_image_once(tmp_path):
    cfg = small_config(tmp_path, rendered=7, fused=5, test=3)
    seen = set()
    for sh in plan_shards(cfg):
        for k in range(len(sh.im_ids)):
            key = (sh.split, sh.obj_id, sh.first + k)
            assert key not in seen
            seen.add(key)
    assert len(seen) == 7 * 2 + 5 + 3


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "datagen.cli", "-q", *map(str, args)], capture_output=True, text=True)


def _one_line_error(r, needle):
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_non_empty_output_needs_resume_or_overwrite(tmp_path):
    p = small_pipeline(tmp_path, rendered=2, test=0)
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    r = _cli("generate", p, "--out", out)
    _one_line_error(r, "not empty")
    assert sorted(x.name for x in out.iterdir()) == ["keep.txt"]
    r = _cli("generate", p, "--out", out, "--overwrite")          # not a dataset of ours: left alone
    _one_line_error(r, "--overwrite refused")
    assert sorted(x.name for x in out.iterdir()) == ["keep.txt"]


def test_missing_mesh_is_one_line_and_writes_nothing(tmp_path):
    objs = [{"id": 1, "mesh": str(tmp_path / "nope.ply"), "units": "mm"}]
    p = small_pipeline(tmp_path, objects=objs)
    r = _cli("generate", p, "--out", tmp_path / "o")
    _one_line_error(r, "nope.ply")
    assert not (tmp_path / "o").exists()


def test_empty_background_folder(tmp_path):
    (tmp_path / "bg").mkdir()
    p = small_pipeline(tmp_path, backgrounds={"source": str(tmp_path / "bg")})
    r = _cli("generate", p, "--out", tmp_path / "o")
    _one_line_error(r, "bg")
    assert not (tmp_path / "o").exists()


def test_unknown_platform(tmp_path):
    p = small_pipeline(tmp_path, render={"platform": "vulkan"})
    r = _cli("generate", p, "--out", tmp_path / "o")
    _one_line_error(r, "render.platform")


def test_unknown_object_flag(tmp_path):
    p = small_pipeline(tmp_path)
    r = _cli("generate", p, "--out", tmp_path / "o", "--objects", "9")
    _one_line_error(r, "unknown object id")


def test_resume_refuses_other_config(tmp_path):
    cfg = small_config(tmp_path, rendered=2, test=0)
    generate(cfg, out=tmp_path / "o", progress=False)
    cfg2 = small_config(tmp_path, rendered=2, test=0, poses={"distance_mm": [600.0, 700.0]}, name="q.yaml")
    with pytest.raises(GenerationError, match="poses.distance_mm"):
        generate(cfg2, out=tmp_path / "o", resume=True, progress=False)
    s = generate(cfg, out=tmp_path / "o", resume=True, progress=False)    # same config: nothing to do
    assert s["written"] == 0 and s["already_done"] == 4


def test_keypoints_command(tmp_path):
    r = _cli("keypoints", OBJECTS[0]["mesh"], "--json", "--units", "mm")
    assert r.returncode == 0, r.stderr
    kp = json.loads(r.stdout)
    assert len(kp["fps"]) == 8 and len(kp["center"]) == 3 and kp["units"] == "mm"
    r = _cli("keypoints", tmp_path / "missing.obj")
    _one_line_error(r, "missing.obj")


def test_inspect_command(dataset, tmp_path):
    root, _, _ = dataset
    r = _cli("inspect", root, "--sheet", tmp_path / "sheet.png", "--samples", "4")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["splits"]["train_render"]["images"] == 12
    assert sum(rep["splits"]["train_render"]["azimuth_hist_deg"]["bins"]) == 12
    assert 0 < rep["splits"]["train_render"]["keypoints_in_image"] <= 1
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet is not None and sheet.shape[1] == 4 * 320
    _one_line_error(_cli("inspect", tmp_path), "not a dataset")
