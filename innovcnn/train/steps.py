"""The two training steps behind the one loop of :mod:`innovcnn.train.loop`: :class:`PVNetStep` and
:class:`InnovationStep`. Each makes its fresh net (``new_net``), gets what it needs before the first batch
(``prepare``: the frozen PVNet of an Innovation run), takes one batch to its losses and optimiser steps
(``step``) and validates the net (``validate``); the loop, its metrics, validation points and checkpoints know
nothing of the model kind.

Batches are dicts of tensors on the run's device (:func:`innovcnn.train.loader.batch_to_device`): ``img``
(B, 3, h, w) normalised RGB, ``mask`` (B, h, w) uint8 visible mask, ``vertex`` (B, 2K, h, w) the true unit
vector field, ``kpts_2d`` (B, K, 2) pixels of the network input. Losses are returned as detached 0-dim tensors
left on the device (the loop reads them only for a metrics line: no host synchronisation on other steps).

Innovation training (the paper's Sec. "Training Loss"): X(0) comes from a frozen PVNet (``init: pvnet``)
or from the true field of noisy keypoints (``init: gt_noise``), masked by the true visible mask; then T
updates X <- X - alpha * F(I, X) with loss L_innov + gamma * L_state, back-propagated after each update
(``backprop: each``, T optimiser steps per batch) or once at the end (``end``); the state is updated with
the predicted innovation, detached (``update: predicted``) or with the true gradient (``true``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..config import EvaluateConfig, InnovTrainConfig
from ..data.dataset import PoseDataset
from ..errors import TrainError
from ..fields import normalize_field, vector_field_torch
from ..nets.checkpoints import build_model, file_digest, load_checkpoint, model_from_checkpoint
from ..nets.losses import innovation_loss, pvnet_loss
from ..nets.precision import Precision, resolve_precision
from ..nets.resnet import resolve_backbone_weights
from .loader import batch_to_device

__all__ = ["PVNetStep", "InnovationStep", "STEPS", "backward_step", "pvnet_initial_state", "gt_noise_state",
           "innov_step"]


def backward_step(loss, optimizer, scaler=None):
    """loss.backward() and an optimiser step, through the AMP grad scaler when there is one."""
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()


def pvnet_initial_state(pvnet: torch.nn.Module, img: torch.Tensor, mask: torch.Tensor | None = None,
                        prec: Precision | None = None):
    """X(0) from PVNet: its field normalised to unit vectors and masked by ``mask`` (B, H, W), or by
    PVNet's own predicted mask when ``mask`` is None; the net runs under ``prec``'s autocast when given.
    Returns (X0 (B, 2K, H, W) float32, mask used (B, H, W))."""
    if prec is None:
        out = pvnet(img)
    else:
        with prec.autocast():
            out = pvnet(prec.input(img))
    if mask is None:
        mask = out["seg"].argmax(1)
    m = (mask > 0).to(img.dtype).unsqueeze(1)
    return normalize_field(out["vertex"].float()) * m, (mask > 0)


def gt_noise_state(mask: torch.Tensor, kpts_2d: torch.Tensor, noise: float, generator: torch.Generator | None):
    """X(0) as the true field of keypoints (B, K, 2) px moved by gaussian noise of ``noise`` x the image
    diagonal (drawn on the CPU from ``generator``); mask (B, H, W). Returns (B, 2K, H, W) float32."""
    H, W = mask.shape[-2:]
    sigma = noise * math.hypot(H, W)
    eps = torch.randn(kpts_2d.shape, generator=generator, device="cpu").to(kpts_2d.device)
    return vector_field_torch(mask, kpts_2d + sigma * eps)


def innov_step(net, optimizer, img, X0, Xgt, mask, tc: InnovTrainConfig, scaler=None,
               prec: Precision | None = None, as_tensors: bool = False) -> tuple[list, int]:
    """The T inner updates of one batch (the net under ``prec``'s autocast when given; losses in fp32).
    Returns (per-update loss dicts, optimiser steps taken); the values are floats, or with ``as_tensors``
    detached 0-dim tensors left on the device (no host synchronisation)."""
    m = mask.float().unsqueeze(1)
    X = X0 * m
    losses, steps, total = [], 0, None
    for _ in range(tc.T):
        if prec is None:
            out = net(img, X)
        else:
            with prec.autocast():
                out = net(prec.input(img), prec.input(X))
        loss, parts = innovation_loss(out["innov"].float(), None if out["state_rec"] is None else
                                      out["state_rec"].float(), X, Xgt, mask, gamma=tc.gamma,
                                      beta=tc.loss_beta, norm=tc.loss_norm)
        if tc.backprop == "each":
            optimizer.zero_grad(set_to_none=True)
            backward_step(loss, optimizer, scaler)
            steps += 1
        else:
            total = loss if total is None else total + loss
        rec = {"loss": loss.detach(), **{k: v.detach() for k, v in parts.items()}}
        losses.append(rec if as_tensors else {k: float(v) for k, v in rec.items()})
        step_dir = out["innov"].detach().float() if tc.update == "predicted" else (X - Xgt)
        X = (X - tc.alpha * step_dir) * m
    if tc.backprop == "end":
        assert total is not None, "T >= 1 updates"
        optimizer.zero_grad(set_to_none=True)
        backward_step(total / tc.T, optimizer, scaler)
        steps += 1
    return losses, steps


def _field_cosine(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean cosine between predicted and true unit vectors (B, 2K, H, W) over the true mask's pixels."""
    B, C, H, W = pred.shape
    p = normalize_field(pred.float()).view(B, C // 2, 2, H, W)
    g = gt.float().view(B, C // 2, 2, H, W)
    cos = (p * g).sum(2)                                   # (B, K, H, W)
    m = (mask > 0).unsqueeze(1).expand_as(cos)
    return float(cos[m].mean()) if bool(m.any()) else float("nan")


class _Step:
    """What both steps share: the settings ``tc``, the keypoint count, the device and precision (None: fp32,
    for validation alone), the training objects bound by :meth:`bind`, and the validation driver."""
    kind = ""

    def __init__(self, tc, num_keypoints: int, device: torch.device, prec: Precision | None = None):
        self.tc, self.num_keypoints, self.dev, self.prec = tc, int(num_keypoints), device, prec
        self.model: torch.nn.Module | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.scaler = None
        self.record: dict = {}         # what the run's records (checkpoint meta, config.yaml) add for this step

    @property
    def updates_per_batch(self) -> int:
        """Optimiser steps one batch takes (what the learning-rate schedule counts)."""
        return 1

    def new_net(self) -> torch.nn.Module:
        """A fresh net, with torchvision's ImageNet weights in its backbone when ``tc.backbone_weights`` says so."""
        net = build_model(self.kind, self.num_keypoints, self.tc)
        if self.tc.backbone_weights:
            try:
                self._load_backbone(net, resolve_backbone_weights(self.tc.backbone_weights))
            except (OSError, ValueError) as exc:
                raise TrainError(f"{self.kind}.backbone_weights: {exc}") from None
        return net

    def _load_backbone(self, net, path) -> None:
        net.load_torchvision_weights(path)

    def prepare(self, pvnet_ckpt=None) -> None:
        """Get what the steps need before the first batch (nothing here)."""

    def bind(self, model, optimizer, scaler=None) -> None:
        """The module the steps run (eager, DDP-wrapped or compiled), its optimiser and AMP grad scaler."""
        self.model, self.optimizer, self.scaler = model, optimizer, scaler

    def step(self, b: dict, epoch: int, index: int) -> tuple[dict, int]:
        """Train on batch ``b`` (number ``index`` of ``epoch``). Returns (losses as detached 0-dim tensors, or
        (T,) for per-update values; the optimiser steps taken)."""
        raise NotImplementedError

    def _bound(self) -> tuple[torch.nn.Module, torch.optim.Optimizer, Precision]:
        """The module, optimiser and precision a training step runs with (:meth:`bind`, the constructor)."""
        assert self.model is not None and self.optimizer is not None and self.prec is not None, \
            "a training step needs bind() and a precision"
        return self.model, self.optimizer, self.prec

    @torch.no_grad()
    def validate(self, model, data_root, obj_id: int) -> dict | None:
        """Validation on up to ``val_images`` images of the ``val`` split (never ``test``; None when the
        dataset has no ``val``): {"loss", "images", and the step's own figures}; ``model`` may be DDP-wrapped."""
        root = Path(data_root)
        if not (root / "val").is_dir():
            return None
        tc = self.tc
        net = model.module if hasattr(model, "module") else model
        try:
            ds = PoseDataset(root, splits=("val",), obj_id=obj_id, out_hw=(tc.height, tc.width), augment=None,
                             with_vertex=False)
        except ValueError:
            return None
        idx = np.arange(min(len(ds), tc.val_images))
        if not len(idx):
            return None
        prec = self.prec or resolve_precision("fp32", self.dev)
        was = net.training
        net.eval()
        acc = self._val_start()
        losses = []
        for chunk in np.array_split(idx, max(1, len(idx) // tc.batch_size)):
            b = batch_to_device([ds[int(i)] for i in chunk], self.dev)
            losses.append(self._val_batch(net, b, prec, acc))
        res = {"loss": float(np.mean(losses)), "images": int(len(idx))}
        res.update(self._val_figures(net, acc, root, obj_id, ds, idx, prec))
        net.train(was)
        return res

    def _val_start(self) -> dict:
        return {}

    def _val_batch(self, net, b: dict, prec: Precision, acc: dict) -> float:
        """The loss of validation batch ``b``, with the step's own figures added up in ``acc``."""
        raise NotImplementedError

    def _val_figures(self, net, acc: dict, root: Path, obj_id: int, ds, idx, prec: Precision) -> dict:
        return {}


class PVNetStep(_Step):
    """PVNet: segmentation cross-entropy + the field loss; validated by mask IoU, field cosine and, with
    ``val_pose``, ADD(-S), 2D projection, AUC and median keypoint error through the evaluation's own path."""
    kind = "pvnet"

    def _load_backbone(self, net, path) -> None:
        net.encoder.load_torchvision_weights(path)

    def step(self, b: dict, epoch: int, index: int) -> tuple[dict, int]:
        tc = self.tc
        model, optimizer, prec = self._bound()
        with prec.autocast():
            out_ = model(prec.input(b["img"]))
        loss, parts = pvnet_loss({k: v.float() for k, v in out_.items()}, b["mask"], b["vertex"],
                                 tc.loss_beta, tc.loss_norm)
        optimizer.zero_grad(set_to_none=True)
        backward_step(loss, optimizer, self.scaler)
        return {"loss": loss.detach(), **{k: v.detach() for k, v in parts.items()}}, 1

    def _val_start(self) -> dict:
        return {"inter": 0, "union": 0, "cosines": []}

    def _val_batch(self, net, b: dict, prec: Precision, acc: dict) -> float:
        with prec.autocast():
            out = net(prec.input(b["img"]))
        out = {k: v.float() for k, v in out.items()}
        loss = float(pvnet_loss(out, b["mask"], b["vertex"], self.tc.loss_beta, self.tc.loss_norm)[0])
        pred = out["seg"].argmax(1) > 0
        gt = b["mask"] > 0
        acc["inter"] += int((pred & gt).sum())
        acc["union"] += int((pred | gt).sum())
        acc["cosines"].append(_field_cosine(out["vertex"], b["vertex"], b["mask"]))
        return loss

    def _val_figures(self, net, acc: dict, root: Path, obj_id: int, ds, idx, prec: Precision) -> dict:
        tc = self.tc
        res = {"mask_iou": acc["inter"] / acc["union"] if acc["union"] else 0.0,
               "field_cos": float(np.nanmean(acc["cosines"]))}
        if tc.val_pose:
            from ..eval.evaluate import evaluate_models, load_object_model
            from ..eval.report import error_statistics
            from ..infer.inference import LoadedModels
            models = LoadedModels(pvnet=net, out_hw=(tc.height, tc.width),
                                  zoom_fill=tc.zoom.fill if tc.zoom.prob > 0 else None,
                                  num_keypoints=ds.num_keypoints, device=self.dev, precision=prec)
            obj = load_object_model(root, obj_id)
            ev = EvaluateConfig(split="val", batch_size=tc.batch_size)
            rows = evaluate_models(models, ds, [int(i) for i in idx], obj, ev, progress=False)["pvnet"]
            st = error_statistics(rows, obj.diameter)
            res.update(add_s=100.0 * float(np.mean([x["add_ok"] for x in rows])),
                       proj=100.0 * float(np.mean([x["proj_ok"] for x in rows])),
                       auc=st["auc"], median_add_d=st["median_add_d"], median_kpt_err=st["median_kpt_err"])
        return res


class InnovationStep(_Step):
    """The Innovation CNN: T updates of the state from X(0) (a frozen PVNet's field, or the true field of
    noisy keypoints), :func:`innov_step`; validated by the loss of one update from X(0)."""
    kind = "innov"

    def __init__(self, tc, num_keypoints: int, device: torch.device, prec: Precision | None = None):
        super().__init__(tc, num_keypoints, device, prec)
        self.pvnet: torch.nn.Module | None = None      # the frozen PVNet of init: pvnet (prepare)

    @property
    def updates_per_batch(self) -> int:
        return self.tc.T if self.tc.backprop == "each" else 1

    def prepare(self, pvnet_ckpt=None) -> None:
        """Load the frozen PVNet whose field is X(0) (``init: pvnet``) under the run's precision, and record the
        sha1 of its checkpoint (``pvnet_sha1``: what this run is trained on)."""
        if self.tc.init != "pvnet":
            return
        if pvnet_ckpt is None:
            raise TrainError("innov training with init: pvnet needs a PVNet checkpoint (--pvnet or the pvnet stage)")
        pobj = load_checkpoint(pvnet_ckpt, "pvnet")
        if int(pobj["meta"]["num_keypoints"]) != self.num_keypoints:
            raise TrainError(f"{pvnet_ckpt}: PVNet has {pobj['meta']['num_keypoints']} keypoints, the data "
                             f"{self.num_keypoints}")
        assert self.prec is not None, "training runs under a precision"
        pvnet = self.prec.prepare(model_from_checkpoint(pobj, self.dev))
        for p in pvnet.parameters():
            p.requires_grad_(False)
        self.pvnet = pvnet
        self.record = {"pvnet_sha1": file_digest(pvnet_ckpt)}

    def step(self, b: dict, epoch: int, index: int) -> tuple[dict, int]:
        tc = self.tc
        with torch.no_grad():
            if tc.init == "pvnet":
                assert self.pvnet is not None, "prepare() loads the PVNet of init: pvnet"
                X0, _ = pvnet_initial_state(self.pvnet, b["img"], b["mask"], self.prec)
            else:
                # noise from (seed, epoch, batch) alone: a resumed run draws what an uninterrupted one does
                gen = torch.Generator().manual_seed(int(np.random.SeedSequence(
                    [tc.seed, epoch, index, 5]).generate_state(1)[0]))
                X0 = gt_noise_state(b["mask"], b["kpts_2d"], tc.noise, gen)
        recs, n_steps = innov_step(self.model, self.optimizer, b["img"], X0, b["vertex"], b["mask"], tc,
                                   self.scaler, self.prec, as_tensors=True)
        rec_t = {k: torch.stack([r[k] for r in recs]).mean() for k in recs[0]}
        rec_t["loss_per_update"] = torch.stack([r["loss"] for r in recs])
        return rec_t, n_steps

    def _val_batch(self, net, b: dict, prec: Precision, acc: dict) -> float:
        tc = self.tc
        X0 = pvnet_initial_state(self.pvnet, b["img"], b["mask"], prec)[0] if self.pvnet is not None else \
            gt_noise_state(b["mask"], b["kpts_2d"], tc.noise, torch.Generator().manual_seed(0))
        with prec.autocast():
            out = net(prec.input(b["img"]), prec.input(X0))
        out = {k: (None if v is None else v.float()) for k, v in out.items()}
        return float(innovation_loss(out["innov"], out["state_rec"], X0, b["vertex"], b["mask"], gamma=tc.gamma,
                                     beta=tc.loss_beta, norm=tc.loss_norm)[0])


#: the step of each model kind
STEPS: dict[str, type[PVNetStep] | type[InnovationStep]] = {"pvnet": PVNetStep, "innov": InnovationStep}
