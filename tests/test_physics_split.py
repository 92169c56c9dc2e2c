"""The physics split (train_physics; test / val with kind: physics), checked from what a BOP user reads back: the
written poses, cam_R_w2c / cam_t_w2c and the models' PLY files, never the simulator's own report.

- At rest and apart: every object has the same world pose in every view of its scene; it rests on the plane
  (lowest vertex within 2 mm) or on another object (within 4 mm: the simulator's bodies are convex
  decompositions, each within about 1.5 mm of its mesh); no pair overlaps deeper than 2 mm
  (tests/physics_reference.py: winding numbers and point-triangle distances).
- Masks and depth against tests/raster_reference.py (a numpy z-buffer of the PLYs) with the ground plane as an
  occluder computed from the camera pose (the ray's intersection with z = 0): full and visible masks pixel-exact
  but for at most 2 pixels (centres on a triangle's edge; at least 3 in 4 masks exact), depth to the tolerances of
  tests/test_depth_truth.py; the depth where no object is drawn is the plane's.
- The same bytes with 1 and 2 workers and after kill -9 + --resume (scene_physics.json's ``wall_s``, a timing,
  aside); distractors have no scene_gt row and occlude; bad settings are one-line errors; test / val of kind
  physics; inspect, export-pvnet, --overwrite's names and innovcnn's PoseDataset read the split.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import yaml
from gen_fixture import SMALL_CAM, one_line_error, small_pipeline
from physics_reference import penetration_depth, point_triangle_distance, transform
from raster_reference import rasterize

from datagen.config.pipeline import LINEMOD_K, load_pipeline
from datagen.run.generate import generate
from datagen.scene.physics import ENV_COLLISION_CACHE

pytestmark = pytest.mark.gl

CAM = {"width": 320, "height": 240, "K": [[286.2057, 0.0, 162.8806], [0.0, 286.7852, 121.2745], [0.0, 0.0, 1.0]]}
assert abs(CAM["K"][0][0] - LINEMOD_K[0][0] / 2) < 1e-3
PEN_MM, TOUCH_MM = 2.0, 4.0
DROP = {"count": 18, "views": 3, "objects_per_scene": 3, "area_mm": 250.0, "distractors": {"count": [0, 0]},
        "camera": {"distance_mm": [550.0, 750.0]}}
CLUTTER = {"count": 12, "views": 4, "area_mm": 220.0, "distractors": {"count": [5, 7], "size_mm": [60.0, 120.0]},
           "camera": {"distance_mm": [550.0, 750.0], "elevation_deg": [15.0, 40.0]}}
KINDS = {"views": 3, "placement": "on_surface", "area_mm": 320.0, "distractors": {"count": [1, 2]},
         "bin": {"enable": True, "size_mm": [360.0, 340.0], "height_mm": 60.0}}


@pytest.fixture(scope="module", autouse=True)
def collision_cache(tmp_path_factory):
    """The objects' convex decompositions made once for the module (each dataset copies them)."""
    old = os.environ.get(ENV_COLLISION_CACHE)
    os.environ[ENV_COLLISION_CACHE] = str(tmp_path_factory.mktemp("collision"))
    yield
    if old is None:
        os.environ.pop(ENV_COLLISION_CACHE)
    else:
        os.environ[ENV_COLLISION_CACHE] = old


def _pipeline(tmp: Path, name: str, physics: dict, workers: int = 1, camera=CAM, test=None, val=None) -> Path:
    """A pipeline of objects 1 and 2 with the ``train_physics`` section ``physics`` (and ``test`` / ``val``
    sections), no other split."""
    p = small_pipeline(tmp, rendered=0, test=0, name=name, camera=camera, train_physics=physics,
                       generate={"workers": workers, "scene_size": 4, "shard_size": 2})
    data = yaml.safe_load(p.read_text())
    data.update({k: v for k, v in (("test", test), ("val", val)) if v is not None})
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("physics_split")


