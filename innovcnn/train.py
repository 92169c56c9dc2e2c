"""Training PVNet and the Innovation CNN on a datagen dataset, one object per model.

Run layout: ``RUN/<model>/obj_XXXXXX/{checkpoint.pt, metrics.jsonl, config.yaml}``. The checkpoint is
written atomically at the end of every epoch (and when ``max_steps`` stops a run) and holds the weights,
the optimiser, the epoch, the step, the position within the epoch and the config; ``resume`` continues
from exactly that step (the batch order of an epoch derives from (seed, epoch) alone). Checkpoints load
with ``torch.load(weights_only=True)``.

Innovation training (the paper's Sec. "Training Loss"): X(0) comes from a frozen PVNet (``init: pvnet``)
or from the true field of noisy keypoints (``init: gt_noise``), masked by the true visible mask; then T
updates X <- X - alpha * F(I, X) with loss L_innov + gamma * L_state, back-propagated after each update
(``backprop: each``, T optimiser steps per batch) or once at the end (``end``); the state is updated with
the predicted innovation, detached (``update: predicted``) or with the true gradient (``true``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from datagen.config import to_dict
from datagen.files import atomic_write_text

from .budget import budget_record, resolve_threads
from .checkpoints import (
    RUN_NEUTRAL_KEYS,
    build_model,
    config_differences,
    data_digest,
    file_digest,
    load_checkpoint,
    model_from_checkpoint,
    resolve_device,
    run_dir,
    run_lock,
    save_checkpoint,
)
from .config import EvaluateConfig, InnovTrainConfig, learning_rate
from .data import DatasetError, PoseDataset
from .errors import TrainError
from .fields import normalize_field, vector_field_torch
from .loader import _barrier, _distributed, _epoch_batches, _Loader, _stack, ddp_batch_rule, loader_workers
from .losses import innovation_loss, pvnet_loss
from .nets.resnet import resolve_backbone_weights
from .precision import Precision, resolve_precision
from .sources import training_sources

log = logging.getLogger(__name__)

__all__ = ["TrainError", "resolve_device", "save_checkpoint", "load_checkpoint", "build_model", "train",
           "run_dir", "pvnet_initial_state", "innov_step", "backward_step", "config_differences", "data_digest",
           "RUN_NEUTRAL_KEYS", "model_from_checkpoint", "ddp_batch_rule", "loader_workers"]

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
    """X(0) as the true field of keypoints moved by gaussian noise of ``noise`` x the image diagonal."""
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
        optimizer.zero_grad(set_to_none=True)
        backward_step(total / tc.T, optimizer, scaler)
        steps += 1
    return losses, steps


def backward_step(loss, optimizer, scaler=None):
    """loss.backward() and an optimiser step, through the AMP grad scaler when there is one."""
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()


# ------------------------------------------------------------------------------------------ driving


def _field_cosine(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean cosine between predicted and true unit vectors (B, 2K, H, W) over the true mask's pixels."""
    B, C, H, W = pred.shape
    p = normalize_field(pred.float()).view(B, C // 2, 2, H, W)
    g = gt.float().view(B, C // 2, 2, H, W)
    cos = (p * g).sum(2)                                   # (B, K, H, W)
    m = (mask > 0).unsqueeze(1).expand_as(cos)
    return float(cos[m].mean()) if bool(m.any()) else float("nan")


@torch.no_grad()
def validate(kind: str, model, pvnet, data_root, obj_id: int, tc, dev: torch.device,
             prec: Precision | None = None) -> dict | None:
    """Validation on up to ``val_images`` images of the ``val`` split (never ``test``; None when the dataset
    has no ``val``): the loss, and for PVNet the mask IoU, the field cosine and, with ``val_pose``, ADD(-S),
    its AUC and the median keypoint error through the evaluation's own path (zoomed pass included)."""
    root = Path(data_root)
    if not (root / "val").is_dir():
        return None
    net = model.module if hasattr(model, "module") else model
    try:
        ds = PoseDataset(root, splits=("val",), obj_id=obj_id, out_hw=(tc.height, tc.width), augment=None,
                         with_vertex=False)
    except ValueError:
        return None
    idx = np.arange(min(len(ds), tc.val_images))
    if not len(idx):
        return None
    prec = prec or resolve_precision("fp32", dev)
    was = net.training
    net.eval()
    losses, inter, union, cosines = [], 0, 0, []
    for chunk in np.array_split(idx, max(1, len(idx) // tc.batch_size)):
        b = _stack([ds[int(i)] for i in chunk], dev)
        if kind == "pvnet":
            with prec.autocast():
                out = net(prec.input(b["img"]))
            out = {k: v.float() for k, v in out.items()}
            losses.append(float(pvnet_loss(out, b["mask"], b["vertex"], tc.loss_beta, tc.loss_norm)[0]))
            pred = out["seg"].argmax(1) > 0
            gt = b["mask"] > 0
            inter += int((pred & gt).sum())
            union += int((pred | gt).sum())
            cosines.append(_field_cosine(out["vertex"], b["vertex"], b["mask"]))
        else:
            X0 = pvnet_initial_state(pvnet, b["img"], b["mask"], prec)[0] if pvnet is not None else \
                gt_noise_state(b["mask"], b["kpts_2d"], tc.noise, torch.Generator().manual_seed(0))
            with prec.autocast():
                out = net(prec.input(b["img"]), prec.input(X0))
            out = {k: (None if v is None else v.float()) for k, v in out.items()}
            losses.append(float(innovation_loss(out["innov"], out["state_rec"], X0, b["vertex"], b["mask"],
                                                gamma=tc.gamma, beta=tc.loss_beta,
                                                norm=tc.loss_norm)[0]))
    res = {"loss": float(np.mean(losses)), "images": int(len(idx))}
    if kind == "pvnet":
        res["mask_iou"] = inter / union if union else 0.0
        res["field_cos"] = float(np.nanmean(cosines))
        if tc.val_pose:
            from .evaluate import LoadedModels, evaluate_models, load_object_model
            from .report import error_statistics
            models = LoadedModels(pvnet=net, out_hw=(tc.height, tc.width),
                                  zoom_fill=tc.zoom.fill if tc.zoom.prob > 0 else None,
                                  num_keypoints=ds.num_keypoints, device=dev, precision=prec)
            obj = load_object_model(root, obj_id)
            ev = EvaluateConfig(split="val", batch_size=tc.batch_size)
            r = evaluate_models(models, ds, [int(i) for i in idx], obj, ev, progress=False)
            rows = r["pvnet"]
            st = error_statistics(rows, obj.diameter)
            res.update(add_s=100.0 * float(np.mean([x["add_ok"] for x in rows])),
                       proj=100.0 * float(np.mean([x["proj_ok"] for x in rows])),
                       auc=st["auc"], median_add_d=st["median_add_d"], median_kpt_err=st["median_kpt_err"])
    net.train(was)
    return res


def _training_data(data_root, obj_id: int, tc, rdir: Path, fps: tuple[int, bool], write: bool) -> tuple:
    """(the training samples of ``obj_id``, the sources' note or None): ``tc.splits`` of the generated data,
    or ``tc.train_sources`` (:func:`innovcnn.sources.training_sources`)."""
    if tc.train_sources:
        try:
            return training_sources(data_root, obj_id, tc, rdir, fps, write=write)
        except DatasetError as exc:
            raise TrainError(str(exc)) from None
    aug = tc.augment if tc.augment.enable else None
    ds = PoseDataset(data_root, splits=tc.splits, obj_id=obj_id, out_hw=(tc.height, tc.width), augment=aug,
                     seed=tc.seed, with_vertex=False, zoom=tc.zoom)
    if len(ds) == 0:
        raise TrainError(f"{data_root}: no samples of object {obj_id} in {tc.splits}")
    return ds, None


def _new_net(kind: str, K: int, tc) -> torch.nn.Module:
    """A fresh net, with torchvision's ImageNet weights in its backbone when ``tc.backbone_weights`` says so."""
    net = build_model(kind, K, tc)
    if tc.backbone_weights:
        try:
            wpath = resolve_backbone_weights(tc.backbone_weights)
            if kind == "pvnet":
                net.encoder.load_torchvision_weights(wpath)
            else:
                net.load_torchvision_weights(wpath)
        except (OSError, ValueError) as exc:
            raise TrainError(f"{kind}.backbone_weights: {exc}") from None
    return net


def _restore(ckpt_path: Path, kind: str, obj_id: int, K: int, tc, net, optimizer, pvnet_sha1: str | None) -> dict:
    """Load an interrupted run's weights and optimiser into ``net`` and ``optimizer``; refuse other settings,
    another object or keypoints, another frozen PVNet (``pvnet_sha1``, the digest of its checkpoint, for
    Innovation runs), or a checkpoint that does not fit. Returns the checkpoint."""
    try:
        obj = load_checkpoint(ckpt_path, kind)
    except TrainError as exc:
        raise TrainError(f"{exc}; delete it or pass --restart to train from scratch") from None
    m = obj["meta"]
    diff = config_differences(m.get("train_config") or {}, to_dict(tc))
    if diff:
        raise TrainError(f"{ckpt_path}: cannot resume with other settings ({', '.join(diff)}); pass "
                         f"--restart to train from scratch")
    if m.get("pvnet_sha1") != pvnet_sha1:
        raise TrainError(f"{ckpt_path}: was trained on another PVNet (its checkpoint has changed since); pass "
                         f"--restart to train from scratch")
    if int(m["num_keypoints"]) != K or int(m["obj_id"]) != obj_id:
        raise TrainError(f"{ckpt_path}: checkpoint is for object {m['obj_id']} with {m['num_keypoints']} "
                         f"keypoints; the data has object {obj_id} with {K}")
    try:
        net.load_state_dict(obj["model"])
        optimizer.load_state_dict(obj["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise TrainError(f"{ckpt_path}: does not fit this model ({str(exc).splitlines()[0][:160]})") from None
    return obj


def _frozen_pvnet(pvnet_ckpt, K: int, prec: Precision, dev: torch.device) -> torch.nn.Module:
    """The frozen PVNet whose field is X(0) of Innovation training (``init: pvnet``), under ``prec``."""
    if pvnet_ckpt is None:
        raise TrainError("innov training with init: pvnet needs a PVNet checkpoint (--pvnet or the pvnet stage)")
    pobj = load_checkpoint(pvnet_ckpt, "pvnet")
    if int(pobj["meta"]["num_keypoints"]) != K:
        raise TrainError(f"{pvnet_ckpt}: PVNet has {pobj['meta']['num_keypoints']} keypoints, the data {K}")
    pvnet = prec.prepare(model_from_checkpoint(pobj, dev))
    for p in pvnet.parameters():
        p.requires_grad_(False)
    return pvnet


def train(kind: str, data_root: str | Path, out: str | Path, obj_id: int, tc, pipeline_dict: dict | None = None,
          resume: bool = False, device: str | None = None, pvnet_ckpt: str | Path | None = None,
          progress: bool = True, fps: tuple[int, bool] = (8, True)) -> dict:
    """Train one model (``kind`` 'pvnet' or 'innov') for object ``obj_id``. Returns a summary dict.

    ``tc`` is a :class:`PVNetTrainConfig` or :class:`InnovTrainConfig`; ``pvnet_ckpt`` is the frozen PVNet
    for ``init: pvnet``. The run folder is :func:`run_dir` (out, kind, obj_id). With ``tc.train_sources`` the
    samples come from those splits (:mod:`innovcnn.sources`); ``fps`` (num_fps, include_center) makes the
    keypoints when none of them has any."""
    if kind not in ("pvnet", "innov"):
        raise TrainError(f"unknown model kind {kind!r} (pvnet or innov)")
    rank, world, dev = _distributed(resolve_device(device or tc.device))
    rank_batch, lr_factor = ddp_batch_rule(tc, world)
    if world > 1 and rank == 0:
        log.info("DDP: %d ranks x %d samples a step (global batch %d, ddp_batch %s), learning rate x %g",
                 world, rank_batch, rank_batch * world, tc.ddp_batch, lr_factor)
    rdir = run_dir(out, kind, obj_id)
    ckpt_path = rdir / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise TrainError(f"{ckpt_path}: a run exists; pass --resume to continue it or choose another --out")
    workers = loader_workers(tc.num_workers)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(resolve_threads(tc.num_threads, workers))
    try:
        with run_lock(rdir) if rank == 0 else contextlib.nullcontext():
            return _train(kind, data_root, obj_id, tc, rank, world, dev, rank_batch, lr_factor, rdir, ckpt_path,
                          workers, pipeline_dict, resume, pvnet_ckpt, progress, fps)
    finally:
        torch.set_num_threads(threads_before)


def truncate_metrics(path: Path, step: int) -> None:
    """Keep the records of ``metrics.jsonl`` up to ``step`` (the checkpoint a run resumes from; 0 for a fresh
    start): an interrupted run's later lines, and a line cut by a kill, are written again by the resumed
    run. Rewritten atomically; nothing is done when nothing is dropped."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    keep = []
    for line in lines:
        try:
            rec = json.loads(line)
        except ValueError:
            break
        if not line.endswith("\n") or int(rec.get("step", 0)) > step:
            break
        keep.append(line)
    if len(keep) != len(lines):
        atomic_write_text(path, "".join(keep))


def _refuse_non_finite(loss: float, step: int, rdir: Path, scaler=None, net=None) -> None:
    """Stop a run whose loss (or, with ``net``, a weight) is NaN or infinite, before it writes a checkpoint:
    the last finite checkpoint stays and no ``done.json`` is written. With an AMP grad scaler a non-finite
    loss is a step the scaler skips, so only the weights are checked."""
    bad = scaler is None and not math.isfinite(loss)
    if not bad and net is not None:
        bad = not all(bool(torch.isfinite(p).all()) for p in net.parameters())
    if bad:
        kept = "the last checkpoint is kept" if (rdir / "checkpoint.pt").exists() else "no checkpoint written"
        raise TrainError(f"{rdir}: training diverged at step {step} (loss {loss}: not finite); stopped, {kept}; "
                         f"check the training data or lower lr, then --resume or --restart")


class _Clock:
    """Seconds spent in what the training loop waits on: its batches (``data_s``) and validation (``val_s``)."""

    def __init__(self):
        self.data_s = 0.0
        self.val_s = 0.0

    def batches(self, it, dev: torch.device):
        """The batches of ``it`` on ``dev`` (:func:`_stack`), the time spent waiting for each added to data_s."""
        it = iter(it)
        try:
            while True:
                t = time.perf_counter()
                try:
                    b = _stack(next(it), dev)
                except StopIteration:
                    return
                self.data_s += time.perf_counter() - t
                yield b
        finally:                       # a loop left early stops the loader's prefetch thread now
            close = getattr(it, "close", None)
            if close is not None:
                close()


def _train(kind, data_root, obj_id, tc, rank, world, dev, rank_batch, lr_factor, rdir, ckpt_path, workers,
           pipeline_dict, resume, pvnet_ckpt, progress, fps) -> dict:
    """The body of :func:`train`, with this run's intra-op threads set."""
    torch.manual_seed(tc.seed)
    ds, sources_note = _training_data(data_root, obj_id, tc, rdir, fps, write=rank == 0)
    K = ds.num_keypoints
    net = _new_net(kind, K, tc)
    prec = resolve_precision(tc.precision, dev, "auto" if tc.channels_last is None else tc.channels_last)
    net = prec.prepare(net.to(dev))
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.lr)
    epoch0, step, batch0 = 0, 0, 0
    meta_base = {"kind": kind, "obj_id": int(obj_id), "num_keypoints": int(K), "train_config": to_dict(tc),
                 "pipeline": pipeline_dict or {}, "data_root": str(data_root),
                 "kpts_3d": np.asarray(ds.kpts_3d, np.float64).tolist()}
    pvnet, pvnet_sha1 = None, None
    if kind == "innov" and tc.init == "pvnet":
        pvnet = _frozen_pvnet(pvnet_ckpt, K, prec, dev)
        pvnet_sha1 = meta_base["pvnet_sha1"] = file_digest(pvnet_ckpt)    # what this run is trained on
    obj = None
    if resume and ckpt_path.exists():
        obj = _restore(ckpt_path, kind, obj_id, K, tc, net, optimizer, pvnet_sha1)
        m = obj["meta"]
        epoch0, step, batch0 = int(m["epoch"]), int(m["step"]), int(m["batch_in_epoch"])
        log.info("resuming %s object %d at epoch %d, step %d", kind, obj_id, epoch0, step)
    model = net
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)
    # the training steps run the compiled module (tc.compile) or the eager one; both share the parameters, and
    # validation and the checkpoints use the eager module
    step_model = torch.compile(model) if tc.compile else model
    scaler = torch.amp.GradScaler("cuda") if prec.needs_scaler else None
    if obj is not None and scaler is not None and obj.get("scaler"):
        scaler.load_state_dict(obj["scaler"])
    threads = torch.get_num_threads()
    log.info("%s object %d: %d samples, precision %s%s%s on %s, %d threads, %d loader workers", kind, obj_id,
             len(ds), prec.name, ", channels_last" if prec.channels_last else "", ", compiled" if tc.compile else "",
             dev, threads, workers)
    if rank == 0:
        rdir.mkdir(parents=True, exist_ok=True)
        (rdir / "config.yaml").write_text(yaml.safe_dump({"kind": kind, "obj_id": obj_id, "train": to_dict(tc),
                                                          "data": str(data_root),
                                                          "data_digest": data_digest(data_root),
                                                          **({"pvnet_sha1": pvnet_sha1} if pvnet_sha1 else {}),
                                                          **({"sources": sources_note} if sources_note else {})},
                                                         sort_keys=True))
    if rank == 0:                      # lines past the checkpoint (an interrupted run's) are written again
        truncate_metrics(rdir / "metrics.jsonl", step)
    metrics = open(rdir / "metrics.jsonl", "a") if rank == 0 else None
    t_start = time.perf_counter()
    clock = _Clock()                   # validation time is left out of the training time
    steps0 = step
    prior_s = float((obj or {}).get("meta", {}).get("budget", {}).get("train_s", 0.0))   # before a resume

    saved: dict = {}                   # the budget of the last checkpoint (saved at the last step), for the summary

    def budget(steps_now: int) -> dict:
        saved["budget"] = budget_record(steps_now, prior_s + time.perf_counter() - t_start - clock.val_s, threads,
                                        prec.name, tc.compile, str(dev), rank_batch * world, tc.height, tc.width,
                                        tc.net_width, clock.data_s)
        return saved["budget"]
    first_loss = last_loss = last_loss_t = None
    stopped = False
    total_steps = tc.max_steps or None
    loader = _Loader(ds, workers, pin=dev.type == "cuda", prefetch=tc.prefetch)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True      # fixed input sizes: let cuDNN pick its fastest kernels
    bar = tqdm(total=total_steps, initial=step, unit="step", desc=f"{kind} obj {obj_id}",
               disable=not progress or rank != 0)
    try:
        for epoch in range(epoch0, tc.epochs):
            ds.set_epoch(epoch)
            batches = _epoch_batches(len(ds), rank_batch, tc.seed, epoch, rank, world,
                                     getattr(ds, "probabilities", None))
            spe = max(len(batches), 1) * (tc.T if kind == "innov" and tc.backprop == "each" else 1)
            start_b = batch0 if epoch == epoch0 else 0
            model.train()
            run_loss, run_n = 0.0, 0
            epoch_batches = clock.batches(loader.epoch(epoch, batches[start_b:]), dev)
            for bi, b in enumerate(epoch_batches, start=start_b):
                lr = learning_rate(tc, epoch, step, spe) * lr_factor
                for g in optimizer.param_groups:
                    g["lr"] = lr
                if kind == "pvnet":
                    with prec.autocast():
                        out_ = step_model(prec.input(b["img"]))
                    loss, parts = pvnet_loss({k: v.float() for k, v in out_.items()}, b["mask"], b["vertex"],
                                             tc.loss_beta, tc.loss_norm)
                    optimizer.zero_grad(set_to_none=True)
                    backward_step(loss, optimizer, scaler)
                    rec_t = {"loss": loss.detach(), **{k: v.detach() for k, v in parts.items()}}
                    n_steps = 1
                else:
                    with torch.no_grad():
                        if tc.init == "pvnet":
                            X0, _ = pvnet_initial_state(pvnet, b["img"], b["mask"], prec)
                        else:
                            # noise from (seed, epoch, batch) alone: a resumed run draws what an
                            # uninterrupted one does
                            gen = torch.Generator().manual_seed(int(np.random.SeedSequence(
                                [tc.seed, epoch, bi, 5]).generate_state(1)[0]))
                            X0 = gt_noise_state(b["mask"], b["kpts_2d"], tc.noise, gen)
                    recs, n_steps = innov_step(step_model, optimizer, b["img"], X0, b["vertex"], b["mask"], tc, scaler,
                                               prec, as_tensors=True)
                    rec_t = {k: torch.stack([r[k] for r in recs]).mean() for k in recs[0]}
                    rec_t["loss_per_update"] = torch.stack([r["loss"] for r in recs])
                # the losses stay on the device; the host reads them only for a metrics line (every log_every
                # steps), the first step and the epoch's mean: no synchronisation on the other steps
                step += n_steps
                bar.update(n_steps)
                if first_loss is None:
                    first_loss = float(rec_t["loss"])
                last_loss_t = rec_t["loss"]
                run_loss = run_loss + rec_t["loss"]
                run_n += 1
                if metrics is not None and (step - n_steps) // tc.log_every != step // tc.log_every:
                    rec = {k: (v.tolist() if v.ndim else float(v)) for k, v in rec_t.items()}
                    _refuse_non_finite(rec["loss"], step, rdir, scaler)
                    metrics.write(json.dumps({"epoch": epoch, "step": step, "lr": lr, **rec,
                                              "time_s": round(time.perf_counter() - t_start, 2),
                                              "train_s": round(prior_s + time.perf_counter() - t_start
                                                               - clock.val_s, 2),
                                              "data_s": round(clock.data_s, 2),
                                              "threads": torch.get_num_threads()}) + "\n")
                    metrics.flush()
                last = bool(total_steps and step >= total_steps)
                if tc.val_every_steps and (last or (step - n_steps) // tc.val_every_steps != step // tc.val_every_steps):
                    if metrics is not None:        # rank 0, on the unwrapped model; the others wait
                        t_val = time.perf_counter()
                        train_s = prior_s + t_val - t_start - clock.val_s
                        v = validate(kind, model, pvnet, data_root, obj_id, tc, dev, prec)
                        clock.val_s += time.perf_counter() - t_val
                        metrics.write(json.dumps({"epoch": epoch, "step": step, "lr": lr, "val": v,
                                                  "train_s": round(train_s, 2)}) + "\n")
                        metrics.flush()
                    _barrier(world)
                if last:
                    stopped = True
                    _refuse_non_finite(float(run_loss), step, rdir, scaler, net)
                    if rank == 0:
                        save_checkpoint(ckpt_path, model, optimizer, {**meta_base, "epoch": epoch, "step": step,
                                                                      "batch_in_epoch": bi + 1,
                                                                      "budget": budget(step)}, scaler)
                    break
            epoch_batches.close()
            if stopped:
                break
            validating = bool(tc.val_every and (epoch + 1) % tc.val_every == 0)
            if metrics is not None:
                rec = {"epoch": epoch, "step": step, "lr": lr, "epoch_loss": float(run_loss) / max(run_n, 1)}
                if validating:             # rank 0, on the unwrapped model; the others wait at the barrier
                    t_val = time.perf_counter()
                    rec["val"] = validate(kind, model, pvnet, data_root, obj_id, tc, dev, prec)
                    clock.val_s += time.perf_counter() - t_val
                metrics.write(json.dumps(rec) + "\n")
                metrics.flush()
            if validating:
                _barrier(world)
            _refuse_non_finite(float(run_loss), step, rdir, scaler, net)
            if rank == 0:
                save_checkpoint(ckpt_path, model, optimizer, {**meta_base, "epoch": epoch + 1, "step": step,
                                                              "batch_in_epoch": 0, "budget": budget(step)}, scaler)
    finally:
        bar.close()
        if metrics is not None:
            metrics.close()
    if last_loss_t is not None:
        last_loss = float(last_loss_t)
    secs = time.perf_counter() - t_start - clock.val_s
    _barrier(world)                    # every rank has finished and rank 0 has saved
    summary = {"kind": kind, "obj_id": obj_id, "rank": rank, "steps": step, "seconds": round(secs, 1), "device": str(dev),
               "precision": prec.name, "validation_seconds": round(clock.val_s, 1),
               "first_loss": first_loss, "last_loss": last_loss, "checkpoint": str(ckpt_path), "samples": len(ds),
               "threads": threads, "loader_workers": workers, "data_wait_s": round(clock.data_s, 1),
               "steps_this_run": step - steps0,
               "budget": saved.get("budget") or budget(step)}
    log.info("%s object %d: %d steps in %.1f s on %s, loss %.4g -> %.4g", kind, obj_id, step, secs, dev,
             first_loss or float("nan"), last_loss or float("nan"))
    return summary
