"""Evaluation over a test split: PVNet inference with its predicted mask, voting, PnP, metrics; and, with an
Innovation CNN, the refinement of Algorithm 1 with per-iteration SD and ADD(-S) against rho = alpha * t.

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

import cv2
import numpy as np
import torch

from datagen import bop

from . import metrics as M
from .augment import transform_points, warp_image, zoom_affine
from .checkpoints import load_checkpoint, model_from_checkpoint, resolve_device
from .config import EvaluateConfig, min_visib
from .data import DatasetError, PoseDataset, normalize_image, read_image
from .errors import InnovcnnError
from .fields import normalize_field, vector_field_torch
from .pnp import PnPError, solve_pnp
from .precision import resolve_precision
from .refine import network_innovation, refine
from .selection import target_indices
from .voting import ransac_voting

log = logging.getLogger(__name__)

__all__ = ["ObjectModel", "load_object_model", "pose_from_field", "score_pose", "evaluate_object",
           "evaluate_models", "load_models", "LoadedModels", "zoom_affines", "EvaluationError"]


class EvaluationError(InnovcnnError):
    """Evaluation cannot start (no data, no checkpoint, units that disagree); one line."""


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
    from datagen.mesh import load_mesh

    from .sources import models_dir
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
                       diameter=float(info["diameter"]), symmetric=M.is_symmetric(info), info=info)


def pose_from_field(mask: torch.Tensor, X: torch.Tensor, kpts_3d: np.ndarray, K_list: list, ev: EvaluateConfig,
                    generator: torch.Generator | None = None) -> list[dict]:
    """Voting then PnP for a batch. mask (B, H, W), X (B, 2K, H, W), K_list B x (3, 3) at the field's
    resolution. Returns B dicts {"R", "t", "kpts_2d", "reason"} (R, t None on failure)."""
    kpts, cov, info = ransac_voting(mask, X, num_hyp=ev.ransac_hyp, max_rounds=ev.ransac_rounds,
                                    inlier_thresh=ev.inlier_thresh, generator=generator, return_info=True)
    reasons = info["reasons"]                 # voting_failures' reasons, from the same pass over the mask
    kpts, cov = kpts.detach().cpu().double().numpy(), cov.detach().cpu().double().numpy()
    out = []
    for b in range(mask.shape[0]):
        res = {"R": None, "t": None, "kpts_2d": kpts[b], "reason": reasons[b]}
        if reasons[b] is None:
            try:        # solve_pnp leaves out keypoints that voting could not place (NaN)
                R, t = solve_pnp(kpts_3d, kpts[b], K_list[b], cov=cov[b] if ev.pnp == "uncertainty" else None,
                                 method=ev.pnp)
                res["R"], res["t"] = R, t
            except PnPError as exc:
                res["reason"] = f"pnp: {exc}"
        out.append(res)
    return out


def voting_generator(device, seed: int, first: int, stage: int) -> torch.Generator:
    """The RANSAC generator of one voting call: seeded from (seed, the batch's first image, stage), with stage 0
    for PVNet's X(0) and t for iteration t (the final state is voted as t_max, so the table's result is the
    curve's last point); so PVNet's poses do not depend on whether (or how long) the Innovation CNN is
    evaluated after it."""
    state = np.random.SeedSequence([int(seed), int(first), int(stage)]).generate_state(2, np.uint32)
    return torch.Generator(device=device).manual_seed(int(state[0]) << 32 | int(state[1]))


def score_pose(R_est, t_est, R_gt, t_gt, K_src, obj: ObjectModel) -> dict:
    """ADD(-S) in mm and 2D projection in px (at the source camera K_src) with their thresholds."""
    if R_est is None:
        return {"add": None, "proj": None, "add_ok": False, "proj_ok": False}
    err = M.add_s_auto(R_est, t_est, R_gt, t_gt, obj.pts, obj.symmetric)
    pj = M.proj(R_est, t_est, R_gt, t_gt, K_src, obj.pts)
    return {"add": float(err), "proj": float(pj), "add_ok": bool(M.add_correct(err, obj.diameter)),
            "proj_ok": bool(M.proj_correct(pj))}


def _sd(X: torch.Tensor, mask: torch.Tensor, kpts_gt: torch.Tensor) -> np.ndarray:
    """State distance over ``mask`` (the predicted mask) against the true field of the true keypoints."""
    X_gt = vector_field_torch(mask, kpts_gt.to(X.dtype))
    return np.asarray([float(M.state_distance(X[b], X_gt[b], mask[b])) if bool(mask[b].any()) else float("nan")
                       for b in range(X.shape[0])])


def _source_K(sample_K: torch.Tensor, affine: torch.Tensor) -> np.ndarray:
    """Camera of the source image: K_out = A @ K_src, so K_src = A^-1 @ K_out."""
    A = np.eye(3)
    A[:2] = affine.cpu().double().numpy()
    return np.linalg.solve(A, sample_K.cpu().double().numpy())


def _largest_component_box(mask: np.ndarray):
    """Centre and size (pixels) of the box of the largest 8-connected component of a (h, w) bool mask."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = (float(v) for v in stats[k, :4])
    return np.array([x + (w - 1) / 2, y + (h - 1) / 2]), np.array([w, h])


def zoom_affines(pmask: torch.Tensor, affines: list, out_hw: tuple[int, int], fill: float) -> list:
    """The second pass's source -> crop affines (3, 3): the box of the largest component of each first-pass
    mask (B, h, w), taken back to source pixels through that pass's affine, zoomed as in training
    (:func:`innovcnn.augment.zoom_affine`); an empty mask keeps the first pass's affine."""
    out = []
    masks = pmask.cpu().numpy()
    for b, A1 in enumerate(affines):
        box = _largest_component_box(masks[b])
        if box is None:
            out.append(A1)
            continue
        c, size = box
        A1i = np.linalg.inv(A1)
        c_src = A1i[:2, :2] @ c + A1i[:2, 2]
        size_src = size / np.sqrt(abs(np.linalg.det(A1[:2, :2])))
        out.append(zoom_affine(c_src, size_src, out_hw, fill))
    return out


def _kpt_error(kpts: np.ndarray, gt: np.ndarray) -> float:
    """Mean distance (px) of the voted keypoints that voting placed (non-NaN) to the true ones."""
    d = np.linalg.norm(np.asarray(kpts, np.float64) - np.asarray(gt, np.float64), axis=1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if len(d) else float("nan")


@dataclass
class LoadedModels:
    """What evaluation runs: the PVNet (eval mode on ``device``), its training resolution and zoom, and
    optionally an Innovation CNN; ``precision`` is the networks' autocast."""
    pvnet: torch.nn.Module
    out_hw: tuple
    zoom_fill: float | None
    num_keypoints: int
    device: torch.device
    precision: object
    innov: torch.nn.Module | None = None
    kpts_3d: np.ndarray | None = None     # (K, 3) mm, the keypoints the PVNet was trained on (newer checkpoints)
    budgets: dict | None = None           # {"pvnet": budget, "innov": budget}: the checkpoints' training budgets


def load_models(pvnet_ckpt, ev: EvaluateConfig, innov_ckpt=None, device: str | None = None) -> LoadedModels:
    """Load the PVNet (and Innovation CNN) checkpoints for evaluation."""
    dev = resolve_device(device or ev.device)
    pobj = load_checkpoint(pvnet_ckpt, "pvnet")
    tcfg = pobj["meta"]["train_config"]
    prec = resolve_precision(ev.precision, dev)
    pvnet = prec.prepare(model_from_checkpoint(pobj, dev))
    zoom = tcfg.get("zoom") or {}
    fill = float(zoom["fill"]) if ev.zoom and float(zoom.get("prob", 0.0)) > 0 else None
    innov = None
    K = int(pobj["meta"]["num_keypoints"])
    if innov_ckpt is not None:
        iobj = load_checkpoint(innov_ckpt, "innov")
        if int(iobj["meta"]["num_keypoints"]) != K:
            raise EvaluationError(f"{innov_ckpt}: {iobj['meta']['num_keypoints']} keypoints, the PVNet {K}")
        innov = prec.prepare(model_from_checkpoint(iobj, dev))
    kp = pobj["meta"].get("kpts_3d")
    return LoadedModels(pvnet=pvnet, out_hw=(int(tcfg["height"]), int(tcfg["width"])), zoom_fill=fill,
                        num_keypoints=K, device=dev, precision=prec, innov=innov,
                        kpts_3d=None if kp is None else np.asarray(kp, np.float64),
                        budgets={"pvnet": pobj["meta"].get("budget"),
                                 **({"innov": iobj["meta"].get("budget")} if innov is not None else {})})


def pvnet_outputs(models: LoadedModels, img: torch.Tensor) -> dict:
    """PVNet's outputs in fp32 for a (B, 3, h, w) batch, the net under the models' precision."""
    with models.precision.autocast():
        o = models.pvnet(models.precision.input(img))
    return {k: v.float() for k, v in o.items()}


def pvnet_passes(models: LoadedModels, img: torch.Tensor, A1: list, sources) -> tuple:
    """PVNet's first pass on ``img`` (B, 3, h, w), the whole images brought to the training size by the
    source -> output affines ``A1`` (3, 3), and with a zoomed PVNet the second pass on crops of the
    full-resolution images that ``sources()`` returns (B x (H0, W0, 3) uint8 RGB; called only then).
    Returns (image batch of the last pass, its outputs, its mask (B, h, w) bool, its affines A2, the
    sources or None)."""
    out = pvnet_outputs(models, img)
    pmask = out["seg"].argmax(1) > 0
    if models.zoom_fill is None:
        return img, out, pmask, A1, None
    A2 = zoom_affines(pmask, A1, models.out_hw, models.zoom_fill)
    srcs = sources()
    img = torch.from_numpy(np.stack([normalize_image(warp_image(src, A, models.out_hw))
                                     for src, A in zip(srcs, A2)])).to(img.device)
    out = pvnet_outputs(models, img)
    return img, out, out["seg"].argmax(1) > 0, A2, srcs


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
    """One evaluation batch after PVNet: the samples and where they come from, the last pass's images, mask
    and affines (source -> network input), the cameras (source, network input), the true poses and keypoints."""
    s0: int
    samples: list
    infos: list
    img: torch.Tensor
    pmask: torch.Tensor
    A2: list
    srcs: list | None
    K_src: list
    K_out: list
    gts: list
    kpts_np: list
    kpts_gt: torch.Tensor
    scale: list
    X0: torch.Tensor


def _pvnet_batch(models: LoadedModels, ds, idx: list, s0: int) -> _Batch:
    """Run PVNet's passes on samples ``idx`` of ``ds``."""
    samples = [ds[i] for i in idx]
    infos = [ds.info(int(s["index"])) for s in samples]
    img = torch.stack([s["img"] for s in samples]).to(models.device)
    K_src = [_source_K(s["K"], s["affine"]) for s in samples]
    gts = [(s["R_m2c"].double().numpy(), s["t_m2c"].double().numpy()) for s in samples]
    A1 = [np.vstack([s["affine"].double().numpy(), [0.0, 0.0, 1.0]]) for s in samples]
    cache: dict = {}

    def sources():
        return [cache.setdefault(w["rgb"], read_image(w["rgb"])) for w in infos]
    img, out, pmask, A2, srcs = pvnet_passes(models, img, A1, sources)
    kpts_np = [transform_points(A, w["kpts_2d"]) for A, w in zip(A2, infos)]
    return _Batch(s0=s0, samples=samples, infos=infos, img=img, pmask=pmask, A2=A2, srcs=srcs, K_src=K_src,
                  K_out=[A @ K for A, K in zip(A2, K_src)], gts=gts, kpts_np=kpts_np,
                  kpts_gt=torch.from_numpy(np.stack(kpts_np)).float().to(models.device),
                  scale=[float(np.sqrt(abs(np.linalg.det(A[:2, :2])))) for A in A2],
                  X0=normalize_field(out["vertex"]) * pmask.unsqueeze(1))


def _poses(batch: _Batch, X: torch.Tensor, obj: ObjectModel, ev: EvaluateConfig, stage: int) -> tuple:
    """(poses, scores, state distances) of the field ``X`` of a batch; ``stage`` seeds the voting."""
    poses = pose_from_field(batch.pmask, X, obj.kpts_3d, batch.K_out, ev,
                            voting_generator(X.device, ev.seed, batch.s0, stage))
    scores = [score_pose(q["R"], q["t"], *batch.gts[b], batch.K_src[b], obj) for b, q in enumerate(poses)]
    return poses, scores, _sd(X, batch.pmask, batch.kpts_gt)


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

    def __init__(self, batch: _Batch, obj: ObjectModel, ev: EvaluateConfig, record_ts: set, first: tuple):
        self.batch, self.obj, self.ev, self.record_ts = batch, obj, ev, record_ts
        self.at = {0: first}                      # t -> (sds, scores, poses)
        self.seconds = 0.0

    def __call__(self, t, X, active):
        if t not in self.record_ts or t == 0:
            return
        t0 = time.perf_counter()
        poses, scores, sds = _poses(self.batch, X, self.obj, self.ev, t)
        self.at[t] = (sds, scores, poses)
        self.seconds += time.perf_counter() - t0


@torch.no_grad()
def evaluate_models(models: LoadedModels, ds: PoseDataset, order: list, obj: ObjectModel, ev: EvaluateConfig,
                    overlay_dir: str | Path | None = None, progress: bool = True) -> dict:
    """The evaluation of :func:`evaluate_object` on samples ``order`` of ``ds`` with loaded models.

    First pass: PVNet on the whole image at its training size. With a zoomed PVNet (``zoom_fill``), a second
    pass on a crop of the full-resolution image around the first pass's mask (the crop's camera is
    ``A @ K_source``, a pinhole matrix); voting, PnP and the Innovation CNN's refinement run on that pass."""
    from tqdm import tqdm
    prec, innov = models.precision, models.innov
    n = len(order)
    first = ds[order[0]]
    M.check_units(obj.pts, first["t_m2c"].numpy(), obj.diameter)
    res_pv, res_in, overlays = [], [], []
    overlay_ts = [0, ev.t_max // 3, 2 * ev.t_max // 3, ev.t_max]
    record_ts = set(range(0, ev.t_max + 1, max(1, ev.record_every))) | set(overlay_ts)
    curve = {"t": sorted(record_ts), "sd": {t: [] for t in record_ts}, "add_ok": {t: [] for t in record_ts},
             "add": {t: [] for t in record_ts}}

    # the images shown: drawn at random (from ev.seed), not chosen by how well they score
    shown = set(np.random.default_rng([ev.seed, obj.obj_id, 11]).choice(n, size=min(ev.overlays, n),
                                                                         replace=False).tolist())
    bar = tqdm(total=n, desc=f"evaluate obj {obj.obj_id}", unit="img", disable=not progress)
    for s0 in range(0, n, ev.batch_size):
        t_batch = time.perf_counter()
        batch = _pvnet_batch(models, ds, order[s0:s0 + ev.batch_size], s0)
        nb = len(batch.samples)
        poses0, scores0, sd0 = _poses(batch, batch.X0, obj, ev, 0)
        t_pv = (time.perf_counter() - t_batch) / nb
        res_pv += _rows(batch, poses0, sd0, scores0, t_pv)
        posesT, recorder = poses0, None
        if innov is not None:
            recorder = _CurveRecorder(batch, obj, ev, record_ts, (sd0, scores0, poses0))
            t_ref = time.perf_counter()
            rr = refine(batch.X0, batch.pmask, network_innovation(innov, prec.input(batch.img), prec), alpha=ev.alpha,
                        t_max=ev.t_max, tol=ev.tol, callback=recorder)
            t_cb = recorder.seconds
            posesT = pose_from_field(batch.pmask, rr.X, obj.kpts_3d, batch.K_out, ev,
                                     voting_generator(batch.X0.device, ev.seed, s0, ev.t_max))
            t_ref_end = time.perf_counter() - t_cb
            sdT = _sd(rr.X, batch.pmask, batch.kpts_gt)
            scoresT = [score_pose(q["R"], q["t"], *batch.gts[b], batch.K_src[b], obj) for b, q in enumerate(posesT)]
            # PVNet's time plus the refinement's (the curve's extra voting at recorded t left out)
            t_in = t_pv + (t_ref_end - t_ref) / nb
            for t in sorted(record_ts):
                # the callback ran at every t until all images stopped; later t keep the final state
                sds, scores, _ = recorder.at.get(t, (sdT, scoresT, posesT))
                curve["sd"][t] += [float(v) for v in sds]
                curve["add_ok"][t] += [bool(sc["add_ok"]) for sc in scores]
                curve["add"][t] += [sc["add"] for sc in scores]
            for b, r in enumerate(_rows(batch, posesT, sdT, scoresT, t_in)):
                r.update(iterations=int(rr.iterations[b]), converged=bool(rr.converged[b]))
                res_in.append(r)
        if overlay_dir is not None:
            for b in range(nb):
                if s0 + b not in shown:
                    continue
                src = batch.srcs[b] if batch.srcs is not None else read_image(batch.infos[b]["rgb"])
                if recorder is not None:
                    steps = [(t, recorder.at.get(t, (None, None, posesT))[2][b]) for t in overlay_ts]
                else:
                    steps = [(0, poses0[b])]
                overlays.append({"image": src, "K": batch.K_src[b], "gt": batch.gts[b], "steps": steps,
                                 "kpts": [(t, transform_points(np.linalg.inv(batch.A2[b]), q["kpts_2d"]))
                                          for t, q in steps],
                                 "kpts_gt": batch.infos[b]["kpts_2d"]})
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
