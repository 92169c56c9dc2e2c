"""``datagen inspect DIR``: counts, pose coverage, visible fractions, keypoints in view, a contact sheet; and
what is missing or broken.

Pose coverage is the camera's viewing direction in the object frame, c = -R_m2c^T t_m2c, as azimuth
atan2(c_y, c_x) and elevation asin(c_z / |c|), in degrees.

Completeness, against ``dataset.yaml`` (what the run was asked to make): every object's model and keypoints,
every split of the registry (:mod:`datagen.config.splits`) with a non-zero count, that count of images of every
object in a per-object split (``train_render``) and in all in the others, and no unfinished (temporary) scene;
a physics scene's ``scene_physics.json`` (datagen.bop.integrity).
Damage, in every finished scene (datagen.bop.integrity): each image's files exist, are not empty and end as their
format ends; with ``verify`` every file is decoded too.
The report lists each problem in ``problems``; the command exits 1 when there is any.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..bop import format as bop
from ..bop.files import atomic_write_bytes
from ..bop.integrity import check_scene
from ..config.splits import PHYSICS, SPLITS, Split
from ..errors import DatagenError
from ..geometry import project_points
from ..scene.backgrounds import image_size

log = logging.getLogger(__name__)

__all__ = ["inspect_dataset", "InspectError", "box_corners", "draw_box", "SHEET_NAME"]

SHEET_NAME = "inspect.png"
_COLORS = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
           (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]


class InspectError(DatagenError, ValueError):
    """The folder is not a dataset written by datagen (or holds no images)."""


def box_corners(info: dict) -> np.ndarray:
    """(8, 3) corners of the model's bounding box (mm) from a models_info entry."""
    mn = np.array([info["min_x"], info["min_y"], info["min_z"]], np.float64)
    sz = np.array([info["size_x"], info["size_y"], info["size_z"]], np.float64)
    return np.array([mn + sz * np.array([i, j, k]) for i in (0, 1) for j in (0, 1) for k in (0, 1)])


_EDGES = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6), (5, 7), (6, 7)]


def draw_box(img: np.ndarray, corners_2d: np.ndarray, color, thickness: int = 1) -> np.ndarray:
    """Draw the 12 edges of a projected 3D box (corners in :func:`box_corners` order) in place."""
    pts = np.round(corners_2d).astype(np.int64)
    for a, b in _EDGES:
        cv2.line(img, tuple(int(v) for v in pts[a]), tuple(int(v) for v in pts[b]), color, thickness, cv2.LINE_AA)
    return img


def _histogram(values: np.ndarray, lo: float, hi: float, bins: int) -> list[int]:
    h, _ = np.histogram(values, bins=bins, range=(lo, hi))
    return [int(v) for v in h]


def _expected(root: Path, problems: list) -> dict | None:
    """What dataset.yaml says the dataset holds: {"objects": [ids], split: count, ...}; None (and a problem
    when the file is there but unusable) without it."""
    from ..bop.runlock import GenerationError
    from ..run.dataset_files import read_dataset_yaml
    if not (root / "dataset.yaml").exists():
        return None
    try:
        meta = read_dataset_yaml(root)
    except GenerationError as exc:
        problems.append(str(exc))
        return None
    cfg = meta["config"]
    try:
        exp: dict[str, Any] = {"objects": sorted(int(o["id"]) for o in cfg.get("objects") or [])}
        for split in SPLITS:
            exp[split] = int((cfg.get(split) or {}).get("count", 0))
        exp["physics_splits"] = [n for n, s in SPLITS.items()
                                 if s.physics or (cfg.get(n) or {}).get("kind") == PHYSICS]
    except (KeyError, TypeError, ValueError) as exc:
        problems.append(f"{root / 'dataset.yaml'}: its config is malformed ({exc})")
        return None
    return exp


def _split_stats(recs: list, W: int, H: int) -> dict:
    az: list[float] = []
    el: list[float] = []
    vis_list: list[float] = []
    inside, total_k = 0, 0
    per_obj: dict[int, int] = {}
    for r in recs:
        for inst in r.instances:
            per_obj[inst.obj_id] = per_obj.get(inst.obj_id, 0) + 1
            c = -inst.R_m2c.T @ inst.t_m2c
            az.append(np.degrees(np.arctan2(c[1], c[0])))
            el.append(np.degrees(np.arcsin(np.clip(c[2] / max(np.linalg.norm(c), 1e-12), -1, 1))))
            if "visib_fract" in inst.info:
                vis_list.append(inst.info["visib_fract"])
            if inst.kpts_2d is not None:
                k = inst.kpts_2d
                inside += int(((k[:, 0] >= -0.5) & (k[:, 0] < W - 0.5) & (k[:, 1] >= -0.5) &
                               (k[:, 1] < H - 0.5)).sum())
                total_k += len(k)
    vis = np.asarray(vis_list, np.float64)
    return {
        "images": len(recs), "instances": int(sum(per_obj.values())),
        "instances_per_object": {str(k): v for k, v in sorted(per_obj.items())},
        "azimuth_hist_deg": {"range": [-180, 180], "bins": _histogram(np.asarray(az), -180, 180, 12)},
        "elevation_hist_deg": {"range": [-90, 90], "bins": _histogram(np.asarray(el), -90, 90, 6)},
        "visib_fract": ({"mean": round(float(vis.mean()), 4), "min": round(float(vis.min()), 4),
                         "p10": round(float(np.percentile(vis, 10)), 4),
                         "below_0.5": int((vis < 0.5).sum())} if vis.size else None),
        "keypoints_in_image": round(inside / total_k, 4) if total_k else None,
    }


