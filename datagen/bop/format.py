"""BOP dataset format: writers and readers (plus our ``scene_kpts.json`` and ``keypoints.json``).

Layout (docs/design.md, Dataset layout (BOP))::

    DATASET/camera.json  models/obj_000001.ply  models/models_info.json  keypoints.json
    DATASET/<split>/<scene:06d>/rgb/<im:06d>.jpg  depth/<im:06d>.png
        mask/<im:06d>_<inst:06d>.png  mask_visib/<im:06d>_<inst:06d>.png
        scene_gt.json  scene_camera.json  scene_gt_info.json  scene_kpts.json

Units: millimetres (cam_t_m2c, model points), pixels (2D). ``cam_R_m2c`` is 9 floats row-major and maps
model to camera coordinates; ``depth_scale`` multiplies the stored uint16 depth to give millimetres.
JSON is written with sorted integer keys so that identical content gives identical bytes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatagenError
from .files import atomic_write_text

__all__ = [
    "BopError", "SCENE_JSON", "SCENE_RECORD", "scene_dir", "rgb_path", "depth_path", "mask_path", "mask_visib_path",
    "dump_json",
    "load_json", "write_json_atomic", "gt_entry", "camera_entry", "load_scene_gt", "load_scene_camera",
    "load_scene_gt_info", "load_scene_kpts", "load_models_info", "load_keypoints", "load_camera",
    "ImageRecord", "InstanceRecord", "list_scenes", "iter_scene", "iter_split", "load_split",
]


class BopError(DatagenError, ValueError):
    """A BOP folder or file is missing or malformed; the message names it."""


#: a scene's JSON files, each with the key of its entry in an image's entries ({"gt": [...], "camera": {...},
#: "info": [...], "kpts": [...]}, what :func:`datagen.bop.writer.write_frame` returns and a shard's marker holds)
SCENE_JSON = {"scene_gt.json": "gt", "scene_camera.json": "camera", "scene_gt_info.json": "info",
              "scene_kpts.json": "kpts"}

#: the per-scene record of a physics scene (attempts, the checks, simulated and wall seconds): one JSON mapping
SCENE_RECORD = "scene_physics.json"


# ------------------------------------------------------------------------------------------------ paths


def scene_dir(root: str | Path, split: str, scene_id: int) -> Path:
    return Path(root) / split / f"{scene_id:06d}"


def rgb_path(scene: Path, im_id: int, ext: str = "jpg") -> Path:
    return Path(scene) / "rgb" / f"{im_id:06d}.{ext}"


def depth_path(scene: Path, im_id: int) -> Path:
    return Path(scene) / "depth" / f"{im_id:06d}.png"


def mask_path(scene: Path, im_id: int, inst: int) -> Path:
    return Path(scene) / "mask" / f"{im_id:06d}_{inst:06d}.png"


def mask_visib_path(scene: Path, im_id: int, inst: int) -> Path:
    return Path(scene) / "mask_visib" / f"{im_id:06d}_{inst:06d}.png"


# ------------------------------------------------------------------------------------------------- json


def _ordered_keys(obj: dict) -> list:
    """A mapping's keys in file order: numerically when all are integers (or digit strings), else as text."""
    keys = list(obj)
    if keys and all(isinstance(k, int) or (isinstance(k, str) and k.isdigit()) for k in keys):
        return sorted(keys, key=int)
    return sorted(keys, key=str)


