"""``datagen inspect DIR``: counts, pose coverage, visible fractions, keypoints in view, a contact sheet.

Pose coverage is the camera's viewing direction in the object frame, c = -R_m2c^T t_m2c, as azimuth
atan2(c_y, c_x) and elevation asin(c_z / |c|), in degrees.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from . import bop
from .writer import project_points

log = logging.getLogger(__name__)

__all__ = ["inspect_dataset", "InspectError", "box_corners", "draw_box", "SPLITS"]

SPLITS = ("train_render", "train_fuse", "test", "val")
_COLORS = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
           (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]


class InspectError(ValueError):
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


def inspect_dataset(root: str | Path, sheet: str | Path | None = None, samples: int = 16, seed: int = 0) -> dict:
    """Summarise a dataset and write a contact sheet PNG (default ``root/inspect.png``). Returns the report."""
    root = Path(root)
    if not (root / "models" / "models_info.json").is_file():
        raise InspectError(f"{root}: not a dataset (no models/models_info.json)")
    info = bop.load_models_info(root / "models" / "models_info.json")
    kpts = bop.load_keypoints(root / "keypoints.json") if (root / "keypoints.json").is_file() else {}
    report: dict = {"dataset": str(root), "objects": sorted(info), "splits": {}}
    all_records = []
    for split in SPLITS:
        if not (root / split).is_dir():
            continue
        recs = bop.load_split(root / split)
        if not recs:
            continue
        all_records += recs
        az, el, vis, inside, total_k = [], [], [], 0, 0
        per_obj: dict[int, int] = {}
        for r in recs:
            W, H = _image_size(root, r)
            for inst in r.instances:
                per_obj[inst.obj_id] = per_obj.get(inst.obj_id, 0) + 1
                c = -inst.R_m2c.T @ inst.t_m2c
                az.append(np.degrees(np.arctan2(c[1], c[0])))
                el.append(np.degrees(np.arcsin(np.clip(c[2] / np.linalg.norm(c), -1, 1))))
                if "visib_fract" in inst.info:
                    vis.append(inst.info["visib_fract"])
                if inst.kpts_2d is not None:
                    k = inst.kpts_2d
                    inside += int(((k[:, 0] >= -0.5) & (k[:, 0] < W - 0.5) & (k[:, 1] >= -0.5) &
                                   (k[:, 1] < H - 0.5)).sum())
                    total_k += len(k)
        vis = np.asarray(vis, np.float64)
        report["splits"][split] = {
            "images": len(recs), "instances": int(sum(per_obj.values())),
            "instances_per_object": {str(k): v for k, v in sorted(per_obj.items())},
            "azimuth_hist_deg": {"range": [-180, 180], "bins": _histogram(np.asarray(az), -180, 180, 12)},
            "elevation_hist_deg": {"range": [-90, 90], "bins": _histogram(np.asarray(el), -90, 90, 6)},
            "visib_fract": ({"mean": round(float(vis.mean()), 4), "min": round(float(vis.min()), 4),
                             "p10": round(float(np.percentile(vis, 10)), 4),
                             "below_0.5": int((vis < 0.5).sum())} if vis.size else None),
            "keypoints_in_image": round(inside / total_k, 4) if total_k else None,
        }
    if not all_records:
        raise InspectError(f"{root}: no images in any of {', '.join(SPLITS)}")
    sheet = Path(sheet) if sheet else root / "inspect.png"
    write_contact_sheet(all_records, info, kpts, sheet, samples, seed)
    report["contact_sheet"] = str(sheet)
    return report


_SIZE_CACHE: dict = {}


def _image_size(root: Path, rec: bop.ImageRecord) -> tuple[int, int]:
    key = str(root)
    if key not in _SIZE_CACHE:
        cam = root / "camera.json"
        if cam.is_file():
            c = bop.load_camera(cam)
            _SIZE_CACHE[key] = (c["width"], c["height"])
        else:
            im = cv2.imread(str(rec.rgb))
            _SIZE_CACHE[key] = (im.shape[1], im.shape[0])
    return _SIZE_CACHE[key]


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
        for j, inst in enumerate(r.instances):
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
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(rows, axis=0))