def inspect_dataset(root: str | Path, sheet: str | Path | None = None, samples: int = 16, seed: int = 0,
                    verify: bool = False) -> dict:
    """Summarise a dataset, check it against its ``dataset.yaml`` and for damaged files (``verify``: decode
    every file), and write a contact sheet PNG of ``samples`` intact images (default ``root/inspect.png``;
    none when ``samples`` is 0). Returns the report: {"dataset", "objects", "expected", "verified",
    "splits": {split: stats}, "problems": [one line each], "contact_sheet": path or None}."""
    root = Path(root)
    problems: list[str] = []
    expected = _expected(root, problems)
    ours = (root / "dataset.yaml").exists()
    info = _load_info(root, ours, problems)
    kpts = _load_kpts(root, ours, problems)
    size = _camera_size(root, ours, problems)
    _check_expected_objects(root, expected, info, kpts, problems)

    report: dict = {"dataset": str(root), "objects": sorted(info), "expected": expected, "verified": bool(verify),
                    "splits": {}}
    all_records: list = []
    for split, spec in SPLITS.items():
        stats = _inspect_split(root, split, spec, expected, size, ours, verify, problems, all_records)
        if stats is not None:
            report["splits"][split] = stats
    if not all_records and not ours:
        raise InspectError(f"{root}: no images in any of {', '.join(SPLITS)}")
    report["problems"] = problems
    report["contact_sheet"] = None
    if all_records and samples > 0:
        sheet = Path(sheet) if sheet else root / SHEET_NAME
        write_contact_sheet(all_records, info, kpts, sheet, samples, seed)
        report["contact_sheet"] = str(sheet)
    return report


def _load_info(root: Path, ours: bool, problems: list) -> dict:
    """models/models_info.json ({} and a problem when missing or unreadable); InspectError when it is missing
    from a folder without dataset.yaml."""
    info_file = root / "models" / "models_info.json"
    if not info_file.is_file() and not ours:
        raise InspectError(f"{root}: not a dataset (no models/models_info.json)")
    info: dict = {}
    if info_file.is_file():
        try:
            info = bop.load_models_info(info_file)
        except bop.BopError as exc:
            problems.append(str(exc))
    else:
        problems.append(f"{info_file.relative_to(root)}: missing")
    return info


def _load_kpts(root: Path, ours: bool, problems: list) -> dict:
    """keypoints.json ({} and a problem when unreadable, or missing from a dataset with dataset.yaml)."""
    kpts: dict = {}
    kp_file = root / "keypoints.json"
    if kp_file.is_file():
        try:
            kpts = bop.load_keypoints(kp_file)
        except bop.BopError as exc:
            problems.append(str(exc))
    elif ours:
        problems.append("keypoints.json: missing")
    return kpts


def _camera_size(root: Path, ours: bool, problems: list) -> tuple[int, int] | None:
    """(width, height) from camera.json; None without it (a problem only in a dataset with dataset.yaml)."""
    try:
        c = bop.load_camera(root / "camera.json")
        return (c["width"], c["height"])
    except bop.BopError as exc:
        if ours:
            problems.append(str(exc))
    return None


def _check_expected_objects(root: Path, expected: dict | None, info: dict, kpts: dict, problems: list) -> None:
    """Every object of dataset.yaml has its model, its models_info entry and its keypoints."""
    for oid in (expected or {}).get("objects", []):
        if not (root / "models" / f"obj_{oid:06d}.ply").is_file():
            problems.append(f"models/obj_{oid:06d}.ply: missing (object {oid} of dataset.yaml)")
        if info and oid not in info:
            problems.append(f"models/models_info.json: no entry for object {oid} of dataset.yaml")
        if kpts and oid not in kpts:
            problems.append(f"keypoints.json: no entry for object {oid} of dataset.yaml")


def _inspect_split(root: Path, split: str, spec: Split, expected: dict | None, size: tuple[int, int] | None,
                   ours: bool, verify: bool, problems: list, all_records: list) -> dict | None:
    """One split: its unfinished scenes, each scene's damage and annotations, its image count against
    dataset.yaml. Adds its intact images to ``all_records``; returns its stats (None when it has no images)."""
    want = (expected or {}).get(split, 0)
    split_dir = root / split
    if not split_dir.is_dir():
        if want:
            problems.append(f"{split}: split missing (dataset.yaml asks for {want} images"
                            f"{' per object' if spec.per_object else ''})")
        return None
    _check_unfinished_scenes(split_dir, split, problems)
    recs = _read_split_scenes(root, split, spec, split_dir, expected, size, ours, verify, problems, all_records)
    if expected is not None:
        _check_split_count(split, spec, recs, expected, want, problems)
    if not recs:
        return None
    W, H = size or _image_size(recs[0])
    return _split_stats(recs, W, H)


