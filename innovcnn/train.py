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

import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from datagen.config import to_dict

from .config import InnovTrainConfig, PVNetTrainConfig, learning_rate
from .data import PoseDataset
from .fields import normalize_field, vector_field_torch
from .losses import innovation_loss, pvnet_loss
from .nets.innovation import InnovationCNN
from .nets.pvnet import PVNet

log = logging.getLogger(__name__)

__all__ = ["TrainError", "resolve_device", "save_checkpoint", "load_checkpoint", "build_model", "train",
           "run_dir", "pvnet_initial_state", "innov_step", "backward_step"]

CKPT_VERSION = 1


class TrainError(ValueError):
    """Training cannot start: bad data, bad checkpoint, unavailable device. One-line message."""


def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainError("device 'cuda' requested but torch sees no CUDA device")
    return torch.device(name)


def run_dir(out: str | Path, model: str, obj_id: int) -> Path:
    return Path(out) / model / f"obj_{obj_id:06d}"


# ---------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, model: torch.nn.Module, optimizer, meta: dict) -> None:
    """Atomic torch.save of {"model", "optimizer", "meta"}; ``meta`` holds only plain types."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = model.module if hasattr(model, "module") else model
    obj = {"format": "innovcnn-checkpoint", "version": CKPT_VERSION, "model": net.state_dict(),
           "optimizer": optimizer.state_dict() if optimizer is not None else {}, "meta": meta}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, kind: str | None = None, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``); a missing, corrupt or
    foreign file, or one of another model kind, raises :class:`TrainError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise TrainError(f"{path}: checkpoint not found")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or unsafe files
        raise TrainError(f"{path}: not a loadable checkpoint ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:160] if str(exc) else ''})") from None
    if not isinstance(obj, dict) or obj.get("format") != "innovcnn-checkpoint" or "model" not in obj:
        raise TrainError(f"{path}: not an innovcnn checkpoint (a foreign file?)")
    got = obj.get("meta", {}).get("kind")
    if kind is not None and got != kind:
        raise TrainError(f"{path}: checkpoint of a '{got}' model, expected '{kind}'")
    return obj


def build_model(kind: str, num_keypoints: int, tc) -> torch.nn.Module:
    if kind == "pvnet":
        return PVNet(num_keypoints=num_keypoints, width=tc.net_width)
    return InnovationCNN(num_keypoints=num_keypoints, use_autoencoder=tc.autoencoder,
                         coord_channels=tc.coord_channels, width=tc.net_width)


def model_from_checkpoint(obj: dict, device: torch.device) -> torch.nn.Module:
    """Rebuild the model a checkpoint describes and load its weights (strict)."""
    meta = obj["meta"]
    cls = PVNetTrainConfig if meta["kind"] == "pvnet" else InnovTrainConfig
    fields = {f.name for f in dataclasses.fields(cls)}
    tc = cls(**{k: v for k, v in meta["train_config"].items() if k in fields and k != "augment"})
    net = build_model(meta["kind"], int(meta["num_keypoints"]), tc)
    try:
        net.load_state_dict(obj["model"])
    except RuntimeError as exc:
        raise TrainError(f"checkpoint weights do not fit the model ({str(exc).splitlines()[0][:160]})") from None
    return net.to(device).eval()


# ------------------------------------------------------------------------------------------- steps


def pvnet_initial_state(pvnet: torch.nn.Module, img: torch.Tensor, mask: torch.Tensor | None = None):
    """X(0) from PVNet: its field normalised to unit vectors and masked by ``mask`` (B, H, W), or by
    PVNet's own predicted mask when ``mask`` is None. Returns (X0 (B, 2K, H, W), mask used (B, H, W))."""
    out = pvnet(img)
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


