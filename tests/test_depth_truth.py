"""What a BOP user reads back from a generated dataset agrees with the posed model, read the way bop_toolkit
reads it: depth = depth/*.png x scene_camera.json's depth_scale (mm), cam_K, cam_R_m2c / cam_t_m2c, the
model of models/obj_*.ply. The reference is tests/raster_reference.py (a numpy z-buffer of that PLY at the
pixel centres, no OpenGL), for every split that writes depth (train_render, test, val: fused images have none).

Two datasets: objects at 0.5-1.1 m (depth stored in 0.1 mm units) and at 6.7-7.2 m, where the 16-bit PNG
cannot hold 0.1 mm units and the writer switches to 1 mm (depth_scale 1.0). Either way a depth_scale that
does not match the PNG's units puts the depth 10 times off.

Also checked against the same reference: the masks (full and visible), the numbers of scene_gt_info.json
(pixel counts, visible fraction, boxes) and of models_info.json (extent and diameter of the PLY's vertices).
"""
import json

import cv2
import numpy as np
import pytest
import trimesh
from gen_fixture import small_config
from raster_reference import project, rasterize
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from datagen.render.renderer import DEFAULT_ZFAR_MM, DEFAULT_ZNEAR_MM
from datagen.run.generate import generate

pytestmark = pytest.mark.gl