def _check_unfinished_scenes(split_dir: Path, split: str, problems: list) -> None:
    """A problem for each temporary (unfinished) scene folder of the split."""
    for tmp in sorted(split_dir.glob(".*.tmp")):
        if tmp.is_dir():
            problems.append(f"{split}/{tmp.name}: unfinished scene (an interrupted run: datagen generate "
                            f"--resume finishes it)")


def _read_split_scenes(root: Path, split: str, spec: Split, split_dir: Path, expected: dict | None,
                       size: tuple[int, int] | None, ours: bool, verify: bool, problems: list,
                       all_records: list) -> list:
    """The image records of the split's finished scenes (those whose JSON files are whole and readable), each
    scene checked for damage (a dataset with dataset.yaml, or ``verify``); its undamaged images are added to
    ``all_records``."""
    recs: list = []
    for scene in bop.list_scenes(split_dir):
        chk = check_scene(scene, depth=spec.depth, decode=verify, size=size, root=root,
                          record=split in (expected or {}).get("physics_splits", ())) if ours or verify else None
        if chk is not None:
            problems += chk.problems()
            if chk.scene_problems:
                continue
        try:
            scene_recs = list(bop.iter_scene(scene, split))
        except (bop.BopError, KeyError, TypeError, ValueError) as exc:
            problems.append(f"{scene.relative_to(root)}: unreadable annotations ({exc})")
            continue
        damaged = set(chk.images) if chk is not None else set()
        recs += scene_recs
        all_records += [r for r in scene_recs if r.im_id not in damaged]
    return recs


def _check_split_count(split: str, spec: Split, recs: list, expected: dict, want: int, problems: list) -> None:
    """The split holds the images dataset.yaml asks for: ``want`` of each object in a per-object split, ``want``
    in all in the others."""
    if spec.per_object:
        per_obj: dict[int, int] = {}
        for r in recs:
            for inst in r.instances:
                per_obj[inst.obj_id] = per_obj.get(inst.obj_id, 0) + 1
        for oid in expected["objects"]:
            if per_obj.get(oid, 0) != want:
                problems.append(f"{split}: object {oid} has {per_obj.get(oid, 0)} of {want} images")
    elif len(recs) != want:
        problems.append(f"{split}: {len(recs)} of {want} images")


def _image_size(rec: bop.ImageRecord) -> tuple[int, int]:
    """(width, height) of a dataset without camera.json: that of an image."""
    size = image_size(rec.rgb)                # JPEG / PNG header; other formats are decoded
    if size is None:
        im = cv2.imread(str(rec.rgb), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise InspectError(f"{rec.rgb}: unreadable image (and no camera.json gives the image size)")
        size = (im.shape[1], im.shape[0])
    return size


def write_contact_sheet(records: list, info: dict, kpts: dict, path: Path, samples: int, seed: int,
                        tile_w: int = 320) -> None:
    """Sample images with visible masks tinted, keypoints as dots and the 3D boxes of the ground truth."""
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(records), size=min(samples, len(records)), replace=False))
    tiles = []
    for i in pick:
        r = records[i]
        img = cv2.imread(str(r.rgb), cv2.IMREAD_COLOR)
        if img is None:
            raise InspectError(f"{r.rgb}: unreadable image")
        for inst in r.instances:
            color = _COLORS[inst.obj_id % len(_COLORS)][::-1]
            m = cv2.imread(str(inst.mask_visib), cv2.IMREAD_GRAYSCALE)
            if m is not None:
                sel = m > 0
                img[sel] = (0.55 * img[sel] + 0.45 * np.array(color)).astype(np.uint8)
            if inst.obj_id in info:
                draw_box(img, project_points(box_corners(info[inst.obj_id]), inst.R_m2c, inst.t_m2c, r.K), color, 2)
            k2 = inst.kpts_2d
            if k2 is None and inst.obj_id in kpts:
                k2 = project_points(kpts[inst.obj_id], inst.R_m2c, inst.t_m2c, r.K)
            if k2 is not None:
                for x, y in k2:
                    if np.isfinite(x) and np.isfinite(y):
                        cv2.circle(img, (int(round(x)), int(round(y))), 4, (255, 255, 255), -1)
                        cv2.circle(img, (int(round(x)), int(round(y))), 4, color, 1)
        cv2.putText(img, f"{r.split} {r.scene_id}/{r.im_id}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 255, 255), 2, cv2.LINE_AA)
        s = tile_w / img.shape[1]
        tiles.append(cv2.resize(img, (tile_w, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA))
    th = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, th - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    cols = 4
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], axis=1) for i in range(0, len(tiles), cols)]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InspectError(f"{path.parent}: cannot create the folder of the contact sheet "
                           f"({exc.strerror or exc})") from None
    ok, buf = cv2.imencode(".png", np.concatenate(rows, axis=0))
    if not ok:
        raise InspectError(f"{path}: PNG encoding of the contact sheet failed")
    atomic_write_bytes(path, buf.tobytes())
