"""The training loader and DDP's share of it: the batches of an epoch (a permutation from (seed, epoch), or
weighted draws, equal shares for every rank), batches collated in persistent DataLoader workers, the
per-rank batch and learning-rate rule, the process group for the device asked for.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from ..data.dataset import PoseDataset
from ..errors import TrainError
from ..fields import vector_field_torch
from ..nets.budget import cores_per_rank

__all__ = ["init_distributed", "barrier", "ddp_batch_rule", "loader_workers", "epoch_batches", "collate", "BatchLoader",
           "batch_to_device"]


def init_distributed(dev: torch.device) -> tuple[int, int, torch.device]:
    """(rank, world size, this rank's device) under torchrun (WORLD_SIZE > 1), else (0, 1, ``dev``). The device
    asked for decides: NCCL and ``cuda:(LOCAL_RANK % device_count)`` for CUDA, gloo on the CPU."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    if ws <= 1:
        return 0, 1, dev
    if dev.type == "cuda":
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % max(torch.cuda.device_count(), 1))
    if not torch.distributed.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        torch.distributed.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return torch.distributed.get_rank(), ws, dev


def ddp_batch_rule(tc, world: int) -> tuple[int, float]:
    """(samples per rank per step, learning-rate factor) under ``world`` ranks (``tc.ddp_batch``,
    ``tc.ddp_lr_scale``): ``global`` splits ``batch_size`` over the ranks (the learning rate unchanged);
    ``per_rank`` gives each rank ``batch_size`` and scales the learning rate by 1, W or sqrt(W)."""
    if world <= 1:
        return tc.batch_size, 1.0
    if tc.ddp_batch == "global":
        if tc.batch_size % world:
            raise TrainError(f"batch_size {tc.batch_size} is the global batch (ddp_batch: global) and must be a "
                             f"multiple of the {world} ranks; or set ddp_batch: per_rank")
        return tc.batch_size // world, 1.0
    return tc.batch_size, {"none": 1.0, "linear": float(world), "sqrt": math.sqrt(world)}[tc.ddp_lr_scale]


def loader_workers(num_workers: int) -> int:
    """Loader processes for this rank: ``num_workers``, or for -1 the cores this process may use divided by
    the ranks on this machine (``LOCAL_WORLD_SIZE``), less one for the rank itself, at least 1."""
    if num_workers >= 0:
        return num_workers
    return max(1, cores_per_rank() - 1)


def barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


def epoch_batches(n: int, batch: int, seed: int, epoch: int, rank: int, world: int,
                   p: np.ndarray | None = None) -> list[np.ndarray]:
    """The batches of an epoch: a permutation from (seed, epoch), this rank's share, full batches only
    (a dataset smaller than a batch gives one short batch). Under DDP the permutation is padded by wrapping
    round (as ``DistributedSampler`` does) so that every rank gets as many samples, hence as many batches.
    With per-sample probabilities ``p`` (n,), n draws with replacement from (seed, epoch) replace the
    permutation (weighted sources)."""
    rng = np.random.default_rng([seed, epoch, 7])
    perm = rng.permutation(n) if p is None else rng.choice(n, size=n, replace=True, p=p)
    if world > 1 and n:
        perm = np.resize(perm, -(-n // world) * world)
    perm = perm[rank::world]
    nb = len(perm) // batch
    if nb == 0:
        return [perm] if len(perm) else []
    return [perm[i * batch:(i + 1) * batch] for i in range(nb)]


def collate(samples: list) -> dict:
    """Stack a list of samples' tensors into a batch (in the DataLoader workers, so that the main process
    only pins and copies)."""
    return {k: torch.stack([smp[k] for smp in samples]) for k in samples[0] if isinstance(samples[0][k], torch.Tensor)}


class _EpochBatches:
    """The batch sampler of a persistent DataLoader: the batches of the current epoch as lists of
    (epoch, index) keys, so that workers started in an earlier epoch draw this epoch's augmentation."""

    def __init__(self):
        self.epoch, self.batches = 0, []

    def __iter__(self):
        for b in self.batches:
            yield [(self.epoch, int(i)) for i in b]

    def __len__(self) -> int:
        return len(self.batches)


def _prefetched(make, items, ahead: int):
    """``make(item)`` for each of ``items``, computed by a background thread up to ``ahead`` items before they
    are taken (the GIL is released in image decoding, augmentation and torch ops, so loading overlaps the
    training step); an exception in the thread is raised here, at the item it belongs to. Stops the thread when
    the consumer stops early."""
    import queue
    import threading
    q: queue.Queue = queue.Queue(maxsize=max(1, ahead))
    stop = threading.Event()

    def put(out) -> bool:
        """Hand ``out`` over unless the consumer has stopped; False when it has."""
        while not stop.is_set():
            try:
                q.put(out, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work():
        for it in items:
            if stop.is_set():
                return
            try:
                out = (True, make(it))
            except BaseException as exc:  # handed to the consumer, which raises it
                out = (False, exc)
            if not put(out) or not out[0]:
                return
        put((True, _END))

    th = threading.Thread(target=work, name="innovcnn-prefetch", daemon=True)
    th.start()
    try:
        while True:
            ok, val = q.get()
            if not ok:
                raise val
            if val is _END:
                return
            yield val
    finally:
        stop.set()
        th.join(timeout=5)


_END = object()


class BatchLoader:
    """Collated batches of given indices: in this process (``workers`` 0; with ``prefetch`` > 0 a thread of
    this process prepares that many batches ahead of the step), or from one DataLoader whose workers persist
    over epochs (pinned memory on CUDA)."""

    def __init__(self, ds: PoseDataset, workers: int, pin: bool, prefetch: int = 0):
        self.ds, self.workers, self.sampler, self.dl = ds, workers, _EpochBatches(), None
        self.prefetch = prefetch
        if workers > 0:
            import multiprocessing as mp

            from torch.utils.data import DataLoader

            from ..data.dataset import worker_init_fn
            # forkserver: a worker forked from this process after its OpenMP pool has run can deadlock in
            # its first torch call (seen here in worker_init_fn's set_num_threads)
            ctx = mp.get_context("forkserver") if "forkserver" in mp.get_all_start_methods() else None
            self.dl = DataLoader(ds, batch_sampler=self.sampler, num_workers=workers, collate_fn=collate,
                                 worker_init_fn=worker_init_fn, persistent_workers=True, pin_memory=pin,
                                 multiprocessing_context=ctx)

    def epoch(self, epoch: int, batches: list):
        """Iterate the collated ``batches`` (index arrays) of ``epoch``."""
        self.sampler.epoch, self.sampler.batches = epoch, batches
        if self.dl is None:
            def make(b):
                return collate([self.ds[(epoch, int(i))] for i in b])
            if self.prefetch > 0:
                return _prefetched(make, batches, self.prefetch)
            return (make(b) for b in batches)
        return iter(self.dl)


def batch_to_device(samples, device: torch.device) -> dict:
    """A batch (a list of samples, or a :func:`collate`'d dict) on ``device``; the vector-field target is
    computed there from the augmented mask and keypoints (the loader leaves it out: it is most of a sample's
    bytes)."""
    batch = collate(samples) if isinstance(samples, list) else samples
    b = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    if "vertex" not in b:
        b["vertex"] = vector_field_torch(b["mask"], b["kpts_2d"])
    return b
