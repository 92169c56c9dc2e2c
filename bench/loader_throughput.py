"""Training-loader throughput: samples per second per worker, 640x480 JPEGs -> 120x160 with augmentation
and targets (mask, 18-channel vector field), through torch's DataLoader.

    python bench/loader_throughput.py                    # writes ~200 synthetic images to a temp folder
    python bench/loader_throughput.py --data DIR --splits train_render train_fuse --obj-id 1

Prints the figures for num_workers=0 (one process) and num_workers=W (default 2): wall-clock samples/s,
and samples per CPU-second of the loading processes (meaningful on a shared machine), and a per-stage CPU
breakdown in the main process. The target is >= 250 samples/s per core. Then the trainer's own loader
(``innovcnn.train.loader.BatchLoader``: batches collated in persistent workers, uint8 masks, no vector field, which the
trainer computes on its device) against torch's default collation of full samples (with the field): samples/s
in all and per worker, per worker CPU-second, and the bytes a batch carries from the workers to the trainer.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from datagen.targets import vector_field  # noqa: E402
from innovcnn.config import AugmentConfig  # noqa: E402
from innovcnn.data.augment import augment  # noqa: E402
from innovcnn.data.dataset import PoseDataset, read_image, read_mask, worker_init_fn  # noqa: E402
from innovcnn.fields import vector_field_torch  # noqa: E402


def _loader_rate(ds: PoseDataset, workers: int, batch: int, samples: int) -> tuple[float, float]:
    """(wall-clock samples/s, samples per CPU-second of the processes that load) over one pass of
    ``samples`` random draws. CPU time is counted in the loading processes only (the main process for
    ``workers == 0``, the workers, joined at the end of the pass, otherwise), so it stays meaningful on a
    machine shared with other jobs; it includes the workers' start (fork) and the batches' transfer."""
    def loader(n):
        sampler = RandomSampler(ds, replacement=True, num_samples=n, generator=torch.Generator().manual_seed(0))
        return DataLoader(ds, batch_size=batch, sampler=sampler, num_workers=workers,
                          worker_init_fn=worker_init_fn, persistent_workers=False)
    ds.set_epoch(0)
    for _ in loader(len(ds)):  # warm-up (page cache)
        pass
    n = 0
    ds.set_epoch(1)
    cpu0, t0 = _cpu(workers), time.perf_counter()
    for b in loader(samples):
        n += b["img"].shape[0]
    wall, cpu = time.perf_counter() - t0, _cpu(workers) - cpu0
    return n / wall, n / cpu


def _cpu(workers: int) -> float:
    if workers == 0:
        return time.process_time()
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)  # workers are joined at the end of each epoch
    return ru.ru_utime + ru.ru_stime


def _stages(ds: PoseDataset, reps: int) -> dict[str, float]:
    """Mean CPU milliseconds per stage over ``reps`` samples (main process, one thread)."""
    names = ("read mask", "decode image", "augment", "vector field", "tensors")
    out = dict.fromkeys(names + ("total",), 0.0)
    clock = time.process_time
    for r in range(reps):
        i = r % len(ds)
        info = ds.info(i)
        t0 = clock()
        mask = read_mask(info["mask_visib"])
        t1 = clock()
        f = ds.decode_reduction(info["rgb"], mask.shape)
        img = read_image(info["rgb"], f)
        t2 = clock()
        im, m, kp, _ = augment(img, mask, info["kpts_2d"], np.random.default_rng([0, 0, i]), ds.out_hw, ds.augment, f)
        t3 = clock()
        vector_field(m.astype(bool), kp)
        t4 = clock()
        ds[i]
        t5 = clock()
        for k, dt in zip(out, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, 0.0, t5 - t4)):
            out[k] += dt
    out["tensors"] = out["total"] - sum(out[k] for k in names[:4])
    return {k: 1e3 * v / reps for k, v in out.items()}


def _batch_bytes(batch: dict) -> int:
    return int(sum(v.numel() * v.element_size() for v in batch.values() if isinstance(v, torch.Tensor)))


def _proc_cpu(pids) -> float:
    """CPU seconds (user + system) of running processes, from /proc (Linux)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def _trainer_loader_rate(ds: PoseDataset, workers: int, batch: int, samples: int) -> tuple[float, float, int]:
    """(wall-clock samples/s, samples per worker CPU-second, bytes a batch) of the trainer's loader over
    ``samples`` samples, after one warm-up epoch (workers started, page cache warm)."""
    from innovcnn.train.loader import BatchLoader, epoch_batches
    ds.with_vertex = False
    loader = BatchLoader(ds, workers, pin=False)
    nb = max(1, samples // batch)
    for _ in loader.epoch(0, epoch_batches(len(ds), batch, 0, 0, 0, 1)):
        pass
    pids = [w.pid for w in loader.dl._iterator._workers]
    batches = []
    e = 1
    while len(batches) < nb:
        batches += [(e, b) for b in epoch_batches(len(ds), batch, 0, e, 0, 1)]
        e += 1
    n, nbytes = 0, 0
    cpu0, t0 = _proc_cpu(pids), time.perf_counter()
    for e in sorted({e for e, _ in batches[:nb]}):
        for b in loader.epoch(e, [b for ee, b in batches[:nb] if ee == e]):
            n += b["img"].shape[0]
            nbytes = _batch_bytes(b)
    wall, cpu = time.perf_counter() - t0, _proc_cpu(pids) - cpu0
    return n / wall, n / max(cpu, 1e-9), nbytes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="BOP dataset folder (default: write a synthetic one)")
    ap.add_argument("--splits", nargs="+", default=["train_render", "train_fuse"])
    ap.add_argument("--obj-id", type=int, default=1)
    ap.add_argument("--images", type=int, default=100, help="synthetic images per split")
    ap.add_argument("--out-hw", type=int, nargs=2, default=[120, 160])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--samples", type=int, default=2000, help="samples drawn per measured pass")
    ap.add_argument("--no-reduced-decode", action="store_true")
    ap.add_argument("--cv2-default-png", action="store_true",
                    help="write the synthetic masks with cv2.imwrite's default (RLE strategy, slower to decode)")
    args = ap.parse_args(argv)

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            from bop_fixture import write_tiny_bop
            root = Path(tmp)
            t0 = time.perf_counter()
            png = () if args.cv2_default_png else (cv2.IMWRITE_PNG_COMPRESSION, 3)
            write_tiny_bop(root, n_images=args.images, split="train_render", distance_mm=(450.0, 900.0),
                           mask_png_params=png)
            write_tiny_bop(root, n_images=args.images, obj_ids=(1, 2), split="train_fuse",
                           distance_mm=(450.0, 900.0), mask_png_params=png)
            print(f"wrote {2 * args.images} synthetic 640x480 images in {time.perf_counter() - t0:.1f} s")
        ds = PoseDataset(root, splits=tuple(args.splits), obj_id=args.obj_id, out_hw=tuple(args.out_hw),
                         augment=AugmentConfig(), reduced_decode=not args.no_reduced_decode)
        print(f"{ds}")
        st = _stages(ds, reps=max(len(ds), 200))
        print("per-sample CPU ms: " + ", ".join(f"{k} {v:.2f}" for k, v in st.items())
              + f"  ->  {1e3 / st['total']:.0f} samples per CPU-second")
        r0, c0 = _loader_rate(ds, 0, args.batch, args.samples)
        print(f"num_workers=0: {r0:7.1f} samples/s wall-clock (one process); {c0:7.1f} per CPU-second")
        if args.workers > 0:
            rw, cw = _loader_rate(ds, args.workers, args.batch, args.samples)
            print(f"num_workers={args.workers}: {rw:7.1f} samples/s wall-clock total, {rw / args.workers:7.1f} "
                  f"per worker; {cw:7.1f} per worker CPU-second")
            ds.with_vertex = False
            rl, cl = _loader_rate(ds, args.workers, args.batch, args.samples)
            t0 = time.process_time()
            for _ in range(20):
                vector_field_torch(torch.zeros((args.batch,) + ds.out_hw, dtype=torch.int64).bernoulli_(0.2),
                                   torch.rand(args.batch, ds.num_keypoints, 2) * 100)
            tv = (time.process_time() - t0) / (20 * args.batch) * 1e3
            print(f"num_workers={args.workers}, with_vertex=False: {rl:7.1f} samples/s wall-clock total, "
                  f"{cl:7.1f} per worker CPU-second (vector_field_torch on this CPU: {tv:.2f} ms a sample)")
            ds.with_vertex = True
            full = next(iter(DataLoader(ds, batch_size=args.batch, num_workers=0)))
            rt, ct, bt = _trainer_loader_rate(ds, args.workers, args.batch, args.samples)
            print(f"trainer's loader (collated in {args.workers} persistent workers, uint8 mask, no field): "
                  f"{rt:7.1f} samples/s total, {rt / args.workers:7.1f} per worker, {ct:7.1f} per worker "
                  f"CPU-second; {bt / 1e6:.2f} MB a batch of {args.batch} against {_batch_bytes(full) / 1e6:.2f} MB "
                  f"with torch's default collation of full samples ({_batch_bytes(full) / bt:.1f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
