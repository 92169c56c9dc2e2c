"""The one inference chain of evaluation (:mod:`innovcnn.eval.evaluate`) and prediction (:mod:`innovcnn.predict`):
PVNet's first pass, its zoomed second pass, RANSAC voting, PnP and the Innovation CNN's refinement.

Frames (docs/design.md, "Pixel and camera conventions"): the *source* image is the full-resolution image with
its camera ``K_src`` (3, 3) in its own pixels, taken from the dataset (``scene_camera.json``) or from the caller;
the network input of a pass is the source warped by a source -> input affine A (3, 3), so the camera of that
input is ``A @ K_src`` (a pinhole matrix for the resize and the zoomed crop). Voting places the keypoints in
input pixels and PnP solves with that camera, so the pose (R, t mm, model to camera) is the source camera's.

Nothing of the ground truth reaches inference: the mask is PVNet's prediction. Voting is seeded by (``ev.seed``,
the batch's first image, stage) (:func:`voting_generator`), so the poses of an image do not depend on what is
voted after them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..config import EvaluateConfig
from ..data.augment import warp_image, zoom_affine
from ..data.dataset import normalize_image
from ..errors import EvaluationError, TrainError
from ..fields import normalize_field
from ..nets.checkpoints import load_checkpoint, model_from_checkpoint, resolve_device
from ..nets.precision import Precision, resolve_precision
from ..pnp import PnPError, solve_pnp
from ..voting import ransac_voting
from .refine import RefineResult, network_innovation, refine

__all__ = ["LoadedModels", "load_models", "PVNetPass", "Inference", "pvnet_outputs", "pvnet_passes",
           "zoom_affines", "pose_from_field", "voting_generator"]


@dataclass
class LoadedModels:
    """What inference runs: the PVNet (eval mode on ``device``), its training resolution (h, w) and zoom (the
    crop's fill, None: no second pass), and optionally an Innovation CNN; ``precision`` is the networks'
    autocast (an :class:`innovcnn.nets.precision.Precision`)."""
    pvnet: torch.nn.Module
    out_hw: tuple
    zoom_fill: float | None
    num_keypoints: int
    device: torch.device
    precision: Precision
    innov: torch.nn.Module | None = None
    kpts_3d: np.ndarray | None = None     # (K, 3) mm, the keypoints the PVNet was trained on (newer checkpoints)
    budgets: dict | None = None           # {"pvnet": budget, "innov": budget}: the checkpoints' training budgets


def load_models(pvnet_ckpt, ev: EvaluateConfig, innov_ckpt=None, device: str | None = None) -> LoadedModels:
    """Load the PVNet (and Innovation CNN) checkpoints for evaluation or prediction; a checkpoint that cannot be
    loaded, or a device that is not there, raises :class:`EvaluationError` naming it."""
    try:
        return _load_models(pvnet_ckpt, ev, innov_ckpt, device)
    except TrainError as exc:              # the checkpoint and device helpers are training's too
        raise EvaluationError(str(exc)) from None


def _load_models(pvnet_ckpt, ev: EvaluateConfig, innov_ckpt, device: str | None) -> LoadedModels:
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
    (:func:`innovcnn.data.augment.zoom_affine`); an empty mask keeps the first pass's affine."""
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


@dataclass
class PVNetPass:
    """PVNet on a batch, its last pass (the zoomed one where the PVNet has one): the input images ``img``
    (B, 3, h, w) normalised, the predicted mask (B, h, w) bool, X(0) = PVNet's field as unit vectors in that
    mask (B, 2K, h, w) float32, the source -> input affines ``affines`` B x (3, 3), the input cameras ``K`` B x
    (3, 3) (``A @ K_src``), and the full-resolution sources the zoomed pass read (None without one)."""
    img: torch.Tensor
    mask: torch.Tensor
    X0: torch.Tensor
    affines: list
    K: list
    sources: list | None


class Inference:
    """The chain for one object's models: :meth:`pvnet` (first and zoomed pass), :meth:`poses` (voting and PnP
    of a field), :meth:`refine` (Algorithm 1); calling it runs all three, as prediction does. Evaluation calls
    the steps one by one, to score and time each.

    Args:
        models: the loaded networks.
        ev: voting, PnP and refinement settings (``ransac_*``, ``inlier_thresh``, ``pnp``, ``alpha``, ``t_max``,
            ``tol``, ``seed``).
        kpts_3d: (K, 3) mm, model frame: the keypoints PnP matches the voted ones with.
    """

    def __init__(self, models: LoadedModels, ev: EvaluateConfig, kpts_3d: np.ndarray):
        self.models, self.ev, self.kpts_3d = models, ev, np.asarray(kpts_3d, np.float64)

    def pvnet(self, img: torch.Tensor, A1: list, sources, K_src: list) -> PVNetPass:
        """PVNet's passes (:func:`pvnet_passes`) on ``img`` (B, 3, h, w), the sources brought to the input size by
        ``A1`` B x (3, 3); ``sources()`` gives the full-resolution images (B x (H0, W0, 3) uint8 RGB) for the
        zoomed pass; ``K_src`` B x (3, 3) the source cameras."""
        img, out, mask, A2, srcs = pvnet_passes(self.models, img, A1, sources)
        return PVNetPass(img=img, mask=mask, X0=normalize_field(out["vertex"]) * mask.unsqueeze(1), affines=A2,
                         K=[A @ K for A, K in zip(A2, K_src)], sources=srcs)

    def poses(self, p: PVNetPass, X: torch.Tensor, first: int, stage: int) -> list[dict]:
        """Voting and PnP (:func:`pose_from_field`) of the field ``X`` (B, 2K, h, w) in the pass's mask, with the
        pass's cameras; the RANSAC stream of (``ev.seed``, ``first``, ``stage``): ``first`` the index of the
        batch's first image, ``stage`` 0 for X(0) and t for X(t). B dicts {"R", "t" mm, "kpts_2d" (K, 2) input
        px, "reason"}."""
        return pose_from_field(p.mask, X, self.kpts_3d, p.K, self.ev,
                               voting_generator(X.device, self.ev.seed, first, stage))

    def refine(self, p: PVNetPass, callback=None) -> RefineResult:
        """Algorithm 1 from X(0) in the pass's mask with the Innovation CNN (:func:`innovcnn.infer.refine.refine`);
        ``callback(t, X(t), active)`` sees every iteration."""
        m, ev = self.models, self.ev
        assert m.innov is not None, "refine() needs the models' Innovation CNN"
        return refine(p.X0, p.mask, network_innovation(m.innov, m.precision.input(p.img), m.precision),
                      alpha=ev.alpha, t_max=ev.t_max, tol=ev.tol, callback=callback)

    def __call__(self, img: torch.Tensor, A1: list, sources, K_src: list, first: int = 0) -> tuple:
        """The whole chain: PVNet, the refinement where there is an Innovation CNN, then the poses of the final
        field (voted as stage ``t_max`` after a refinement, as evaluation votes it). Returns (:class:`PVNetPass`,
        poses, :class:`RefineResult` or None)."""
        p = self.pvnet(img, A1, sources, K_src)
        if self.models.innov is None:
            return p, self.poses(p, p.X0, first, 0), None
        rr = self.refine(p)
        return p, self.poses(p, rr.X, first, self.ev.t_max), rr
