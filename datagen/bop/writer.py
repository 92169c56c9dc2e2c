"""Writing one generated image and its per-instance ground truth into a BOP scene folder.

A generator (rendered, fused, test) produces a :class:`Frame`; :func:`write_frame` encodes its files and
returns the JSON entries; :func:`write_scene_json` writes a scene's (or shard's) JSON files and
:func:`read_scene_json` reads them back as entries.
"""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

import cv2
import numpy as np

from ..frame import Frame, Instance
from ..geometry import mask_bbox
from . import format as bop
from .layout import IMAGE_FOLDERS, refuse_linked_folder
from .png import encode_png

__all__ = ["write_frame", "write_scene_json", "read_scene_json", "gt_info_entry", "make_scene_dirs"]

log = logging.getLogger(__name__)


def _unlink_old(path: Path) -> None:
    """Remove whatever is at ``path`` (a file of an earlier run, a symbolic or a hard link), so that the write
    that follows makes a new file: datagen never writes through a link into a file outside the dataset."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISLNK(st.st_mode):
        log.warning("%s: a symbolic link; replaced by a regular file (datagen never writes through links)", path)
    if not stat.S_ISDIR(st.st_mode):        # a folder in the way fails the write, naming it
        os.unlink(path)


def _write_file(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` as a new file (:func:`_unlink_old`); an error of the write itself (a full
    disk) names the file."""
    try:
        _unlink_old(path)
        path.write_bytes(data)
    except OSError as exc:
        if exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise


def gt_info_entry(inst: Instance, depth: np.ndarray | None) -> dict:
    """BOP scene_gt_info entry: bbox_obj, bbox_visib, px_count_all, px_count_valid, px_count_visib,
    visib_fract. Counts are over the image (a truncated object counts only its pixels inside it)."""
    n_all = int(np.count_nonzero(inst.mask))
    n_vis = int(np.count_nonzero(inst.mask_visib))
    n_valid = n_all
    if depth is not None and n_all:
        x, y, w, h = mask_bbox(inst.mask)
        n_valid = int(np.count_nonzero(inst.mask[y:y + h, x:x + w] & (depth[y:y + h, x:x + w] > 0)))
    return {"bbox_obj": [int(v) for v in inst.bbox_obj], "bbox_visib": mask_bbox(inst.mask_visib),
            "px_count_all": n_all, "px_count_valid": n_valid, "px_count_visib": n_vis,
            "visib_fract": float(n_vis / n_all) if n_all else 0.0}


def write_frame(scene: Path, im_id: int, frame: Frame, jpeg_quality: int = 95) -> dict:
    """Write rgb/, depth/, mask/, mask_visib/ files of one image; return its JSON entries
    {"gt": [...], "camera": {...}, "info": [...], "kpts": [...]}. Depth is stored as uint16 with
    depth_scale 0.1 mm (1 mm when the depth exceeds 6.5 m)."""
    scene = Path(scene)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for image {im_id} of {scene}")
    _write_file(bop.rgb_path(scene, im_id), buf.tobytes())
    depth_scale = 1.0
    if frame.depth is not None:
        depth = np.asarray(frame.depth, np.float32)
        depth_scale = 0.1 if float(depth.max(initial=0.0)) < 6553.0 else 1.0
        # depth / depth_scale rounded to nearest (ties to even) and saturated to [0, 65535], in one pass
        d16 = cv2.multiply(depth, 1.0 / depth_scale, dtype=cv2.CV_16U)
        _write_file(bop.depth_path(scene, im_id), encode_png(d16))
    gts, infos, kpts = [], [], []
    for j, inst in enumerate(frame.instances):
        full = encode_png(inst.mask)
        same = np.array_equal(inst.mask, inst.mask_visib)          # unoccluded: encode once
        _write_file(bop.mask_path(scene, im_id, j), full)
        _write_file(bop.mask_visib_path(scene, im_id, j), full if same else encode_png(inst.mask_visib))
        gts.append(bop.gt_entry(inst.R_m2c, inst.t_m2c, inst.obj_id))
        infos.append(gt_info_entry(inst, frame.depth))
        kpts.append({"obj_id": int(inst.obj_id),
                     "kpts_2d": [[float(x), float(y)] for x, y in np.asarray(inst.kpts_2d, np.float64)]})
    return {"gt": gts, "camera": bop.camera_entry(frame.K, depth_scale, frame.R_w2c, frame.t_w2c), "info": infos,
            "kpts": kpts}


def make_scene_dirs(scene: Path, depth: bool = True) -> None:
    """The image folders of a scene: rgb/, depth/ (unless ``depth`` is False: fused images have none), mask/,
    mask_visib/. GenerationError when the scene, its split folder or one of these is a symbolic link."""
    scene = Path(scene)
    for folder in (scene.parent, scene):
        refuse_linked_folder(folder)
    for sub in IMAGE_FOLDERS if depth else tuple(f for f in IMAGE_FOLDERS if f != "depth"):
        refuse_linked_folder(scene / sub)
        (scene / sub).mkdir(parents=True, exist_ok=True)


def write_scene_json(scene: Path, entries: dict[int, dict]) -> None:
    """Write the four scene JSON files (:data:`datagen.bop.format.SCENE_JSON`) from {im_id: write_frame(...) result}."""
    scene = Path(scene)
    for name, key in bop.SCENE_JSON.items():
        _unlink_old(scene / name)
        (scene / name).write_text(bop.dump_json({i: e[key] for i, e in entries.items()}))


def read_scene_json(scene: Path) -> dict[int, dict]:
    """{im_id: {"gt", "camera", "info", "kpts"}} read back from a finished scene's JSON files (what
    :func:`write_scene_json` was given); :class:`datagen.bop.format.BopError` naming a file that is missing or not
    JSON."""
    data = {key: bop.load_json(Path(scene) / name, keys_to_int=True) for name, key in bop.SCENE_JSON.items()}
    return {im_id: {key: data[key][im_id] for key in bop.SCENE_JSON.values()} for im_id in data["gt"]}
