"""Training PVNet and the Innovation CNN on a datagen dataset, one object per model: one loop for both, with
the model's step (:mod:`innovcnn.train.steps`) and the hooks for metrics, validation and checkpoints
(:mod:`innovcnn.train.hooks`).

Run layout (docs/design.md, "Training runs"): ``RUN/<model>/obj_XXXXXX/{checkpoint.pt, metrics.jsonl,
config.yaml}``. The checkpoint is written atomically at the end of every epoch (and when ``max_steps`` stops a
run) and holds the weights, the optimiser, the epoch, the step, the position within the epoch and the config;
``resume`` continues from exactly that step (the batch order of an epoch derives from (seed, epoch) alone).
Checkpoints load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from datagen.config.pipeline import to_dict

from ..config import PVNetTrainConfig, learning_rate
from ..data.dataset import DatasetError, PoseDataset
from ..data.sources import training_sources
from ..errors import TrainError
from ..nets.budget import budget_record, resolve_threads
from ..nets.checkpoints import config_differences, data_digest, load_checkpoint, resolve_device, run_dir, run_lock
from ..nets.precision import Precision, resolve_precision
from .hooks import CheckpointHook, MetricsHook, ValidationHook, truncate_metrics
from .loader import (
    BatchLoader,
    barrier,
    batch_to_device,
    ddp_batch_rule,
    epoch_batches,
    init_distributed,
    loader_workers,
)
from .steps import STEPS, InnovationStep, PVNetStep

log = logging.getLogger(__name__)

__all__ = ["train", "Run", "Clock"]


class Clock:
    """Seconds of a run: since this process started training it (``t_start``), before a resume (``prior_s``),
    spent waiting for batches (``data_s``), validating (``val_s``) and stopped (``stopped_s``: SIGSTOP, a
    cluster's suspend), the last two left out of the training time.

    A stop is seen when the process continues (SIGCONT, :meth:`continued`): the time since the last
    :meth:`mark` (each batch, and validation's start and end) counts as stopped, so a pause loses at most the
    one step it fell in from the training time."""

    def __init__(self, prior_s: float = 0.0):
        self.t_start = time.perf_counter()
        self.prior_s = float(prior_s)
        self.data_s = 0.0
        self.val_s = 0.0
        self.stopped_s = 0.0
        self._mark = self.t_start

    def mark(self) -> None:
        """Now is a point the process was running at."""
        self._mark = time.perf_counter()

    def continued(self, *_signal) -> None:
        """The process was stopped since the last mark and runs again (a SIGCONT handler)."""
        now = time.perf_counter()
        self.stopped_s += now - self._mark
        self._mark = now

    def train_s(self) -> float:
        """Training seconds of the run so far: this process's, validation and stops left out, and those before
        a resume."""
        return self.prior_s + time.perf_counter() - self.t_start - self.val_s - self.stopped_s

    @contextlib.contextmanager
    def validating(self):
        """Time the block as validation (``val_s``), less any stop within it, which counts once, as stopped."""
        self.mark()
        t, stopped = time.perf_counter(), self.stopped_s
        try:
            yield
        finally:
            self.val_s += time.perf_counter() - t - (self.stopped_s - stopped)
            self.mark()

    @contextlib.contextmanager
    def watching_stops(self):
        """Count the stops of this process while the block runs (a SIGCONT handler; in the main thread only,
        where Python runs signal handlers; elsewhere stops count as training time, as before)."""
        if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGCONT"):
            yield
            return
        before = signal.signal(signal.SIGCONT, self.continued)
        try:
            yield
        finally:
            signal.signal(signal.SIGCONT, before)

    def batches(self, it, dev: torch.device):
        """The batches of ``it`` on ``dev`` (:func:`batch_to_device`), the time spent waiting for each added to
        data_s."""
        it = iter(it)
        try:
            while True:
                t = time.perf_counter()
                try:
                    b = batch_to_device(next(it), dev)
                except StopIteration:
                    return
                self.data_s += time.perf_counter() - t
                self.mark()
                yield b
        finally:                       # a loop left early stops the loader's prefetch thread now
            close = getattr(it, "close", None)
            if close is not None:
                close()


@dataclass
class Run:
    """A training run as its step and hooks see it: what it trains and where it writes, and the loop's
    position after each batch (``losses``: the batch's detached loss tensors, ``updates``: its optimiser
    steps, ``last``: ``max_steps`` reached; ``run_loss`` / ``run_n``: the epoch's summed loss and batches)."""
    kind: str
    obj_id: int
    tc: PVNetTrainConfig                # or its subclass InnovTrainConfig
    data_root: str | Path
    rdir: Path
    rank: int
    world: int
    dev: torch.device
    stepper: PVNetStep | InnovationStep
    net: torch.nn.Module               # the eager module (its weights are checked finite)
    model: torch.nn.Module             # net, DDP-wrapped under torchrun: what validation and checkpoints take
    optimizer: torch.optim.Optimizer
    scaler: object
    prec: Precision
    meta: dict                         # the checkpoints' meta, less the position and the budget
    clock: Clock
    threads: int
    global_batch: int
    epoch: int = 0
    step: int = 0
    batch: int = 0
    lr: float | None = None
    losses: dict = field(default_factory=dict)
    updates: int = 0
    last: bool = False
    run_loss: float | torch.Tensor = 0.0
    run_n: int = 0
    saved_budget: dict | None = None

    def budget(self) -> dict:
        """The training budget at the current step (:func:`innovcnn.nets.budget.budget_record`), kept for the
        summary."""
        tc = self.tc
        self.saved_budget = budget_record(self.step, self.clock.train_s(), self.threads, self.prec.name,
                                          tc.compile, str(self.dev), self.global_batch, tc.height, tc.width,
                                          tc.net_width, self.clock.data_s)
        return self.saved_budget


def _training_data(data_root, obj_id: int, tc, rdir: Path, fps: tuple[int, bool], write: bool) -> tuple:
    """(the training samples of ``obj_id``, the sources' note or None): ``tc.splits`` of the generated data,
    or ``tc.train_sources`` (:func:`innovcnn.data.sources.training_sources`)."""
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


def train(kind: str, data_root: str | Path, out: str | Path, obj_id: int, tc, pipeline_dict: dict | None = None,
          resume: bool = False, device: str | None = None, pvnet_ckpt: str | Path | None = None,
          progress: bool = True, fps: tuple[int, bool] = (8, True)) -> dict:
    """Train one model (``kind`` 'pvnet' or 'innov') for object ``obj_id``. Returns a summary dict.

    ``tc`` is a :class:`PVNetTrainConfig` or :class:`InnovTrainConfig`; ``pvnet_ckpt`` is the frozen PVNet
    for ``init: pvnet``. The run folder is :func:`run_dir` (out, kind, obj_id). With ``tc.train_sources`` the
    samples come from those splits (:mod:`innovcnn.data.sources`); ``fps`` (num_fps, include_center) makes the
    keypoints when none of them has any."""
    if kind not in STEPS:
        raise TrainError(f"unknown model kind {kind!r} (pvnet or innov)")
    rank, world, dev = init_distributed(resolve_device(device or tc.device))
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
            run, ds, position = _start(kind, data_root, obj_id, tc, rank, world, dev, rank_batch, rdir, ckpt_path,
                                       workers, pipeline_dict, resume, pvnet_ckpt, fps)
            with run.clock.watching_stops():
                return _loop(run, ds, position, workers, rank_batch, lr_factor, ckpt_path, progress)
    finally:
        torch.set_num_threads(threads_before)


def _start(kind, data_root, obj_id, tc, rank, world, dev, rank_batch, rdir, ckpt_path, workers, pipeline_dict,
           resume, pvnet_ckpt, fps) -> tuple:
    """The run before its first batch, with this run's intra-op threads set: the data, the step and its net, the
    optimiser, an interrupted run's state restored, ``config.yaml`` written. Returns (:class:`Run`, the samples,
    (epoch, step, batch in epoch) to start from)."""
    torch.manual_seed(tc.seed)
    ds, sources_note = _training_data(data_root, obj_id, tc, rdir, fps, write=rank == 0)
    for src in (sources_note or {}).get("sources", []):
        if Path(src["root"]) != Path(data_root):   # another dataset: its digest, checked when the run is reused
            src["data_digest"] = data_digest(src["root"])
    K = ds.num_keypoints
    prec = resolve_precision(tc.precision, dev, "auto" if tc.channels_last is None else tc.channels_last)
    stepper = STEPS[kind](tc, K, dev, prec)
    net = prec.prepare(stepper.new_net().to(dev))
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.lr)
    stepper.prepare(pvnet_ckpt)        # after the fresh net: a frozen PVNet's construction draws after its init
    meta = {"kind": kind, "obj_id": int(obj_id), "num_keypoints": int(K), "train_config": to_dict(tc),
            "pipeline": pipeline_dict or {}, "data_root": str(data_root),
            "kpts_3d": np.asarray(ds.kpts_3d, np.float64).tolist(), **stepper.record}
    position, obj = (0, 0, 0), None
    if resume and ckpt_path.exists():
        obj = _restore(ckpt_path, kind, obj_id, K, tc, net, optimizer, stepper.record.get("pvnet_sha1"))
        m = obj["meta"]
        position = int(m["epoch"]), int(m["step"]), int(m["batch_in_epoch"])
        log.info("resuming %s object %d at epoch %d, step %d", kind, obj_id, position[0], position[1])
    model = net
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)
    scaler = torch.amp.GradScaler("cuda") if prec.needs_scaler else None
    if obj is not None and scaler is not None and obj.get("scaler"):
        scaler.load_state_dict(obj["scaler"])
    # the training steps run the compiled module (tc.compile) or the eager one; both share the parameters, and
    # validation and the checkpoints use the eager module
    stepper.bind(torch.compile(model) if tc.compile else model, optimizer, scaler)
    threads = torch.get_num_threads()
    log.info("%s object %d: %d samples, precision %s%s%s on %s, %d threads, %d loader workers", kind, obj_id,
             len(ds), prec.name, ", channels_last" if prec.channels_last else "", ", compiled" if tc.compile else "",
             dev, threads, workers)
    if rank == 0:
        rdir.mkdir(parents=True, exist_ok=True)
        (rdir / "config.yaml").write_text(yaml.safe_dump({"kind": kind, "obj_id": obj_id, "train": to_dict(tc),
                                                          "data": str(data_root),
                                                          "data_digest": data_digest(data_root),
                                                          **stepper.record,
                                                          **({"sources": sources_note} if sources_note else {})},
                                                         sort_keys=True))
        truncate_metrics(rdir / "metrics.jsonl", position[1])   # an interrupted run's later lines: written again
    prior_s = float((obj or {}).get("meta", {}).get("budget", {}).get("train_s", 0.0))   # before a resume
    run = Run(kind=kind, obj_id=obj_id, tc=tc, data_root=data_root, rdir=rdir, rank=rank, world=world, dev=dev,
              stepper=stepper, net=net, model=model, optimizer=optimizer, scaler=scaler, prec=prec, meta=meta,
              clock=Clock(prior_s), threads=threads, global_batch=rank_batch * world, step=position[1])
    return run, ds, position


def _loop(run: Run, ds, position: tuple, workers: int, rank_batch: int, lr_factor: float, ckpt_path: Path,
          progress: bool) -> dict:
    """The training loop from ``position`` (epoch, step, batch in epoch): every batch through the run's step,
    then the hooks (metrics, validation, checkpoint), until ``epochs`` or ``max_steps``. Returns the summary."""
    tc, dev, stepper = run.tc, run.dev, run.stepper
    epoch0, steps0, batch0 = position
    metrics = MetricsHook(run.rdir / "metrics.jsonl" if run.rank == 0 else None)
    hooks = [metrics, ValidationHook(metrics), CheckpointHook(ckpt_path)]
    first_loss = last_loss_t = None
    total_steps = tc.max_steps or None
    loader = BatchLoader(ds, workers, pin=dev.type == "cuda", prefetch=tc.prefetch)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True      # fixed input sizes: let cuDNN pick its fastest kernels
    bar = tqdm(total=total_steps, initial=run.step, unit="step", desc=f"{run.kind} obj {run.obj_id}",
               disable=not progress or run.rank != 0)
    try:
        for epoch in range(epoch0, tc.epochs):
            run.epoch = epoch
            ds.set_epoch(epoch)
            batches = epoch_batches(len(ds), rank_batch, tc.seed, epoch, run.rank, run.world,
                                    getattr(ds, "probabilities", None))
            spe = max(len(batches), 1) * stepper.updates_per_batch
            start_b = batch0 if epoch == epoch0 else 0
            run.model.train()
            run.run_loss, run.run_n = 0.0, 0
            batch_iter = run.clock.batches(loader.epoch(epoch, batches[start_b:]), dev)
            for bi, b in enumerate(batch_iter, start=start_b):
                run.lr = learning_rate(tc, epoch, run.step, spe) * lr_factor
                for g in run.optimizer.param_groups:
                    g["lr"] = run.lr
                run.losses, run.updates = stepper.step(b, epoch, bi)
                # the losses stay on the device; the host reads them only for a metrics line (every log_every
                # steps), the first step and the epoch's mean: no synchronisation on the other steps
                run.step += run.updates
                run.batch = bi
                bar.update(run.updates)
                if first_loss is None:
                    first_loss = float(run.losses["loss"])
                last_loss_t = run.losses["loss"]
                run.run_loss = run.run_loss + run.losses["loss"]
                run.run_n += 1
                run.last = bool(total_steps and run.step >= total_steps)
                for h in hooks:
                    h.after_step(run)
                if run.last:
                    break
            batch_iter.close()
            if run.last:
                break
            rec = {"epoch": epoch, "step": run.step, "lr": run.lr,
                   "epoch_loss": float(run.run_loss) / max(run.run_n, 1)}
            for h in hooks:
                h.epoch_record(run, rec)
            for h in hooks:
                h.after_epoch(run, rec)
    finally:
        bar.close()
        for h in hooks:
            h.close()
    last_loss = None if last_loss_t is None else float(last_loss_t)
    secs = run.clock.train_s() - run.clock.prior_s
    barrier(run.world)                 # every rank has finished and rank 0 has saved
    summary = {"kind": run.kind, "obj_id": run.obj_id, "rank": run.rank, "steps": run.step, "seconds": round(secs, 1),
               "device": str(dev), "precision": run.prec.name, "validation_seconds": round(run.clock.val_s, 1),
               "first_loss": first_loss, "last_loss": last_loss, "checkpoint": str(ckpt_path), "samples": len(ds),
               "threads": run.threads, "loader_workers": workers, "data_wait_s": round(run.clock.data_s, 1),
               "stopped_s": round(run.clock.stopped_s, 1), "steps_this_run": run.step - steps0,
               "budget": run.saved_budget or run.budget()}
    log.info("%s object %d: %d steps in %.1f s on %s, loss %.4g -> %.4g", run.kind, run.obj_id, run.step, secs, dev,
             first_loss or float("nan"), last_loss or float("nan"))
    return summary