@pytest.fixture(scope="module")
def drop(work):
    """Two objects, three drawn with repeats per scene, dropped without distractors, one worker."""
    cfg = load_pipeline(_pipeline(work, "drop.yaml", DROP))
    generate(cfg, out=work / "drop", progress=False)
    return work / "drop"


@pytest.fixture(scope="module")
def clutter(work):
    cfg = load_pipeline(_pipeline(work, "clutter.yaml", CLUTTER))
    generate(cfg, out=work / "clutter", progress=False)
    return work / "clutter"


def _models(root: Path) -> dict:
    return {int(p.stem[4:]): trimesh.load(p, process=False) for p in sorted((root / "models").glob("obj_*.ply"))}


def _views(scene: Path):
    """Per image: (im_id, K, R_w2c, t_w2c, [(obj_id, R_m2c, t_m2c)], depth mm) as written."""
    gt = json.loads((scene / "scene_gt.json").read_text())
    cam = json.loads((scene / "scene_camera.json").read_text())
    for im in sorted(gt, key=int):
        c = cam[im]
        png = cv2.imread(str(scene / "depth" / f"{int(im):06d}.png"), cv2.IMREAD_UNCHANGED)
        insts = [(g["obj_id"], np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"])) for g in gt[im]]
        yield (int(im), np.reshape(c["cam_K"], (3, 3)), np.reshape(c["cam_R_w2c"], (3, 3)), np.asarray(c["cam_t_w2c"]),
               insts, png.astype(np.float64) * c["depth_scale"])


def _reference_views(root: Path, models: dict):
    """Per view of every physics scene under ``root``: (scene, im_id, instances, depth mm, [(mask, z)] of each
    object rasterised alone, zs (n + 1, H, W) the objects' and the plane's camera z, inf where absent, and the
    written full and visible masks (each a list of (H, W) bool))."""
    W, H = CAM["width"], CAM["height"]
    for scene in sorted((root / "train_physics").iterdir()):
        for im, K, R_w2c, t_w2c, insts, depth in _views(scene):
            refs = [rasterize(models[o].vertices, models[o].faces, R, t, K, W, H) for o, R, t in insts]
            zs = np.stack([np.where(m, z, np.inf) for m, z in refs] + [_plane_depth(K, R_w2c, t_w2c, W, H)])
            full, vis = ([cv2.imread(str(scene / kind / f"{im:06d}_{j:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
                          for j in range(len(insts))] for kind in ("mask", "mask_visib"))
            yield scene, im, insts, depth, refs, zs, full, vis


def _world(R_w2c, t_w2c, R_m2c, t_m2c):
    return R_w2c.T @ R_m2c, R_w2c.T @ (t_m2c - t_w2c)


PLANE_HALF_MM = 1500.0       # the rendered plane: a square of side 2 x max(1500, 2 x the largest camera distance)


def _plane_depth(K, R_w2c, t_w2c, W, H, half=PLANE_HALF_MM) -> np.ndarray:
    """Camera z (mm) of the ground plane (z = 0, |x|, |y| <= half) at every pixel centre (inf where the ray
    misses it)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))    # (3, N), z = 1
    C = -R_w2c.T @ t_w2c
    D = R_w2c.T @ d
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -C[2] / D[2]
    hit = C[:, None] + s * D
    on = (s > 0) & (np.abs(hit[0]) <= half) & (np.abs(hit[1]) <= half)
    return np.where(on, s, np.inf).reshape(H, W)


def _depth_step_mm(z):
    """The renderer's 24-bit depth-buffer resolution at depth z (mm), znear 10 mm, zfar 10 m."""
    return z * z * (10000.0 - 10.0) / (10.0 * 10000.0 * 2 ** 24)


def _gap(v: np.ndarray, other: np.ndarray, faces: np.ndarray) -> float:
    """The distance (mm) from the points ``v`` (N, 3) to the surface of a posed mesh (its vertices ``other``):
    exact point-triangle distances for the points and triangles near each other (within 12 mm)."""
    from scipy.spatial import cKDTree
    near = cKDTree(other).query(v, distance_upper_bound=12.0)[0]
    if not np.isfinite(near).any():
        return float(cKDTree(other).query(v)[0].min())
    pts = v[np.isfinite(near)]
    tris = other[faces]
    close = cKDTree(pts).query(tris.mean(1), distance_upper_bound=15.0)[0]
    return float(point_triangle_distance(pts, tris[np.isfinite(close)]).min())


def _supported_and_apart(world: list, models: dict) -> None:
    """world: [(obj_id, R_m2w, t_m2w)] of one scene: every object on the plane (lowest vertex within 2 mm) or
    touching another (the meshes within 4 mm: two convex decompositions, each within about 1.5 mm of its
    mesh), none into the plane or another deeper than 2 mm."""
    pts = [transform(models[o].vertices, R, t) for o, R, t in world]
    for k, (o, R, t) in enumerate(world):
        v = pts[k]
        assert v[:, 2].min() > -PEN_MM, (o, v[:, 2].min())                      # not into the plane
        gaps = [_gap(v, pts[j], models[world[j][0]].faces) for j in range(len(world)) if j != k]
        assert v[:, 2].min() < PEN_MM or min(gaps, default=np.inf) < TOUCH_MM, (o, v[:, 2].min(), gaps)
        for j in range(len(world)):
            if j != k:
                d = penetration_depth(models[world[j][0]].vertices, models[world[j][0]].faces, world[j][1:],
                                      models[o].vertices, (R, t))
                assert d < PEN_MM, (k, j, d)


def test_objects_rest_in_one_world_pose_per_scene_without_overlap(drop):
    models = _models(drop)
    scenes = sorted((drop / "train_physics").iterdir())
    assert [s.name for s in scenes] == [f"{i:06d}" for i in range(6)]             # 18 images, 3 a scene
    repeats = 0
    for scene in scenes:
        rec = json.loads((scene / "scene_physics.json").read_text())
        assert rec["at_rest"] and rec["penetration_mm"] <= 2.0 and rec["attempts"] >= 1, rec
        first = None
        for _, _, R_w2c, t_w2c, insts, _ in _views(scene):
            assert np.allclose(R_w2c @ R_w2c.T, np.eye(3), atol=1e-12) and np.linalg.det(R_w2c) > 0
            world = [(o, *_world(R_w2c, t_w2c, R, t)) for o, R, t in insts]
            assert [w[0] for w in world] == rec["objects"] and len(world) == 3
            if first is None:
                first = world
                continue
            for (o1, R1, t1), (o2, R2, t2) in zip(first, world):                   # one world, every view
                assert o1 == o2 and np.allclose(R1, R2, atol=1e-9) and np.allclose(t1, t2, atol=1e-6)
        repeats += len(set(rec["objects"])) < 3
        _supported_and_apart(first, models)
    assert repeats == len(scenes)                                  # 2 objects, 3 draws: one drawn twice


def test_masks_and_depth_match_a_reference_with_the_plane(drop):
    models = _models(drop)
    W, H = CAM["width"], CAM["height"]
    n = 0
    exact = 0
    for scene, im, _insts, depth, refs, zs, fulls, viss in _reference_views(drop, models):
        info = json.loads((scene / "scene_gt_info.json").read_text())
        owner, nearest = zs.argmin(0), zs.min(0)
        # depth: the nearest of the objects and the plane, everywhere the plane or an object is
        both = np.isfinite(nearest) & (depth > 0)
        assert (np.isfinite(nearest) ^ (depth > 0)).sum() <= 2 + 0.01 * W * H
        err = np.abs(depth[both] - nearest[both])
        tol = 0.05 + 2 * _depth_step_mm(nearest[both]) + 0.01           # the PNG's 0.1 mm, the depth buffer
        assert np.mean(err <= tol) >= 0.98 and np.median(err) <= 0.05, np.percentile(err, [50, 98, 100])
        for j, ((mask, _), full, vis) in enumerate(zip(refs, fulls, viss)):
            ref_vis = (owner == j) & np.isfinite(nearest)
            assert mask.sum() > 300
            # pixel-exact but for pixel centres on a triangle's edge, where GL and the reference may differ
            assert (full ^ mask).sum() <= 2 and (vis ^ ref_vis).sum() <= 2, ((full ^ mask).sum(), (vis ^ ref_vis).sum())
            exact += int(not (full ^ mask).any() and not (vis ^ ref_vis).any())
            e = info[str(im)][j]
            assert e["px_count_all"] == full.sum() and e["px_count_visib"] == vis.sum()
            n += 1
    assert n == 18 * 3 and exact >= 0.75 * n, exact


def _files(root: Path) -> dict:
    """{relative path: content} of a dataset, dataset.yaml left out and scene_physics.json without its timing."""
    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.name == "dataset.yaml":
            continue
        data = p.read_bytes()
        if p.name == "scene_physics.json":
            rec = json.loads(data)
            assert isinstance(rec.pop("wall_s"), float)
            data = json.dumps(rec, sort_keys=True).encode()
        out[p.relative_to(root).as_posix()] = data
    return out


def test_two_workers_and_kill_9_then_resume_give_the_same_bytes(drop, work):
    ref = _files(drop)
    assert any(k.startswith("models/collision/obj_000001_") for k in ref)          # cached with the dataset
    cfg = load_pipeline(_pipeline(work, "drop2.yaml", DROP, workers=2))
    generate(cfg, out=work / "drop2", progress=False)
    assert _files(work / "drop2") == ref
    p = _pipeline(work, "kill.yaml", DROP, workers=2)
    out = work / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "datagen.cli", "-q", "generate", str(p), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if list(out.glob("train_physics/.*.tmp/.done_*.json")) or list(out.glob("train_physics/[0-9]*")):
                break
            time.sleep(0.005)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        os.killpg(proc.pid, signal.SIGKILL)                     # the run and its workers
        proc.wait()
        assert len(list(out.glob("train_physics/[0-9]*/scene_gt.json"))) < 6, "killed too late to test resume"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    time.sleep(0.5)
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "-q", "generate", str(p), "--out", str(out), "--resume"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _files(out) == ref


def test_distractors_have_no_rows_and_occlude(clutter):
    models = _models(clutter)
    occluded = 0
    for scene, _im, insts, depth, refs, zs, fulls, viss in _reference_views(clutter, models):
        rec = json.loads((scene / "scene_physics.json").read_text())
        assert 5 <= rec["distractors"] <= 7 and rec["objects"] == [1, 2]
        assert [o for o, _, _ in insts] == [1, 2]                               # no row for a distractor
        for j, ((mask, z), full, vis) in enumerate(zip(refs, fulls, viss)):
            assert not (vis & ~full).any()
            # visible among the objects and the plane, hidden in the image by something nearer: a distractor
            hidden = (zs.argmin(0) == j) & ~vis & (depth > 0) & (depth < np.where(mask, z, 0) - 1.0)
            occluded += hidden.sum() > 20 and vis.sum() < full.sum()
    assert occluded >= 1


def test_physics_test_and_val_splits_inspect_export_and_load(work, clutter, run):
    from datagen.bop.layout import remove_datagen_entries
    from datagen.run.dataset_files import DATASET
    from innovcnn.data.dataset import PoseDataset
    p = _pipeline(work, "kinds.yaml", KINDS, camera=SMALL_CAM, test={"count": 6, "kind": "physics"},
                  val={"count": 3, "kind": "physics"})
    out = work / "kinds"
    assert run("generate", p, "--out", out)[0] == 0
    assert sorted(s.name for s in (out / "test").iterdir()) == ["000000", "000001"]
    for split, n in (("test", 6), ("val", 3)):
        recs = [json.loads(f.read_text()) for f in sorted((out / split).glob("*/scene_physics.json"))]
        assert len(recs) == -(-n // 3) and all(r["placement"] == "on_surface" and r["at_rest"] for r in recs)
        cams = json.loads((out / split / "000000" / "scene_camera.json").read_text())
        assert all("cam_R_w2c" in c and "cam_t_w2c" in c for c in cams.values())
    assert (out / "test/000000/rgb/000000.jpg").read_bytes() != (out / "val/000000/rgb/000000.jpg").read_bytes()
    models = _models(out)
    for scene in sorted((out / "test").iterdir()):
        _, _, R_w2c, t_w2c, insts, _ = next(_views(scene))
        world = [(o, *_world(R_w2c, t_w2c, R, t)) for o, R, t in insts]
        for o, R, t in world:                                        # on the plane, inside the bin's walls
            v = transform(models[o].vertices, R, t)
            assert abs(v[:, 2].min()) < 1e-3 and np.abs(v[:, 0]).max() < 180 and np.abs(v[:, 1]).max() < 170
        _supported_and_apart(world, models)
    rc, stdout, _ = run("inspect", out, "--verify", "--out", work / "sheet_kinds")
    assert rc == 0 and json.loads(stdout)["problems"] == []
    rep = json.loads(run("inspect", clutter, "--verify", "--out", work / "sheet_clutter")[1])
    assert rep["problems"] == [] and rep["splits"]["train_physics"]["images"] == 12
    assert (work / "sheet_clutter" / "inspect.png").is_file()
    rc, stdout, err = run("export-pvnet", clutter, "--object", 1, "--out", work / "pvnet")
    assert rc == 0, err
    assert len(list((work / "pvnet" / "rgb").glob("*.jpg"))) == 12
    ds = PoseDataset(out, splits=("test",), obj_id=2, out_hw=(48, 64), augment=None)
    assert len(ds) > 0 and tuple(ds[0]["img"].shape) == (3, 48, 64)
    assert remove_datagen_entries(out, DATASET) == []          # --overwrite knows every name the split writes
    assert not any(out.iterdir())


@pytest.mark.parametrize("section, needles", [
    ({"count": -1}, ["'train_physics.count'", ">= 0"]),
    ({"count": 4, "views": 0}, ["'train_physics.views'", ">= 1"]),
    ({"count": 4, "distractors": {"count": [-1, 2]}}, ["'train_physics.distractors.count'"]),
    ({"count": 4, "placement": "fall"}, ["'train_physics.placement'", "drop, on_surface"]),
    ({"count": 4, "upright": True}, ["'train_physics.upright'", "on_surface"]),
    ({"count": 4, "camera": {"elevation_deg": [-10, 40]}}, ["'train_physics.camera.elevation_deg'"]),
    ({"count": 4, "bin": {"enable": True, "size_mm": [100, 400]}}, ["'train_physics.bin.size_mm'", "sphere of"]),
])
def test_bad_physics_settings_are_one_line_errors(tmp_path, run, section, needles):
    p = _pipeline(tmp_path, "bad.yaml", section)
    one_line_error(run("generate", p, "--out", tmp_path / "o"), *needles)
    assert not (tmp_path / "o").exists()                         # refused before anything is written


def test_a_dataset_made_before_test_kind_existed_resumes(tmp_path, run):
    """dataset.yaml of an older datagen has no test.kind, no train_physics and no train_fuse.mesh_distractors:
    a resume takes them at their defaults (the test split is then made as before)."""
    p = small_pipeline(tmp_path, rendered=0, test=2, camera=SMALL_CAM)
    assert run("generate", p)[0] == 0
    meta_file = tmp_path / "out" / "dataset.yaml"
    meta = yaml.safe_load(meta_file.read_text())
    del meta["config"]["test"]["kind"], meta["config"]["val"]["kind"], meta["config"]["train_physics"]
    del meta["config"]["train_fuse"]["mesh_distractors"]
    meta_file.write_text(yaml.safe_dump(meta))
    assert run("generate", p, "--resume")[0] == 0
