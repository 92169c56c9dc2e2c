"""Evaluation over a test split: the inference chain of :mod:`innovcnn.infer.inference` (PVNet with its predicted
mask, voting, PnP; and, with an Innovation CNN, the refinement of Algorithm 1) scored against the truth, with
per-iteration SD and ADD(-S) against rho = alpha * t (docs/design.md, "Evaluation and reports").

Nothing of the ground truth reaches inference: the mask is PVNet's prediction; the true pose and keypoints
are used only to score. SD is measured over the predicted mask against the true field of the true
keypoints (which is defined at every pixel), so it needs no true mask either.

Per image the result is a dict: ``ok`` (pose found), ``reason`` (why not), ``add`` (mm, ADD or ADD-S as
the object's symmetry says), ``proj`` (px, at the source resolution), ``add_ok``, ``proj_ok``, ``sd``,
``kpt_err`` (mean voted-keypoint error, px at the network's resolution: of the crop in a zoomed pass) and
``kpt_err_src`` (the same in source pixels).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datagen.bop import format as bop

from ..config import EvaluateConfig, min_visib
from ..data.augment import transform_points
from ..data.dataset import DatasetError, PoseDataset, read_image
from ..data.selection import target_indices
from ..errors import EvaluationError
from ..fields import vector_field_torch
from ..infer.inference import Inference, LoadedModels, PVNetPass, load_models
from ..metrics import add_correct, add_s_auto, check_units, is_symmetric, proj, proj_correct, state_distance

log = logging.getLogger(__name__)

__all__ = ["ObjectModel", "load_object_model", "score_pose", "scored_samples", "evaluate_object", "evaluate_models"]


@dataclass
class ObjectModel:
    """What scoring needs of an object: points (N, 3) mm, keypoints (K, 3) mm, diameter mm, symmetry."""
    obj_id: int
    pts: np.ndarray
    kpts_3d: np.ndarray
    diameter: float
    symmetric: bool
    info: dict = field(default_factory=dict)


def load_object_model(root: str | Path, obj_id: int, max_points: int = 3000,
                      kpts_3d: np.ndarray | None = None) -> ObjectModel:
    """The object as scored: the model of ``models_eval/`` (BOP's resampled evaluation models) or else
    ``models/`` (``obj_XXXXXX.ply`` and ``models_info.json``), and ``kpts_3d`` (K, 3) mm, or else the
    dataset's ``keypoints.json``."""
    from datagen.models.mesh import load_mesh

    from ..data.sources import models_dir
    root = Path(root)
    mdir = models_dir(root, ("models_eval", "models"))
    if mdir is None:
        raise EvaluationError(f"{root}: not a BOP dataset (no models_eval/ or models/ with models_info.json)")
    info_all = bop.load_models_info(mdir / "models_info.json")
    if obj_id not in info_all:
        raise EvaluationError(f"{mdir / 'models_info.json'}: no object {obj_id} (objects: {sorted(info_all)})")
    info = info_all[obj_id]
    ply = mdir / f"obj_{obj_id:06d}.ply"
    if not ply.is_file():
        raise EvaluationError(f"{ply}: model file not found")
    mesh = load_mesh(ply, units="mm")
    pts = mesh.vertices
    if len(pts) > max_points:                       # evenly spaced subset, deterministic
        pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(int)]
    if kpts_3d is None:
        kp_file = root / "keypoints.json"
        if not kp_file.is_file():
            raise EvaluationError(f"{kp_file}: file not found (and the checkpoint holds no keypoints)")
        kp = bop.load_keypoints(kp_file)
        if obj_id not in kp:
            raise EvaluationError(f"{kp_file}: no keypoints for object {obj_id}")
        kpts_3d = kp[obj_id]
    return ObjectModel(obj_id=obj_id, pts=pts, kpts_3d=np.asarray(kpts_3d, np.float64),
                       diameter=float(info["diameter"]), symmetric=is_symmetric(info), info=info)


def score_pose(R_est, t_est, R_gt, t_gt, K_src, obj: ObjectModel) -> dict:
    """ADD(-S) in mm and 2D projection in px (at the source camera K_src) with their thresholds."""
    if R_est is None:
        return {"add": None, "proj": None, "add_ok": False, "proj_ok": False}
    err = add_s_auto(R_est, t_est, R_gt, t_gt, obj.pts, obj.symmetric)
    pj = proj(R_est, t_est, R_gt, t_gt, K_src, obj.pts)
    return {"add": float(err), "proj": float(pj), "add_ok": bool(add_correct(err, obj.diameter)),
            "proj_ok": bool(proj_correct(pj))}