W, H = 160, 120
NEAR_CAM = {"width": W, "height": H, "K": [[143.1, 0.0, 81.3], [0.0, 143.4, 60.5], [0.0, 0.0, 1.0]]}
FAR_CAM = {"width": W, "height": H, "K": [[2000.0, 0.0, 79.5], [0.0, 2000.0, 59.5], [0.0, 0.0, 1.0]]}
CASES = {
    # name: (camera, poses, expected depth_scale, splits, images per split)
    "near": (NEAR_CAM, {"distance_mm": [500.0, 1100.0]}, 0.1, {"train_render": 4, "test": 1, "val": 1}),
    "far": (FAR_CAM, {"distance_mm": [6700.0, 7200.0]}, 1.0, {"train_render": 2, "test": 1}),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def dataset(request, tmp_path_factory):
    cam, poses, scale, splits = CASES[request.param]
    tmp = tmp_path_factory.mktemp(request.param)
    cfg = small_config(tmp, rendered=splits["train_render"] // 2, test=splits.get("test", 0),
                       val=splits.get("val", 0), camera=cam, poses=poses)
    generate(cfg, out=tmp / "d", progress=False)
    return tmp / "d", cam, scale, splits


def _depth_step_mm(z):
    """Resolution of the renderer's 24-bit depth buffer at depth z (mm): dz = z^2 (f - n) / (n f 2^24)."""
    n, f = DEFAULT_ZNEAR_MM, DEFAULT_ZFAR_MM
    return z * z * (f - n) / (n * f * 2 ** 24)


def _bbox(mask):
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_depth_masks_and_gt_info_match_the_posed_model(dataset):
    root, cam, scale, splits = dataset
    meshes = {int(p.stem[4:]): trimesh.load(p, process=False) for p in sorted((root / "models").glob("obj_*.ply"))}
    camera = json.loads((root / "camera.json").read_text())
    K_cfg = np.asarray(cam["K"], np.float64)
    assert [camera[k] for k in ("fx", "fy", "cx", "cy")] == [K_cfg[0, 0], K_cfg[1, 1], K_cfg[0, 2], K_cfg[1, 2]]
    assert (camera["width"], camera["height"]) == (W, H)
    if scale == 0.1:
        assert camera["depth_scale"] == 0.1        # (beyond 6.5 m only scene_camera.json says 1.0)
    with_depth = sorted(p.parent.parent.name for p in root.glob("*/*/depth"))
    assert set(with_depth) == set(splits)                       # every split that writes depth is checked
    checked = {}
    for split in splits:
        for scene in sorted((root / split).iterdir()):
            gt = json.loads((scene / "scene_gt.json").read_text())
            sc = json.loads((scene / "scene_camera.json").read_text())
            info = json.loads((scene / "scene_gt_info.json").read_text())
            for im, insts in gt.items():
                K = np.asarray(sc[im]["cam_K"], np.float64).reshape(3, 3)
                assert np.array_equal(K, K_cfg)
                png = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
                assert png.dtype == np.uint16 and png.shape == (H, W)
                depth = png.astype(np.float64) * sc[im]["depth_scale"]             # as bop_toolkit reads it
                refs = []
                for g in insts:
                    m = meshes[g["obj_id"]]
                    R = np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3)
                    t = np.asarray(g["cam_t_m2c"], np.float64)
                    mask, z = rasterize(m.vertices, m.faces, R, t, K, W, H)
                    refs.append((mask, z, project(m.vertices, R, t, K)[0]))
                zs = np.stack([np.where(mk, z, np.inf) for mk, z, _ in refs])
                nearest, owner = zs.min(0), zs.argmin(0)
                drawn = np.isfinite(nearest)
                # depth is set exactly where some object is (0: no data), to a pixel of the silhouettes
                assert (drawn ^ (depth > 0)).sum() <= 2 + 0.01 * drawn.sum()
                both = drawn & (depth > 0)
                err = np.abs(depth[both] - nearest[both])
                # quantisation to the PNG's step plus the depth buffer's resolution, at 99% of the pixels
                # (the rest: silhouette and occlusion edges); measured: near 0.055 mm, far 0.77 mm
                tol = scale / 2 + 2 * _depth_step_mm(nearest[both]) + 0.01
                within = float(np.mean(err <= tol))
                assert within >= 0.99, (split, im, within, np.percentile(err, [50, 99, 100]))
                assert np.median(err) <= scale / 2, (split, im, np.median(err))
                assert sc[im]["depth_scale"] == scale                   # 0.1 mm units, 1 mm beyond 6.5 m
                for j, (mask, _, uv) in enumerate(refs):
                    full = cv2.imread(str(scene / "mask" / f"{int(im):06d}_{j:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
                    vis = cv2.imread(str(scene / "mask_visib" / f"{int(im):06d}_{j:06d}.png"),
                                     cv2.IMREAD_GRAYSCALE) > 0
                    assert mask.sum() > 100
                    assert _iou(full, mask) >= 0.97, (split, im, j, _iou(full, mask))
                    ref_vis = drawn & (owner == j)
                    assert _iou(vis, ref_vis) >= 0.95 or (vis ^ ref_vis).sum() <= 6
                    e = info[im][j]
                    assert e["px_count_all"] == full.sum() and e["px_count_visib"] == vis.sum()
                    assert e["px_count_valid"] == (full & (png > 0)).sum()
                    assert e["visib_fract"] == pytest.approx(vis.sum() / full.sum(), abs=1e-12)
                    assert e["bbox_visib"] == _bbox(vis)
                    # the whole projected model (not clipped): from its vertices' extreme projections
                    lo, hi = uv.min(0), uv.max(0)
                    x, y, w, h = e["bbox_obj"]
                    assert abs(x - lo[0]) <= 1 and abs(y - lo[1]) <= 1
                    assert abs(x + w - 1 - hi[0]) <= 1 and abs(y + h - 1 - hi[1]) <= 1
                checked[split] = checked.get(split, 0) + 1
    assert checked == splits


def test_models_info_is_the_extent_and_diameter_of_the_model_file(dataset):
    root = dataset[0]
    info = json.loads((root / "models" / "models_info.json").read_text())
    for p in sorted((root / "models").glob("obj_*.ply")):
        v = np.asarray(trimesh.load(p, process=False).vertices, np.float64)
        e = info[str(int(p.stem[4:]))]
        hull = v[ConvexHull(v).vertices]
        assert e["diameter"] == pytest.approx(pdist(hull).max(), abs=1e-3)
        for i, a in enumerate("xyz"):
            assert e[f"min_{a}"] == pytest.approx(v[:, i].min(), abs=1e-3)
            assert e[f"size_{a}"] == pytest.approx(v[:, i].max() - v[:, i].min(), abs=1e-3)