def _sort_keys(obj):
    if isinstance(obj, dict):
        return {str(k): _sort_keys(obj[k]) for k in _ordered_keys(obj)}
    if isinstance(obj, (list, tuple)):
        return [_sort_keys(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _sort_keys(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _plain(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def dump_json(obj) -> str:
    """Deterministic JSON text: a mapping is written one entry per line, its keys in order (integer keys in
    numeric order), as the BOP toolkit writes its files; nested mappings have sorted keys."""
    if not isinstance(obj, dict):
        return json.dumps(_sort_keys(obj), indent=1) + "\n"
    if not obj:
        return "{}\n"

    def value(v) -> str:
        try:
            return json.dumps(v, sort_keys=True, default=_plain)
        except TypeError:             # keys of mixed types: order them as strings
            return json.dumps(_sort_keys(v), sort_keys=True)

    lines = [f" {json.dumps(str(k))}: {value(obj[k])}" for k in _ordered_keys(obj)]
    return "{\n" + ",\n".join(lines) + "\n}\n"


def write_json_atomic(path: str | Path, obj) -> None:
    """Write JSON to ``path`` through a temporary file and a rename."""
    atomic_write_text(path, dump_json(obj))


def load_json(path: str | Path, keys_to_int: bool = False):
    path = Path(path)
    if not path.is_file():
        raise BopError(f"{path}: file not found")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BopError(f"{path}: not valid JSON ({exc})") from None
    if keys_to_int:
        if not isinstance(data, dict):
            raise BopError(f"{path}: expected a mapping of image ids")
        try:
            data = {int(k): v for k, v in data.items()}
        except ValueError:
            raise BopError(f"{path}: keys must be integer image ids") from None
    return data


# ------------------------------------------------------------------------------------------- entries


def gt_entry(R_m2c: np.ndarray, t_m2c: np.ndarray, obj_id: int) -> dict:
    """One ``scene_gt.json`` instance. R_m2c (3, 3); t_m2c (3,) mm."""
    return {"cam_R_m2c": [float(v) for v in np.asarray(R_m2c, np.float64).reshape(9)],
            "cam_t_m2c": [float(v) for v in np.asarray(t_m2c, np.float64).reshape(3)],
            "obj_id": int(obj_id)}


def camera_entry(K: np.ndarray, depth_scale: float, R_w2c: np.ndarray | None = None,
                 t_w2c: np.ndarray | None = None) -> dict:
    """One ``scene_camera.json`` entry: cam_K (9 floats row-major), depth_scale (mm per unit) and, where the
    image has a world frame (physics scenes), BOP's optional cam_R_w2c (9 floats, row-major) and cam_t_w2c (mm):
    ``X_c = R_w2c @ X_w + t_w2c``."""
    entry = {"cam_K": [float(v) for v in np.asarray(K, np.float64).reshape(9)], "depth_scale": float(depth_scale)}
    if R_w2c is not None:
        entry["cam_R_w2c"] = [float(v) for v in np.asarray(R_w2c, np.float64).reshape(9)]
        entry["cam_t_w2c"] = [float(v) for v in np.asarray(t_w2c, np.float64).reshape(3)]
    return entry


def load_scene_gt(path: str | Path) -> dict[int, list[dict]]:
    """{im_id: [{"cam_R_m2c": (3, 3), "cam_t_m2c": (3,) mm, "obj_id": int}, ...]}"""
    data = load_json(path, keys_to_int=True)
    out = {}
    for im_id, insts in data.items():
        lst = []
        for j, g in enumerate(insts):
            try:
                lst.append({"cam_R_m2c": np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3),
                            "cam_t_m2c": np.asarray(g["cam_t_m2c"], np.float64).reshape(3),
                            "obj_id": int(g["obj_id"])})
            except (KeyError, ValueError, TypeError) as exc:
                raise BopError(f"{path}: image {im_id} instance {j} is malformed ({exc})") from None
        out[im_id] = lst
    return out


def load_scene_camera(path: str | Path) -> dict[int, dict]:
    """{im_id: {"cam_K": (3, 3), "depth_scale": float}}"""
    data = load_json(path, keys_to_int=True)
    out = {}
    for im_id, c in data.items():
        try:
            out[im_id] = {"cam_K": np.asarray(c["cam_K"], np.float64).reshape(3, 3),
                          "depth_scale": float(c.get("depth_scale", 1.0))}
        except (KeyError, ValueError, TypeError) as exc:
            raise BopError(f"{path}: image {im_id} camera is malformed ({exc})") from None
    return out


def load_scene_gt_info(path: str | Path) -> dict[int, list[dict]]:
    return load_json(path, keys_to_int=True)


def load_scene_kpts(path: str | Path) -> dict[int, list[dict]]:
    """{im_id: [{"obj_id": int, "kpts_2d": (K, 2) px}, ...]} in scene_gt order."""
    data = load_json(path, keys_to_int=True)
    return {i: [{"obj_id": int(e["obj_id"]), "kpts_2d": np.asarray(e["kpts_2d"], np.float64).reshape(-1, 2)}
                for e in v] for i, v in data.items()}


def load_models_info(path: str | Path) -> dict[int, dict]:
    return load_json(path, keys_to_int=True)


def load_keypoints(path: str | Path) -> dict[int, np.ndarray]:
    """``keypoints.json`` -> {obj_id: (K, 3) mm}: the FPS points then the centre (when stored). The one
    reader of the file: a missing file, a file that is not JSON or an entry that is not ``{"fps": [[x, y, z],
    ...], "center": [x, y, z] or null}`` is a :class:`BopError` naming the file (and the object)."""
    data = load_json(path, keys_to_int=True)
    out = {}
    for oid, e in data.items():
        try:
            pts = np.asarray(e["fps"], np.float64).reshape(-1, 3)
            if e.get("center") is not None:
                pts = np.concatenate([pts, np.asarray(e["center"], np.float64).reshape(1, 3)])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            why = f"no key {exc}" if isinstance(exc, KeyError) else " ".join(str(exc).split())
            raise BopError(f"{path}: the keypoints of object {oid} are malformed ({why})") from None
        out[oid] = pts
    return out


def load_camera(path: str | Path) -> dict:
    """BOP ``camera.json`` -> {"K": (3, 3), "width": int, "height": int, "depth_scale": float}"""
    c = load_json(path)
    try:
        K = np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]])
        return {"K": K, "width": int(c["width"]), "height": int(c["height"]),
                "depth_scale": float(c.get("depth_scale", 1.0))}
    except KeyError as exc:
        raise BopError(f"{path}: missing key {exc}") from None


