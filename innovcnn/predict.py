"""Pose estimates on new images: load the trained models once, call them on images of any size.

``Predictor(data_root, runs, objects)`` loads, per object, the PVNet (and the Innovation CNN) of a runs folder
and the object's model (``models/``, ``keypoints.json``) from the dataset the models were trained on. Calling
it on an (H, W, 3) uint8 RGB image with its camera K (3, 3) returns one estimate per object: the image is
brought to the networks' input size by the extent-preserving resize (K follows as ``A @ K``), PVNet runs (with
its zoomed second pass when trained for it), voting and PnP give X(0)'s pose, and the Innovation CNN refines
the field (Algorithm 1) unless ``refine=False``. Images read from files go through the evaluation's own
decoding (:meth:`Predictor.predict_file`), so a test image gives the pose ``innovcnn evaluate`` gives.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from .augment import resize_affine, transform_points, warp_image
from .checkpoints import run_dir
from .config import EvaluateConfig
from .data import jpeg_reduction, normalize_image, read_image
from .evaluate import EvaluationError, load_models, load_object_model, pose_from_field, pvnet_passes, voting_generator
from .fields import normalize_field
from .refine import network_innovation, refine

log = logging.getLogger(__name__)

__all__ = ["Predictor", "parse_K", "draw_prediction", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def parse_K(spec: str) -> np.ndarray:
    """K (3, 3) from ``fx,fy,cx,cy`` or a JSON file: a 3x3 or 9-number list, ``{"K": ...}``, ``{"cam_K": ...}``
    (BOP scene_camera entry) or ``{"fx", "fy", "cx", "cy"}`` (BOP camera.json). Raises ValueError (one line)."""
    parts = spec.split(",")
    if len(parts) == 4:
        try:
            fx, fy, cx, cy = (float(v) for v in parts)
        except ValueError:
            raise ValueError(f"--K {spec!r}: expected fx,fy,cx,cy as numbers") from None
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
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.all(np.isfinite(K))):
        raise ValueError(f"--K {spec}: fx and fy must be positive and finite")
    return K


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
        self.models, self.objects = {}, {}
        for oid in objects:
            pv = run_dir(runs, "pvnet", oid) / "checkpoint.pt"
            if not pv.is_file():
                raise EvaluationError(f"{pv}: no PVNet checkpoint for object {oid}")
            inn = run_dir(runs, "innov", oid) / "checkpoint.pt"
            self.models[oid] = load_models(pv, self.ev, inn if refine and inn.is_file() else None, device)
            if refine and not inn.is_file():
                log.warning("object %d: no Innovation CNN checkpoint (%s): PVNet's pose only", oid, inn)
            self.objects[oid] = load_object_model(data_root, oid, kpts_3d=self.models[oid].kpts_3d)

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
        out = []
        for oid in (objects or list(self.models)):
            t0 = time.perf_counter()
            m, obj = self.models[oid], self.objects[oid]
            A1 = resize_affine(image.shape[:2], m.out_hw)
            x = first_pass if first_pass is not None else warp_image(image, A1, m.out_hw)
            img = torch.from_numpy(normalize_image(x))[None].to(m.device)
            img, o, pmask, (A2,), _ = pvnet_passes(m, img, [A1], lambda: [image])
            K_out = A2 @ K
            X = normalize_field(o["vertex"]) * pmask.unsqueeze(1)
            stage = 0
            if m.innov is not None:
                rr = refine(X, pmask, network_innovation(m.innov, m.precision.input(img), m.precision),
                            alpha=self.ev.alpha, t_max=self.ev.t_max, tol=self.ev.tol)
                X, stage = rr.X, self.ev.t_max
            (p,) = pose_from_field(pmask, X, obj.kpts_3d, [K_out], self.ev,
                                   voting_generator(m.device, self.ev.seed, seed_index, stage))
            kp = transform_points(np.linalg.inv(A2), p["kpts_2d"])
            n_in = int(np.isfinite(p["kpts_2d"]).all(axis=1).sum())
            out.append({"obj_id": int(oid), "R": p["R"], "t": p["t"], "reason": p["reason"],
                        "score": n_in / len(obj.kpts_3d), "inliers": n_in, "kpts_2d": kp,
                        "refined": m.innov is not None, "seconds": time.perf_counter() - t0})
        return out

    def predict_file(self, path: str | Path, K: np.ndarray, objects=None, seed_index: int = 0) -> tuple:
        """Read an image file and predict as the evaluation does (a JPEG's first pass decoded at a reduced
        size where the input is that much smaller). Returns (image (H, W, 3) uint8 RGB, estimates)."""
        image = read_image(str(path))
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
    from datagen.inspection import box_corners, draw_box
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
