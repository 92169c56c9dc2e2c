"""Pose estimates on new images: load the trained models once, call them on images of any size.

``Predictor(data_root, runs, objects)`` loads, per object, the PVNet (and the Innovation CNN) of a runs folder
and the object's model (``models/``, ``keypoints.json``) from the dataset the models were trained on. Calling
it on an (H, W, 3) uint8 RGB image with its camera K (3, 3) returns one estimate per object: the image is
brought to the networks' input size by the extent-preserving resize (K follows as ``A @ K``), then the
evaluation's own inference chain (:class:`innovcnn.infer.inference.Inference`) runs: PVNet (with its zoomed second pass
when trained for it), the Innovation CNN's refinement of the field (Algorithm 1) unless ``refine=False``, voting
and PnP. Images read from files go through the evaluation's own decoding (:meth:`Predictor.predict_file`), so a
test image gives the pose ``innovcnn evaluate`` gives.

:func:`predict_images` (``innovcnn predict``) writes a folder's ``predictions.jsonl``, ``predictions_bop19.csv``
and ``overlays/`` as one set: everything is written into a temporary folder inside it first, then the previous
run's files are replaced by renames, ``predictions.jsonl`` last (a folder without it holds no finished run).
A bad image (empty, undecodable) is skipped with one warning, or stops the run with ``strict``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from .config import EvaluateConfig
from .data.augment import resize_affine, transform_points, warp_image
from .data.dataset import DatasetError, jpeg_reduction, normalize_image, read_image
from .errors import EvaluationError
from .eval.bop_results import format_bop19_csv
from .eval.evaluate import load_object_model
from .eval.report import encode_png, write_file
from .infer.inference import Inference, load_models
from .nets.checkpoints import run_dir

log = logging.getLogger(__name__)

__all__ = ["Predictor", "parse_K", "check_K", "principal_point_outside", "draw_prediction", "predict_images",
           "IMAGE_SUFFIXES", "PREDICTIONS", "BOP_CSV", "OVERLAYS", "OVERLAY_NAME"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
PREDICTIONS, BOP_CSV, OVERLAYS = "predictions.jsonl", "predictions_bop19.csv", "overlays"
OVERLAY_NAME = re.compile(r"\d{6}_.*\.png")      # the overlays predict writes: NNNNNN_<image stem>.png
_K_PLACES = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}    # the four numbers of --K, in K


def parse_K(spec: str) -> np.ndarray:
    """K (3, 3) from ``fx,fy,cx,cy`` or a JSON file: a 3x3 or 9-number list, ``{"K": ...}``, ``{"cam_K": ...}``
    (BOP scene_camera entry) or ``{"fx", "fy", "cx", "cy"}`` (BOP camera.json). Raises ValueError (one line
    naming the value at fault: fx, fy, cx, cy or K[r][c])."""
    parts = spec.split(",")
    if len(parts) == 4:
        fx, fy, cx, cy = (_k_number(spec, name, v) for name, v in zip(_K_PLACES, parts))
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    else:
        path = Path(spec)
        try:
            obj = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--K {spec}: neither fx,fy,cx,cy nor a readable JSON file ({exc})") from None
        if isinstance(obj, dict) and {"fx", "fy", "cx", "cy"} <= set(obj):
            obj = [[obj["fx"], 0, obj["cx"]], [0, obj["fy"], obj["cy"]], [0, 0, 1]]
        elif isinstance(obj, dict):
            obj = obj.get("K", obj.get("cam_K"))
        try:
            K = np.asarray(obj, np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise ValueError(f"--K {spec}: no 3x3 camera matrix in the file") from None
    check_K(K, spec)
    return K


def _k_number(spec: str, name: str, text: str) -> float:
    """One of the four numbers of ``--K fx,fy,cx,cy``; ValueError naming it where it is not a number."""
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--K {spec}: {name} is not a number ({text.strip()!r})") from None


def check_K(K: np.ndarray, spec: str) -> None:
    """ValueError naming the first entry of K at fault: fx, fy, cx, cy not finite (named as nan or inf), a focal
    length not positive, or another entry K[r][c] not finite."""
    for name, (r, c) in _K_PLACES.items():
        v = float(K[r, c])
        if not np.isfinite(v):
            raise ValueError(f"--K {spec}: {name} is not finite ({v})")
        if name in ("fx", "fy") and not v > 0:
            raise ValueError(f"--K {spec}: {name} must be positive (got {v:g})")
    bad = np.argwhere(~np.isfinite(K))
    if len(bad):
        r, c = bad[0]
        raise ValueError(f"--K {spec}: K[{r}][{c}] is not finite ({K[r, c]})")


def principal_point_outside(K: np.ndarray, hw: tuple[int, int]) -> str | None:
    """Why K's principal point lies outside an image of size ``hw`` (pixel centres at integers, so the image spans
    -0.5 .. W - 0.5 and -0.5 .. H - 0.5), or None where it lies inside."""
    h, w = int(hw[0]), int(hw[1])
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if -0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5:
        return None
    return f"the principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {w}x{h} image"


class Predictor:
    """Trained models of ``objects``, loaded once; call on numpy images (see the module docstring).

    Args:
        data_root: the dataset the models were trained on (for ``models/`` and ``keypoints.json``).
        runs: the runs folder (``RUNS/pvnet/obj_XXXXXX/checkpoint.pt``, ``RUNS/innov/...``).
        objects: object ids.
        ev: voting, PnP and refinement settings (the pipeline's ``evaluate`` section).
        refine: run the Innovation CNN where its checkpoint exists.
        device: cpu | cuda | None (the section's).
    """

    def __init__(self, data_root, runs, objects, ev: EvaluateConfig | None = None, refine: bool = True,
                 device: str | None = None):
        self.ev = ev or EvaluateConfig()
        self.models, self.objects, self.chains = {}, {}, {}
        self._cameras_seen: set = set()
        for oid in objects:
            pv = run_dir(runs, "pvnet", oid) / "checkpoint.pt"
            if not pv.is_file():
                raise EvaluationError(f"{pv}: no PVNet checkpoint for object {oid}")
            inn = run_dir(runs, "innov", oid) / "checkpoint.pt"
            self.models[oid] = load_models(pv, self.ev, inn if refine and inn.is_file() else None, device)
            if refine and not inn.is_file():
                log.warning("object %d: no Innovation CNN checkpoint (%s): PVNet's pose only", oid, inn)
            self.objects[oid] = load_object_model(data_root, oid, kpts_3d=self.models[oid].kpts_3d)
            self.chains[oid] = Inference(self.models[oid], self.ev, self.objects[oid].kpts_3d)

    @torch.no_grad()
    def __call__(self, image: np.ndarray, K: np.ndarray, objects=None, first_pass: np.ndarray | None = None,
                 seed_index: int = 0) -> list[dict]:
        """Estimates for one (H, W, 3) uint8 RGB image with camera ``K`` (3, 3): per object a dict
        {obj_id, R (3, 3), t (3,) mm or None, reason, score, inliers, seconds, kpts_2d (K, 2) source px,
        refined}. ``inliers``: keypoints PnP used (placed by voting); ``score`` = inliers / K.
        ``first_pass``: the image already at the input size (the evaluation's decoding); ``seed_index``: the
        RANSAC stream (evaluation's image index with batch size 1)."""
        image = np.ascontiguousarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        K = np.asarray(K, np.float64)
        self.check_camera(K, image.shape[:2])
        out = []
        for oid in (objects or list(self.models)):
            t0 = time.perf_counter()
            m, obj = self.models[oid], self.objects[oid]
            A1 = resize_affine(image.shape[:2], m.out_hw)
            x = first_pass if first_pass is not None else warp_image(image, A1, m.out_hw)
            img = torch.from_numpy(normalize_image(x))[None].to(m.device)
            passed, (p,), _ = self.chains[oid](img, [A1], lambda: [image], [K], first=seed_index)
            kp = transform_points(np.linalg.inv(passed.affines[0]), p["kpts_2d"])
            n_in = int(np.isfinite(p["kpts_2d"]).all(axis=1).sum())
            out.append({"obj_id": int(oid), "R": p["R"], "t": p["t"], "reason": p["reason"],
                        "score": n_in / len(obj.kpts_3d), "inliers": n_in, "kpts_2d": kp,
                        "refined": m.innov is not None, "seconds": time.perf_counter() - t0})
        return out

    def check_camera(self, K: np.ndarray, hw: tuple[int, int], name: str | Path | None = None) -> None:
        """Warn (once per camera and image size) where K is implausible for an image of size ``hw``: its
        principal point lies outside the image. ``name``: the image named in the warning."""
        K = np.asarray(K, np.float64)
        key = (K.tobytes(), tuple(int(v) for v in hw))
        if key in self._cameras_seen:
            return
        self._cameras_seen.add(key)
        problem = principal_point_outside(K, hw)
        if problem:
            log.warning("%scamera K: %s; K must be in the pixels of the image as given (its size and crop), "
                        "else the poses are wrong", f"{name}: " if name else "", problem)

    def predict_file(self, path: str | Path, K: np.ndarray, objects=None, seed_index: int = 0) -> tuple:
        """Read an image file and predict as the evaluation does (a JPEG's first pass decoded at a reduced
        size where the input is that much smaller). Returns (image (H, W, 3) uint8 RGB, estimates)."""
        image = read_image(str(path))
        self.check_camera(K, image.shape[:2], path)
        results = []
        for oid in (objects or list(self.models)):
            m = self.models[oid]
            f = jpeg_reduction(str(path), image.shape[:2], m.out_hw)
            small = read_image(str(path), f) if f > 1 else image
            first = warp_image(small, resize_affine(image.shape[:2], m.out_hw), m.out_hw, f) if f > 1 else None
            results += self(image, K, [oid], first_pass=first, seed_index=seed_index)
        return image, results


def draw_prediction(image: np.ndarray, K: np.ndarray, estimates: list, objects: dict) -> np.ndarray:
    """BGR overlay at the image's own resolution: each estimate's projected 3D box (blue) and voted
    keypoints (crosses)."""
    from datagen.geometry import project_points
    from datagen.tools.inspection import box_corners, draw_box
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    lw = max(1, round(img.shape[0] / 240))
    for e in estimates:
        if e["R"] is not None:
            corners = box_corners(objects[e["obj_id"]].info)
            draw_box(img, project_points(corners, e["R"], e["t"], K), (255, 80, 0), lw)
        for x, y in np.asarray(e["kpts_2d"], np.float64):
            if np.isfinite(x) and np.isfinite(y) and abs(x) < 1e5 and abs(y) < 1e5:
                cv2.drawMarker(img, (int(round(x)), int(round(y))), (0, 200, 255), cv2.MARKER_CROSS, 6 * lw, lw)
    return img


def predict_images(pred: Predictor, images: list, K: np.ndarray, out: str | Path, strict: bool = False) -> dict:
    """Predict ``images`` (paths; ``im_id`` = the position in the list) and write ``out``'s predictions.jsonl,
    predictions_bop19.csv and overlays/NNNNNN_<stem>.png as one consistent set, replacing the files an earlier
    predict run wrote there (other files stay). A bad image is skipped with one warning (``strict``: its error is
    raised and ``out`` keeps its earlier files); a failed write (a full disk) raises naming the file and leaves
    the earlier files too. Returns {"images": images predicted, "skipped": paths skipped}."""
    out = Path(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".predict-", suffix=".tmp", dir=out))
    try:
        recs, rows, skipped = _predict_into(pred, images, K, out, staging, strict)
        if not recs:
            raise EvaluationError(f"no image could be read: all {len(images)} skipped (the first: {skipped[0]})")
        write_file(staging / BOP_CSV, format_bop19_csv(rows), name=out / BOP_CSV)
        write_file(staging / PREDICTIONS, "".join(json.dumps(r) + "\n" for r in recs), name=out / PREDICTIONS)
        _publish(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if created:
            _remove_if_empty(out)          # a failed run into a new folder leaves no folder
    return {"images": len({r["im_id"] for r in recs}), "skipped": [str(q) for q in skipped]}


def _predict_into(pred: Predictor, images: list, K: np.ndarray, out: Path, staging: Path, strict: bool) -> tuple:
    """Predict ``images`` in order, each overlay written into ``staging``/overlays (errors name its place in
    ``out``). A bad image (:class:`~innovcnn.data.dataset.DatasetError`: missing, empty, undecodable) gives one warning
    naming it and is skipped, or is raised with ``strict``. Returns (jsonl records, BOP19 rows, skipped paths)."""
    recs, rows, skipped = [], [], []
    for im_id, path in enumerate(images):
        try:
            image, est = pred.predict_file(path, K)
        except DatasetError as exc:
            if strict:
                raise
            log.warning("%s; skipped (--strict stops at a bad image instead)", exc)
            skipped.append(path)
            continue
        name = f"{im_id:06d}_{Path(path).stem}.png"
        shown = out / OVERLAYS / name
        write_file(staging / OVERLAYS / name, encode_png(draw_prediction(image, K, est, pred.objects), shown),
                   name=shown)
        r, b = _records(im_id, path, est, f"{OVERLAYS}/{name}")
        recs += r
        rows += b
    return recs, rows, skipped


def _records(im_id: int, path, est: list, overlay: str) -> tuple[list, list]:
    """One image's predictions.jsonl records and BOP19 rows (``time``: the seconds of all its estimates)."""
    seconds = sum(e["seconds"] for e in est)
    recs = [{"image": str(path), "im_id": im_id, "obj_id": e["obj_id"],
             "R": None if e["R"] is None else e["R"].tolist(), "t": None if e["t"] is None else e["t"].tolist(),
             "score": e["score"], "inliers": e["inliers"], "seconds": round(e["seconds"], 4),
             "refined": e["refined"], "reason": e["reason"], "overlay": overlay} for e in est]
    rows = [{"scene_id": 0, "im_id": im_id, "obj_id": e["obj_id"], "score": e["score"], "R": e["R"], "t": e["t"],
             "time": seconds} for e in est]
    return recs, rows


def _publish(staging: Path, out: Path) -> None:
    """Replace the earlier run's files in ``out`` by the staged ones, by renames only (no disk space needed).
    predictions.jsonl goes first and comes back last, so that a run stopped in between leaves no
    predictions.jsonl to trust; of overlays/ only the files named as predict names them (:data:`OVERLAY_NAME`)
    are removed, the user's other files stay."""
    (out / PREDICTIONS).unlink(missing_ok=True)
    (out / BOP_CSV).unlink(missing_ok=True)
    ov = out / OVERLAYS
    ov.mkdir(exist_ok=True)
    for q in ov.iterdir():
        if OVERLAY_NAME.fullmatch(q.name) and (q.is_symlink() or q.is_file()):
            q.unlink()
    for q in sorted((staging / OVERLAYS).iterdir()):
        os.replace(q, ov / q.name)
    os.replace(staging / BOP_CSV, out / BOP_CSV)
    os.replace(staging / PREDICTIONS, out / PREDICTIONS)


def _remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` where it is empty (a folder a failed run made), else leave it."""
    try:
        folder.rmdir()
    except OSError:
        pass