def innov_step(net, optimizer, img, X0, Xgt, mask, tc: InnovTrainConfig, scaler=None, amp=False) -> tuple[list, int]:
    """The T inner updates of one batch. Returns (per-update loss dicts, optimiser steps taken)."""
    m = mask.float().unsqueeze(1)
    X = X0 * m
    losses, steps, total = [], 0, None
    for _ in range(tc.T):
        with torch.autocast(device_type=img.device.type, dtype=torch.float16, enabled=amp):
            out = net(img, X)
        loss, parts = innovation_loss(out["innov"].float(), None if out["state_rec"] is None else
                                      out["state_rec"].float(), X, Xgt, mask, gamma=tc.gamma)
        if tc.backprop == "each":
            optimizer.zero_grad(set_to_none=True)
            backward_step(loss, optimizer, scaler)
            steps += 1
        else:
            total = loss if total is None else total + loss
        losses.append({"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in parts.items()}})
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


def _distributed() -> tuple[int, int]:
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend=backend)
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    rank = torch.distributed.get_rank() if ws > 1 else 0
    return rank, ws


def _epoch_batches(n: int, batch: int, seed: int, epoch: int, rank: int, world: int) -> list[np.ndarray]:
    """The batches of an epoch: a permutation from (seed, epoch), this rank's share, full batches only
    (a dataset smaller than a batch gives one short batch)."""
    perm = np.random.default_rng([seed, epoch, 7]).permutation(n)
    perm = perm[rank::world]
    nb = len(perm) // batch
    if nb == 0:
        return [perm] if len(perm) else []
    return [perm[i * batch:(i + 1) * batch] for i in range(nb)]


def _list_collate(samples: list) -> list:
    return samples


class _Loader:
    """Batches of given indices, loaded in parallel by a DataLoader over a batch-index sampler."""

    def __init__(self, ds: PoseDataset, batches: list, workers: int):
        self.ds, self.batches, self.workers = ds, batches, workers

    def __iter__(self):
        if self.workers <= 0:
            for b in self.batches:
                yield [self.ds[int(i)] for i in b]
            return
        from torch.utils.data import DataLoader
        from .data import worker_init_fn
        dl = DataLoader(self.ds, batch_sampler=[list(map(int, b)) for b in self.batches],
                        num_workers=self.workers, collate_fn=_list_collate, worker_init_fn=worker_init_fn,
                        persistent_workers=False)
        yield from dl


def _stack(samples: list, device: torch.device) -> dict:
    """Batch the samples on ``device``; the vector-field target is computed there from the augmented mask
    and keypoints (the loader leaves it out: it is most of a sample's bytes)."""
    b = {k: torch.stack([s[k] for s in samples]).to(device, non_blocking=True)
         for k in samples[0] if isinstance(samples[0][k], torch.Tensor)}
    if "vertex" not in b:
        b["vertex"] = vector_field_torch(b["mask"], b["kpts_2d"])
    return b


@torch.no_grad()
def validate(kind: str, model, pvnet, data_root, obj_id: int, tc, dev: torch.device) -> dict | None:
    """Loss (and for PVNet the mask IoU) on up to ``val_images`` images of the test split. Logged only:
    a model is never chosen by it."""
    root = Path(data_root)
    if not (root / "test").is_dir():
        return None
    try:
        ds = PoseDataset(root, splits=("test",), obj_id=obj_id, out_hw=(tc.height, tc.width), augment=None,
                         with_vertex=False)
    except ValueError:
        return None
    idx = np.arange(min(len(ds), tc.val_images))
    if not len(idx):
        return None
    was = model.training
    model.eval()
    losses, inter, union = [], 0, 0
    for chunk in np.array_split(idx, max(1, len(idx) // tc.batch_size)):
        b = _stack([ds[int(i)] for i in chunk], dev)
        if kind == "pvnet":
            out = model(b["img"])
            losses.append(float(pvnet_loss(out, b["mask"], b["vertex"])[0]))
            pred = out["seg"].argmax(1) > 0
            gt = b["mask"] > 0
            inter += int((pred & gt).sum())
            union += int((pred | gt).sum())
        else:
            X0 = pvnet_initial_state(pvnet, b["img"], b["mask"])[0] if pvnet is not None else \
                gt_noise_state(b["mask"], b["kpts_2d"], tc.noise, torch.Generator().manual_seed(0))
            out = model(b["img"], X0)
            losses.append(float(innovation_loss(out["innov"], out["state_rec"], X0, b["vertex"], b["mask"],
                                                gamma=tc.gamma)[0]))
    model.train(was)
    res = {"loss": float(np.mean(losses)), "images": int(len(idx))}
    if kind == "pvnet":
        res["mask_iou"] = inter / union if union else 0.0
    return res


def train(kind: str, data_root: str | Path, out: str | Path, obj_id: int, tc, pipeline_dict: dict | None = None,
          resume: bool = False, device: str | None = None, pvnet_ckpt: str | Path | None = None,
          progress: bool = True) -> dict:
    """Train one model (``kind`` 'pvnet' or 'innov') for object ``obj_id``. Returns a summary dict.

    ``tc`` is a :class:`PVNetTrainConfig` or :class:`InnovTrainConfig`; ``pvnet_ckpt`` is the frozen PVNet
    for ``init: pvnet``. The run folder is :func:`run_dir` (out, kind, obj_id)."""
    if kind not in ("pvnet", "innov"):
        raise TrainError(f"unknown model kind {kind!r} (pvnet or innov)")
    rank, world = _distributed()
    dev = resolve_device(device or tc.device)
    if world > 1 and dev.type == "cuda":
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    rdir = run_dir(out, kind, obj_id)
    ckpt_path = rdir / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise TrainError(f"{ckpt_path}: a run exists; pass --resume to continue it or choose another --out")
    torch.manual_seed(tc.seed)
    aug = tc.augment if tc.augment.enable else None
    ds = PoseDataset(data_root, splits=tc.splits, obj_id=obj_id, out_hw=(tc.height, tc.width), augment=aug,
                     seed=tc.seed, with_vertex=False)
    if len(ds) == 0:
        raise TrainError(f"{data_root}: no samples of object {obj_id} in {tc.splits}")
    K = ds.num_keypoints
    net = build_model(kind, K, tc)
    if tc.backbone_weights:
        if kind == "pvnet":
            net.encoder.load_torchvision_weights(tc.backbone_weights)
        else:
            net.load_torchvision_weights(tc.backbone_weights)
    net.to(dev)
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.lr)
    epoch0, step, batch0 = 0, 0, 0
    meta_base = {"kind": kind, "obj_id": int(obj_id), "num_keypoints": int(K), "train_config": to_dict(tc),
                 "pipeline": pipeline_dict or {}, "data_root": str(data_root)}
    if resume and ckpt_path.exists():
        obj = load_checkpoint(ckpt_path, kind)
        m = obj["meta"]
        if int(m["num_keypoints"]) != K or int(m["obj_id"]) != obj_id:
            raise TrainError(f"{ckpt_path}: checkpoint is for object {m['obj_id']} with {m['num_keypoints']} "
                             f"keypoints; the data has object {obj_id} with {K}")
        try:
            net.load_state_dict(obj["model"])
            optimizer.load_state_dict(obj["optimizer"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise TrainError(f"{ckpt_path}: does not fit this model ({str(exc).splitlines()[0][:160]})") from None
        epoch0, step, batch0 = int(m["epoch"]), int(m["step"]), int(m["batch_in_epoch"])
        log.info("resuming %s object %d at epoch %d, step %d", kind, obj_id, epoch0, step)
    pvnet = None
    if kind == "innov" and tc.init == "pvnet":
        if pvnet_ckpt is None:
            raise TrainError("innov training with init: pvnet needs a PVNet checkpoint (--pvnet or the pvnet stage)")
        pobj = load_checkpoint(pvnet_ckpt, "pvnet")
        if int(pobj["meta"]["num_keypoints"]) != K:
            raise TrainError(f"{pvnet_ckpt}: PVNet has {pobj['meta']['num_keypoints']} keypoints, the data {K}")
        pvnet = model_from_checkpoint(pobj, dev)
        for p in pvnet.parameters():
            p.requires_grad_(False)
    model = net
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)
    amp = bool(tc.amp and dev.type == "cuda")
    scaler = torch.amp.GradScaler("cuda") if amp else None
    if rank == 0:
        rdir.mkdir(parents=True, exist_ok=True)
        (rdir / "config.yaml").write_text(yaml.safe_dump({"kind": kind, "obj_id": obj_id, "train": to_dict(tc),
                                                          "data": str(data_root)}, sort_keys=True))
    metrics = open(rdir / "metrics.jsonl", "a") if rank == 0 else None
    gen = torch.Generator().manual_seed(tc.seed + 1000 * step)
    t_start = time.perf_counter()
    first_loss = last_loss = None
    stopped = False
    total_steps = tc.max_steps or None
    bar = tqdm(total=total_steps, initial=step, unit="step", desc=f"{kind} obj {obj_id}",
               disable=not progress or rank != 0)
    try:
        for epoch in range(epoch0, tc.epochs):
            lr = learning_rate(tc, epoch)
            for g in optimizer.param_groups:
                g["lr"] = lr
            ds.set_epoch(epoch)
            batches = _epoch_batches(len(ds), tc.batch_size, tc.seed, epoch, rank, world)
            start_b = batch0 if epoch == epoch0 else 0
            model.train()
            run_loss, run_n = 0.0, 0
            for bi, samples in enumerate(_Loader(ds, batches[start_b:], tc.num_workers), start=start_b):
                b = _stack(samples, dev)
                if kind == "pvnet":
                    with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=amp):
                        out_ = model(b["img"])
                    loss, parts = pvnet_loss({k: v.float() for k, v in out_.items()}, b["mask"], b["vertex"])
                    optimizer.zero_grad(set_to_none=True)
                    backward_step(loss, optimizer, scaler)
                    rec = {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in parts.items()}}
                    n_steps = 1
                else:
                    with torch.no_grad():
                        if tc.init == "pvnet":
                            X0, _ = pvnet_initial_state(pvnet, b["img"], b["mask"])
                        else:
                            X0 = gt_noise_state(b["mask"], b["kpts_2d"], tc.noise, gen)
                    recs, n_steps = innov_step(model, optimizer, b["img"], X0, b["vertex"], b["mask"], tc, scaler, amp)
                    rec = {k: float(np.mean([r[k] for r in recs])) for k in recs[0]}
                    rec["loss_per_update"] = [r["loss"] for r in recs]
                step += n_steps
                bar.update(n_steps)
                first_loss = rec["loss"] if first_loss is None else first_loss
                last_loss = rec["loss"]
                run_loss += rec["loss"]
                run_n += 1
                if metrics is not None and (step - n_steps) // tc.log_every != step // tc.log_every:
                    metrics.write(json.dumps({"epoch": epoch, "step": step, "lr": lr, **rec,
                                              "time_s": round(time.perf_counter() - t_start, 2)}) + "\n")
                    metrics.flush()
                if total_steps and step >= total_steps:
                    stopped = True
                    if rank == 0:
                        save_checkpoint(ckpt_path, model, optimizer, {**meta_base, "epoch": epoch, "step": step,
                                                                      "batch_in_epoch": bi + 1})
                    break
            if stopped:
                break
            if metrics is not None:
                rec = {"epoch": epoch, "step": step, "lr": lr, "epoch_loss": run_loss / max(run_n, 1)}
                if tc.val_every and (epoch + 1) % tc.val_every == 0:
                    rec["val"] = validate(kind, model, pvnet, data_root, obj_id, tc, dev)
                metrics.write(json.dumps(rec) + "\n")
                metrics.flush()
            if rank == 0:
                save_checkpoint(ckpt_path, model, optimizer, {**meta_base, "epoch": epoch + 1, "step": step,
                                                              "batch_in_epoch": 0})
    finally:
        bar.close()
        if metrics is not None:
            metrics.close()
    secs = time.perf_counter() - t_start
    summary = {"kind": kind, "obj_id": obj_id, "steps": step, "seconds": round(secs, 1), "device": str(dev),
               "first_loss": first_loss, "last_loss": last_loss, "checkpoint": str(ckpt_path), "samples": len(ds)}
    log.info("%s object %d: %d steps in %.1f s on %s, loss %.4g -> %.4g", kind, obj_id, step, secs, dev,
             first_loss or float("nan"), last_loss or float("nan"))
    return summary