# ------------------------------------------------------------------------------------------- reading


@dataclass
class InstanceRecord:
    """One annotated object instance of an image."""
    inst: int                          # index in scene_gt order
    obj_id: int
    R_m2c: np.ndarray                  # (3, 3)
    t_m2c: np.ndarray                  # (3,) mm
    mask: Path
    mask_visib: Path
    kpts_2d: np.ndarray | None = None  # (K, 2) px
    info: dict = field(default_factory=dict)  # scene_gt_info entry (bbox_visib, visib_fract, ...)


@dataclass
class ImageRecord:
    split: str
    scene_id: int
    im_id: int
    rgb: Path
    depth: Path
    K: np.ndarray                      # (3, 3)
    depth_scale: float
    instances: list


def list_scenes(split_dir: str | Path) -> list[Path]:
    """Finished scene folders of a split (6-digit names), sorted."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise BopError(f"{split_dir}: split folder not found")
    return sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit() and len(p.name) == 6)


def _find_rgb(scene: Path, im_id: int) -> Path:
    for sub, ext in (("rgb", "jpg"), ("rgb", "png"), ("gray", "tif")):
        p = scene / sub / f"{im_id:06d}.{ext}"
        if p.exists():
            return p
    return scene / "rgb" / f"{im_id:06d}.jpg"


def iter_scene(scene: str | Path, split: str | None = None):
    """Yield :class:`ImageRecord` for every image of one BOP scene folder, in image-id order (``split``: the
    records' split name, default the scene folder's parent's name)."""
    scene = Path(scene)
    split = scene.parent.name if split is None else split
    gt = load_scene_gt(scene / "scene_gt.json")
    cam = load_scene_camera(scene / "scene_camera.json")
    info = load_scene_gt_info(scene / "scene_gt_info.json") if (scene / "scene_gt_info.json").exists() else {}
    kp = load_scene_kpts(scene / "scene_kpts.json") if (scene / "scene_kpts.json").exists() else {}
    for im_id in sorted(gt):
        if im_id not in cam:
            raise BopError(f"{scene / 'scene_camera.json'}: no entry for image {im_id}")
        insts = []
        for j, g in enumerate(gt[im_id]):
            k2 = kp.get(im_id, [None] * (j + 1))
            kj = k2[j] if j < len(k2) else None
            insts.append(InstanceRecord(
                inst=j, obj_id=g["obj_id"], R_m2c=g["cam_R_m2c"], t_m2c=g["cam_t_m2c"],
                mask=mask_path(scene, im_id, j), mask_visib=mask_visib_path(scene, im_id, j),
                kpts_2d=kj["kpts_2d"] if kj is not None else None,
                info=(info.get(im_id) or [{}] * (j + 1))[j] if j < len(info.get(im_id, [])) else {}))
        yield ImageRecord(split=split, scene_id=int(scene.name), im_id=im_id,
                          rgb=_find_rgb(scene, im_id), depth=depth_path(scene, im_id),
                          K=cam[im_id]["cam_K"], depth_scale=cam[im_id]["depth_scale"], instances=insts)


def iter_split(split_dir: str | Path):
    """Yield :class:`ImageRecord` for every image of every scene of a BOP split, in order."""
    split_dir = Path(split_dir)
    for scene in list_scenes(split_dir):
        yield from iter_scene(scene, split_dir.name)


def load_split(split_dir: str | Path) -> list[ImageRecord]:
    return list(iter_split(split_dir))
