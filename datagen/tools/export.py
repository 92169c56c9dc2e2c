"""``datagen export-pvnet``: one object of a dataset in clean-pvnet's custom format.

Layout written (clean-pvnet's ``handle_custom_dataset`` reads it)::

    OUT/model.ply  camera.txt  diameter.txt  rgb/<i>.jpg  mask/<i>.png  pose/pose<i>.npy     i = 0, 1, ...

Units: clean-pvnet's custom format is in **metres** throughout: model.ply vertices, diameter.txt and the
translation of the poses. A pose is the (3, 4) float64 [R_m2c | t_m2c] mapping model points (m) into the
camera frame (OpenCV axes, m). camera.txt is K (3, 3, pixels; pixel centres at integer coordinates, as
``cv2.projectPoints``). diameter.txt is the dataset's ``models_info.json`` diameter / 1000. Masks are the
instance's visible mask, 3-channel uint8 PNG, 255 on the object (clean-pvnet reads channel 0). Images where
the object is not visible at all are left out; an image with several instances of the object (not made by
datagen) exports the first one.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..bop import format as bop
from ..config.splits import TRAINING_SPLITS
from ..errors import DatagenError
from ..models import mesh as meshmod
from ..models.model_files import mesh_vertex_colors, write_ply

log = logging.getLogger(__name__)

__all__ = ["export_pvnet", "ExportError", "write_ply_metres"]


class ExportError(DatagenError, ValueError):
    """The dataset, object or output folder is not usable for export."""


def write_ply_metres(mesh: meshmod.Mesh, path: Path) -> None:
    """Binary PLY of ``mesh`` (vertices in mm) with vertices in metres: ``x y z`` float32, ``red green blue``
    uchar, triangle faces; the header says ``comment units m``."""
    write_ply(path, np.asarray(mesh.vertices, np.float64) / 1000.0, np.asarray(mesh.faces, np.int64),
              mesh_vertex_colors(mesh), units="m")


def _check_inputs(root: Path, obj_id: int, out: Path, splits) -> tuple[Path, dict, list]:
    info_path = root / "models" / "models_info.json"
    if not info_path.is_file():
        raise ExportError(f"{root}: not a datagen/BOP dataset (no models/models_info.json)")
    info = bop.load_models_info(info_path)
    model = root / "models" / f"obj_{obj_id:06d}.ply"
    if obj_id not in info or not model.is_file():
        raise ExportError(f"{root}: object {obj_id} not in the dataset (objects: {sorted(info)})")
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: output path exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise ExportError(f"{out}: output folder is not empty")
    present = [s for s in splits if (root / s).is_dir()]
    if not present:
        raise ExportError(f"{root}: none of the splits {list(splits)} exist")
    return model, info[obj_id], present


def export_pvnet(root: str | Path, obj_id: int, out: str | Path, splits=TRAINING_SPLITS) -> int:
    """Export every image of ``splits`` (default: the training splits) that shows ``obj_id`` (visible);
    returns the number of images written. The output is built in ``OUT.tmp`` and renamed, so a failed export
    leaves nothing behind.

    Raises :class:`ExportError` for a folder that is not a dataset, an unknown object, a non-empty output
    folder, absent splits, or no image of the object."""
    root, out = Path(root), Path(out)
    model, info, present = _check_inputs(root, int(obj_id), out, splits)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        n = _write(root, int(obj_id), model, info, present, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()
    os.replace(tmp, out)
    log.info("exported %d images of object %d to %s", n, obj_id, out)
    return n


def _write(root: Path, obj_id: int, model: Path, info: dict, present: list, tmp: Path) -> int:
    for sub in ("rgb", "mask", "pose"):
        (tmp / sub).mkdir(parents=True)
    write_ply_metres(meshmod.load_mesh(model, units="mm"), tmp / "model.ply")
    (tmp / "diameter.txt").write_text(f"{float(info['diameter']) / 1000.0:.9g}\n")
    n = hidden = 0
    K_first = None
    records = [r for s in present for r in bop.iter_split(root / s)]
    for rec in tqdm(records, desc="export", unit="img", disable=len(records) < 200):
        inst = next((i for i in rec.instances if i.obj_id == obj_id), None)
        if inst is None:
            continue
        mask = cv2.imread(str(inst.mask_visib), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ExportError(f"{inst.mask_visib}: mask file missing or unreadable")
        if not mask.any():
            hidden += 1
            continue
        K = np.asarray(rec.K, np.float64)
        if K_first is None:
            K_first = K
            np.savetxt(tmp / "camera.txt", K)
        elif not np.allclose(K, K_first, rtol=0, atol=1e-9):
            raise ExportError(f"{rec.rgb}: camera differs from the first image's; clean-pvnet's custom format "
                              f"has one camera.txt (export the splits one at a time)")
        if rec.rgb.suffix.lower() in (".jpg", ".jpeg"):
            shutil.copyfile(rec.rgb, tmp / "rgb" / f"{n}.jpg")
        else:
            img = cv2.imread(str(rec.rgb), cv2.IMREAD_COLOR)
            if img is None:
                raise ExportError(f"{rec.rgb}: image missing or unreadable")
            cv2.imwrite(str(tmp / "rgb" / f"{n}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        m3 = np.repeat(np.where(mask > 0, np.uint8(255), np.uint8(0))[..., None], 3, axis=2)
        if not cv2.imwrite(str(tmp / "mask" / f"{n}.png"), m3):
            raise ExportError(f"{tmp / 'mask' / f'{n}.png'}: could not write (disk full?)")
        pose = np.concatenate([np.asarray(inst.R_m2c, np.float64),
                               np.asarray(inst.t_m2c, np.float64).reshape(3, 1) / 1000.0], axis=1)
        np.save(tmp / "pose" / f"pose{n}.npy", pose)
        n += 1
    if n == 0:
        raise ExportError(f"{root}: no image shows object {obj_id} in {present}")
    if hidden:
        log.info("object %d: %d images where it is fully occluded were left out", obj_id, hidden)
    return n
