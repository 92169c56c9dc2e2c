"""The hooks of the training loop (:func:`innovcnn.train.loop.train`): its metrics lines, its validation points and
its checkpoints, in that order, after every batch and at the end of every epoch.

A hook sees the run (:class:`innovcnn.train.loop.Run`: settings, model, optimiser, the loop's position and its
clock) at three points: :meth:`Hook.after_step` after every batch's optimiser steps, :meth:`Hook.epoch_record`
to add its figures to the epoch's line of ``metrics.jsonl``, and :meth:`Hook.after_epoch` once that line is
made. Only rank 0 writes files; the other ranks wait where rank 0 validates.

``metrics.jsonl`` (docs/design.md, "Training runs"), one JSON object a line: every ``log_every`` optimiser
steps {epoch, step, lr, the losses, time_s (wall seconds of this process), train_s (training seconds of the run,
validation left out, resumes added), data_s (seconds waiting for batches), threads}; every ``val_every_steps``
steps (and at the last) {epoch, step, lr, val, train_s}; at the end of every epoch {epoch, step, lr, epoch_loss[,
val every ``val_every`` epochs]}.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch

from datagen.bop.files import atomic_write_text

from ..errors import TrainError
from ..nets.checkpoints import save_checkpoint
from .loader import barrier

__all__ = ["Hook", "MetricsHook", "ValidationHook", "CheckpointHook", "truncate_metrics", "refuse_non_finite"]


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


def refuse_non_finite(loss: float, step: int, rdir: Path, scaler=None, net=None) -> None:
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


def _crossed(step: int, updates: int, every: int) -> bool:
    """Whether the last batch's ``updates`` optimiser steps, ending at ``step``, crossed a multiple of ``every``."""
    return (step - updates) // every != step // every


class Hook:
    """A point of the training loop where something is done besides training; every method is a no-op here."""

    def after_step(self, run) -> None:
        """After the optimiser steps of one batch (``run.step`` counts them; ``run.last``: max_steps reached)."""

    def epoch_record(self, run, rec: dict) -> None:
        """Add this hook's figures to ``rec``, the epoch's line of ``metrics.jsonl`` (every rank calls it)."""

    def after_epoch(self, run, rec: dict) -> None:
        """At the end of an epoch (not one that max_steps ended), ``rec`` complete."""

    def close(self) -> None:
        """When the loop ends, however it ends."""


class MetricsHook(Hook):
    """The losses every ``log_every`` steps and the epoch lines, into ``path`` (rank 0; None on the others).
    A non-finite loss stops the run before its line is written (:func:`refuse_non_finite`)."""

    def __init__(self, path: Path | None):
        self.fh = open(path, "a") if path is not None else None

    def write(self, rec: dict) -> None:
        assert self.fh is not None, "metrics written on a rank without a metrics file"
        self.fh.write(json.dumps(rec) + "\n")
        self.fh.flush()

    def after_step(self, run) -> None:
        if self.fh is None or not _crossed(run.step, run.updates, run.tc.log_every):
            return
        rec = {k: (v.tolist() if v.ndim else float(v)) for k, v in run.losses.items()}
        refuse_non_finite(rec["loss"], run.step, run.rdir, run.scaler)
        self.write({"epoch": run.epoch, "step": run.step, "lr": run.lr, **rec,
                    "time_s": round(time.perf_counter() - run.clock.t_start, 2),
                    "train_s": round(run.clock.train_s(), 2),
                    "data_s": round(run.clock.data_s, 2),
                    "threads": torch.get_num_threads()})

    def after_epoch(self, run, rec: dict) -> None:
        if self.fh is not None:
            self.write(rec)

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


class ValidationHook(Hook):
    """Validation (:meth:`innovcnn.train.steps.PVNetStep.validate` and the Innovation step's) every
    ``val_every_steps`` steps and at the last step, a line of its own through ``metrics``, and every
    ``val_every`` epochs, in the epoch's line; rank 0 validates the unwrapped model, the others wait. Its
    seconds are left out of the training time (``run.clock.val_s``)."""

    def __init__(self, metrics: MetricsHook):
        self.metrics = metrics

    def _validate(self, run):
        with run.clock.validating():
            return run.stepper.validate(run.model, run.data_root, run.obj_id)

    def after_step(self, run) -> None:
        every = run.tc.val_every_steps
        if not every or not (run.last or _crossed(run.step, run.updates, every)):
            return
        if run.rank == 0:
            train_s = run.clock.train_s()
            v = self._validate(run)
            self.metrics.write({"epoch": run.epoch, "step": run.step, "lr": run.lr, "val": v,
                                "train_s": round(train_s, 2)})
        barrier(run.world)

    def epoch_record(self, run, rec: dict) -> None:
        if not (run.tc.val_every and (run.epoch + 1) % run.tc.val_every == 0):
            return
        if run.rank == 0:
            rec["val"] = self._validate(run)
        barrier(run.world)


class CheckpointHook(Hook):
    """The checkpoint at ``path`` (rank 0), written atomically at the end of every epoch and at the step that
    reaches ``max_steps`` (which stops the loop), each after the weights are checked finite; it holds the
    position to resume from and the training budget so far."""

    def __init__(self, path: Path):
        self.path = path

    def _save(self, run, epoch: int, batch_in_epoch: int) -> None:
        refuse_non_finite(float(run.run_loss), run.step, run.rdir, run.scaler, run.net)
        if run.rank == 0:
            save_checkpoint(self.path, run.model, run.optimizer,
                            {**run.meta, "epoch": epoch, "step": run.step, "batch_in_epoch": batch_in_epoch,
                             "budget": run.budget()}, run.scaler)

    def after_step(self, run) -> None:
        if run.last:
            self._save(run, run.epoch, run.batch + 1)

    def after_epoch(self, run, rec: dict) -> None:
        self._save(run, run.epoch + 1, 0)