def _sd(X: torch.Tensor, mask: torch.Tensor, kpts_gt: torch.Tensor) -> np.ndarray:
    """State distance over ``mask`` (the predicted mask) against the true field of the true keypoints."""
    X_gt = vector_field_torch(mask, kpts_gt.to(X.dtype))
    return np.asarray([float(state_distance(X[b], X_gt[b], mask[b])) if bool(mask[b].any()) else float("nan")
                       for b in range(X.shape[0])])


def _kpt_error(kpts: np.ndarray, gt: np.ndarray) -> float:
    """Mean distance (px) of the voted keypoints that voting placed (non-NaN) to the true ones."""
    d = np.linalg.norm(np.asarray(kpts, np.float64) - np.asarray(gt, np.float64), axis=1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if len(d) else float("nan")


def scored_samples(root: str | Path, obj_id: int, models: LoadedModels, ev: EvaluateConfig) -> tuple:
    """What is scored for ``obj_id``: (the split ``ev.split`` of ``root`` as a :class:`PoseDataset` at the
    models' resolution, the sample indices chosen by the targets file, the image list and ``max_images``, the
    :class:`ObjectModel` with the keypoints the PVNet was trained on)."""
    obj = load_object_model(root, obj_id, kpts_3d=models.kpts_3d)
    try:
        ds = PoseDataset(root, splits=(ev.split,), obj_id=obj_id, out_hw=models.out_hw, augment=None,
                         num_keypoints=models.num_keypoints, min_visib_fract=min_visib(ev), keypoints=obj.kpts_3d)
    except DatasetError as exc:
        raise EvaluationError(str(exc)) from None
    order = target_indices(ds, obj_id, ev.test_targets, ev.image_lists.get(obj_id))
    if ev.max_images:
        order = order[:ev.max_images]
    if not order:
        raise EvaluationError(f"{root}: no test images of object {obj_id} in split '{ev.split}'")
    return ds, order, obj


@torch.no_grad()
def evaluate_object(root: str | Path, obj_id: int, pvnet_ckpt: str | Path, ev: EvaluateConfig,
                    innov_ckpt: str | Path | None = None, device: str | None = None,
                    overlay_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Evaluate PVNet (and PVNet + Innovation) on object ``obj_id`` of ``ev.split``: :func:`load_models`,
    :func:`scored_samples`, :func:`evaluate_models`.
    Returns {"obj_id", "images", "pvnet": [per-image], "innov": [per-image] or None, "curve": {...}}."""
    models = load_models(pvnet_ckpt, ev, innov_ckpt, device)
    ds, order, obj = scored_samples(root, obj_id, models, ev)
    return evaluate_models(models, ds, order, obj, ev, overlay_dir=overlay_dir, progress=progress)


@dataclass
class _Batch:
    """One evaluation batch after PVNet: the index of its first image in the order scored, the samples and where
    they come from, PVNet's pass (:class:`innovcnn.infer.inference.PVNetPass`), the source cameras, the true poses
    and keypoints (input pixels of the pass, numpy and torch), and each pass's scale (input px per source px)."""
    s0: int
    samples: list
    infos: list
    p: PVNetPass
    K_src: list
    gts: list[tuple[np.ndarray, np.ndarray]]
    kpts_np: list
    kpts_gt: torch.Tensor
    scale: list


def _pvnet_batch(chain: Inference, ds, idx: list, s0: int) -> _Batch:
    """Run PVNet's passes on samples ``idx`` of ``ds``."""
    samples = [ds[i] for i in idx]
    infos = [ds.info(int(s["index"])) for s in samples]
    img = torch.stack([s["img"] for s in samples]).to(chain.models.device)
    K_src = [w["K"] for w in infos]            # the dataset's camera (float64), as scene_camera.json holds it
    gts = [(s["R_m2c"].double().numpy(), s["t_m2c"].double().numpy()) for s in samples]
    A1 = [np.vstack([s["affine"].double().numpy(), [0.0, 0.0, 1.0]]) for s in samples]
    cache: dict = {}

    def sources():
        return [cache.setdefault(w["rgb"], read_image(w["rgb"])) for w in infos]
    p = chain.pvnet(img, A1, sources, K_src)
    kpts_np = [transform_points(A, w["kpts_2d"]) for A, w in zip(p.affines, infos)]
    return _Batch(s0=s0, samples=samples, infos=infos, p=p, K_src=K_src, gts=gts, kpts_np=kpts_np,
                  kpts_gt=torch.from_numpy(np.stack(kpts_np)).float().to(chain.models.device),
                  scale=[float(np.sqrt(abs(np.linalg.det(A[:2, :2])))) for A in p.affines])


def _scores(batch: _Batch, poses: list, X: torch.Tensor, obj: ObjectModel) -> tuple:
    """(scores, state distances) of a batch's poses of the field ``X``."""
    scores = [score_pose(q["R"], q["t"], *batch.gts[b], batch.K_src[b], obj) for b, q in enumerate(poses)]
    return scores, _sd(X, batch.p.mask, batch.kpts_gt)


def _poses(chain: Inference, batch: _Batch, X: torch.Tensor, obj: ObjectModel, stage: int) -> tuple:
    """(poses, scores, state distances) of the field ``X`` of a batch; ``stage`` seeds the voting."""
    poses = chain.poses(batch.p, X, batch.s0, stage)
    return (poses, *_scores(batch, poses, X, obj))


def _rows(batch: _Batch, poses, sds, scores, seconds: float) -> list:
    """The per-image rows of a batch's poses."""
    out = []
    for b, p in enumerate(poses):
        ke = _kpt_error(p["kpts_2d"], batch.kpts_np[b])
        out.append({"index": int(batch.samples[b]["index"]), "scene_id": batch.infos[b]["scene_id"],
                    "im_id": batch.infos[b]["im_id"], "reason": p["reason"], "sd": float(sds[b]), **scores[b],
                    "kpt_err": ke, "kpt_err_src": ke / batch.scale[b], "R": p["R"], "t": p["t"], "time_s": seconds})
    return out


class _CurveRecorder:
    """The refinement's callback: poses, scores and state distances at the recorded iterations (t = 0 is
    PVNet's, already computed); the seconds it spent, to leave out of the refinement's time."""

    def __init__(self, chain: Inference, batch: _Batch, obj: ObjectModel, record_ts: set, first: tuple):
        self.chain, self.batch, self.obj, self.record_ts = chain, batch, obj, record_ts
        self.at = {0: first}                      # t -> (sds, scores, poses)
        self.seconds = 0.0

    def __call__(self, t, X, active):
        if t not in self.record_ts or t == 0:
            return
        t0 = time.perf_counter()
        poses, scores, sds = _poses(self.chain, self.batch, X, self.obj, t)
        self.at[t] = (sds, scores, poses)
        self.seconds += time.perf_counter() - t0


def _refined(chain: Inference, batch: _Batch, obj: ObjectModel, recorder: _CurveRecorder, ev: EvaluateConfig,
             t_pv: float, curve: dict) -> tuple:
    """The Innovation CNN's refinement of a batch: (final poses, per-image rows); adds the batch's state
    distances and ADD(-S) at the recorded iterations to ``curve``."""
    t_ref = time.perf_counter()
    rr = chain.refine(batch.p, callback=recorder)
    t_cb = recorder.seconds
    posesT = chain.poses(batch.p, rr.X, batch.s0, ev.t_max)
    t_ref_end = time.perf_counter() - t_cb
    scoresT, sdT = _scores(batch, posesT, rr.X, obj)
    # PVNet's time plus the refinement's (the curve's extra voting at recorded t left out)
    t_in = t_pv + (t_ref_end - t_ref) / len(batch.samples)
    for t in sorted(recorder.record_ts):
        # the callback ran at every t until all images stopped; later t keep the final state
        sds, scores, _ = recorder.at.get(t, (sdT, scoresT, posesT))
        curve["sd"][t] += [float(v) for v in sds]
        curve["add_ok"][t] += [bool(sc["add_ok"]) for sc in scores]
        curve["add"][t] += [sc["add"] for sc in scores]
    rows = []
    for b, r in enumerate(_rows(batch, posesT, sdT, scoresT, t_in)):
        r.update(iterations=int(rr.iterations[b]), converged=bool(rr.converged[b]))
        rows.append(r)
    return posesT, rows


def _overlays(batch: _Batch, shown: set, recorder: _CurveRecorder | None, overlay_ts: list, poses0: list,
              posesT: list) -> list:
    """The overlays of a batch's images among ``shown`` (sample positions): the poses at ``overlay_ts`` with
    a refinement (``recorder``), else PVNet's."""
    out = []
    for b in range(len(batch.samples)):
        if batch.s0 + b not in shown:
            continue
        src = batch.p.sources[b] if batch.p.sources is not None else read_image(batch.infos[b]["rgb"])
        if recorder is not None:
            steps = [(t, recorder.at.get(t, (None, None, posesT))[2][b]) for t in overlay_ts]
        else:
            steps = [(0, poses0[b])]
        out.append({"image": src, "K": batch.K_src[b], "gt": batch.gts[b], "steps": steps,
                    "kpts": [(t, transform_points(np.linalg.inv(batch.p.affines[b]), q["kpts_2d"]))
                             for t, q in steps],
                    "kpts_gt": batch.infos[b]["kpts_2d"]})
    return out


@torch.no_grad()
def evaluate_models(models: LoadedModels, ds: PoseDataset, order: list, obj: ObjectModel, ev: EvaluateConfig,
                    overlay_dir: str | Path | None = None, progress: bool = True) -> dict:
    """The evaluation of :func:`evaluate_object` on samples ``order`` of ``ds`` with loaded models.

    First pass: PVNet on the whole image at its training size. With a zoomed PVNet (``zoom_fill``), a second
    pass on a crop of the full-resolution image around the first pass's mask (the crop's camera is
    ``A @ K_source``, a pinhole matrix); voting, PnP and the Innovation CNN's refinement run on that pass."""
    from tqdm import tqdm
    innov = models.innov
    chain = Inference(models, ev, obj.kpts_3d)
    n = len(order)
    first = ds[order[0]]
    check_units(obj.pts, first["t_m2c"].numpy(), obj.diameter)
    res_pv, res_in, overlays = [], [], []
    overlay_ts = [0, ev.t_max // 3, 2 * ev.t_max // 3, ev.t_max]
    record_ts = set(range(0, ev.t_max + 1, max(1, ev.record_every))) | set(overlay_ts)
    curve: dict[str, Any] = {"t": sorted(record_ts), "sd": {t: [] for t in record_ts},
                             "add_ok": {t: [] for t in record_ts}, "add": {t: [] for t in record_ts}}

    # the images shown: drawn at random (from ev.seed), not chosen by how well they score
    shown = set(np.random.default_rng([ev.seed, obj.obj_id, 11]).choice(n, size=min(ev.overlays, n),
                                                                         replace=False).tolist())
    bar = tqdm(total=n, desc=f"evaluate obj {obj.obj_id}", unit="img", disable=not progress)
    for s0 in range(0, n, ev.batch_size):
        t_batch = time.perf_counter()
        batch = _pvnet_batch(chain, ds, order[s0:s0 + ev.batch_size], s0)
        nb = len(batch.samples)
        poses0, scores0, sd0 = _poses(chain, batch, batch.p.X0, obj, 0)
        t_pv = (time.perf_counter() - t_batch) / nb
        res_pv += _rows(batch, poses0, sd0, scores0, t_pv)
        posesT, recorder = poses0, None
        if innov is not None:
            recorder = _CurveRecorder(chain, batch, obj, record_ts, (sd0, scores0, poses0))
            posesT, rows = _refined(chain, batch, obj, recorder, ev, t_pv, curve)
            res_in += rows
        if overlay_dir is not None:
            overlays += _overlays(batch, shown, recorder, overlay_ts, poses0, posesT)
        bar.update(nb)
    bar.close()
    if overlay_dir is not None:
        from .report import write_overlays
        write_overlays(overlays, obj, Path(overlay_dir), obj.obj_id)
    summary_curve = None
    if innov is not None:
        ts = sorted(record_ts)
        summary_curve = {"t": ts, "rho": [ev.alpha * t for t in ts],
                         "sd": [float(np.nanmean(curve["sd"][t])) for t in ts],
                         "add_acc": [100.0 * float(np.mean(curve["add_ok"][t])) for t in ts]}
    return {"obj_id": obj.obj_id, "images": n, "symmetric": obj.symmetric, "diameter": obj.diameter,
            "zoom": models.zoom_fill is not None,
            "pvnet": res_pv, "innov": res_in if innov is not None else None, "curve": summary_curve,
            "budget": dict(models.budgets or {})}
