"""Benchmark: RANSAC voting, milliseconds per image, 9 keypoints, 120x160 and 480x640, CPU (and CUDA).

Masks are random smooth blobs covering about 15% of the image; the field is the exact one from
datagen.targets.vector_field with 5 degrees of angle noise and 10% outlier pixels, like a trained network's.
Each case runs twice in the same process: with the refit as it was (one image at a time, a host
synchronisation per image, keypoint block and Gauss-Newton step: "per-image") and as it is (all rows together,
no synchronisation inside the refit on a GPU: "batched"); the keypoints of the two must agree. The host reads
per call (``bool``, ``item``, ``tolist``, ``nonzero`` and boolean-mask indexing: each a synchronisation on a
GPU) are counted on the CPU with the GPU's code path (no early exit), and on CUDA with
``torch.cuda.set_sync_debug_mode``.

    .venv/bin/python bench/voting.py [--threads N] [--repeats R] [--batch 1 8] [--refit-pixels N]
"""
from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np
import torch

from datagen.targets import vector_field
from innovcnn import voting as V
from innovcnn.voting import ransac_voting


def blob_mask(h: int, w: int, rng: np.random.Generator, area_frac: float = 0.15) -> np.ndarray:
    """A star-shaped smooth blob of about area_frac * h * w pixels, at a random place."""
    n = 64
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    radius = 1 + 0.25 * sum(rng.normal() * np.cos(f * ang + rng.uniform(0, 2 * np.pi)) for f in (2, 3, 5))
    radius = np.clip(radius, 0.4, None)
    aspect = rng.uniform(0.7, 1.4)
    pts = np.stack([np.cos(ang) * radius * aspect, np.sin(ang) * radius / aspect], 1)
    area = 0.5 * abs(np.dot(pts[:, 0], np.roll(pts[:, 1], 1)) - np.dot(pts[:, 1], np.roll(pts[:, 0], 1)))
    pts *= np.sqrt(area_frac * h * w / area)
    lo, hi = pts.min(0), pts.max(0)
    centre = rng.uniform(-lo, [w, h] - hi) if np.all(hi - lo < [w, h]) else np.array([w / 2, h / 2])
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [np.round(pts + centre).astype(np.int32)], 1)
    return m.astype(bool)


def noisy_field(mask: np.ndarray, kpts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    f = vector_field(mask, kpts).reshape(len(kpts), 2, *mask.shape).astype(np.float64)
    ang = np.deg2rad(5.0) * rng.standard_normal(f[:, 0].shape)
    c, s = np.cos(ang), np.sin(ang)
    fx, fy = c * f[:, 0] - s * f[:, 1], s * f[:, 0] + c * f[:, 1]
    out = rng.random(mask.shape) < 0.1
    th = rng.uniform(0, 2 * np.pi, fx.shape)
    fx, fy = np.where(out, np.cos(th), fx), np.where(out, np.sin(th), fy)
    return (np.stack([fx, fy], 1).reshape(-1, *mask.shape) * mask).astype(np.float32)


def make_batch(h: int, w: int, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    masks, fields, truth = [], [], []
    for _ in range(batch):
        m = blob_mask(h, w, rng)
        ys, xs = np.nonzero(m)
        lo, hi = np.array([xs.min(), ys.min()]), np.array([xs.max(), ys.max()])
        kp = rng.uniform(lo, hi, size=(8, 2))  # FPS keypoints project inside or near the object
        kp = np.vstack([kp, (lo + hi) / 2])
        masks.append(m)
        fields.append(noisy_field(m, kp, rng))
        truth.append(kp)
    return torch.from_numpy(np.stack(masks)), torch.from_numpy(np.stack(fields)), np.stack(truth)


def refit_per_image(hyp, pts, vec, usable, tan_t, refine_iters, refine_tol, chunk_elems, early_exit=None):
    """The baseline of this benchmark, the refit as it ran before it was batched: one image at a time, each
    stopping on its own (a host synchronisation, ``bool(live.any())``, per image and Gauss-Newton step):
    the library's refit called per image with its early exit on."""
    parts = [REFIT(hyp[g:g + 1], pts[g:g + 1], vec[g:g + 1], usable[g:g + 1], tan_t, refine_iters,
                   refine_tol, chunk_elems, early_exit=True) for g in range(len(hyp))]
    return torch.cat([k for k, _ in parts]), torch.cat([n for _, n in parts])


class HostReads:
    """Counts the tensor -> host reads of torch calls made inside it (each a device synchronisation on a GPU)."""

    NAMES = ("__bool__", "item", "tolist", "nonzero", "__int__", "__float__", "__index__")

    def __enter__(self):
        self.n, self.saved = 0, {}
        for name in self.NAMES:
            orig = getattr(torch.Tensor, name)
            self.saved[name] = orig

            def counted(t, *a, _orig=orig, **k):
                self.n += 1
                return _orig(t, *a, **k)
            setattr(torch.Tensor, name, counted)
        self.saved_getitem = torch.Tensor.__getitem__
        self.saved_setitem = torch.Tensor.__setitem__

        def is_mask(idx):
            items = idx if isinstance(idx, tuple) else (idx,)
            return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)

        def getitem(t, idx, _orig=self.saved_getitem):
            self.n += is_mask(idx)
            return _orig(t, idx)

        def setitem(t, idx, v, _orig=self.saved_setitem):
            self.n += is_mask(idx)
            return _orig(t, idx, v)
        torch.Tensor.__getitem__, torch.Tensor.__setitem__ = getitem, setitem
        return self

    def __exit__(self, *exc):
        for name, orig in self.saved.items():
            setattr(torch.Tensor, name, orig)
        torch.Tensor.__getitem__, torch.Tensor.__setitem__ = self.saved_getitem, self.saved_setitem


def with_refit(refit, early_exit=None):
    """Make voting use ``refit`` (early exit forced on or off, None: the device's default)."""
    def run(*a, **k):
        return refit(*a, early_exit=early_exit, **k)
    V._refit = run


def count_reads(mask, field, refit, **kwargs) -> int:
    with_refit(refit, early_exit=False)          # the GPU's path, on whatever device runs it
    try:
        with HostReads() as c:
            ransac_voting(mask, field, seed=0, **kwargs)
        return c.n
    finally:
        V._refit = REFIT


def cuda_syncs(mask, field, refit, **kwargs) -> int:
    """Synchronisations CUDA reports in one call (warnings of set_sync_debug_mode)."""
    import warnings
    with_refit(refit)
    try:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            ransac_voting(mask.cuda(), field.cuda(), seed=0, **kwargs)
            torch.cuda.set_sync_debug_mode("default")
        return sum("synchroniz" in str(x.message) for x in w)
    finally:
        V._refit = REFIT


REFIT = V._refit


def time_voting(mask, field, device, repeats, **kwargs):
    mask, field = mask.to(device), field.to(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    ransac_voting(mask, field, seed=0, **kwargs)  # warm-up
    sync()
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        kpts, _ = ransac_voting(mask, field, seed=r, **kwargs)
        sync()
        times.append(time.perf_counter() - t0)
    return times, kpts.cpu().numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--refit-pixels", type=int, default=None, help="ransac_voting(refit_pixels=...), default all")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    print(f"torch {torch.__version__}, CPU threads {torch.get_num_threads()}, devices {[str(d) for d in devices]}, "
          f"refit_pixels {args.refit_pixels}")
    head = ("device", "size", "batch", "mask px", "refit", "ms/img min", "ms/img med", "speed-up", "max err px",
            "host reads")
    print(f"{head[0]:6} {head[1]:>8} {head[2]:>5} {head[3]:>8} {head[4]:>10} {head[5]:>10} {head[6]:>10} "
          f"{head[7]:>8} {head[8]:>10} {head[9]:>10}")
    for h, w in ((120, 160), (480, 640)):
        for batch in args.batch:
            mask, field, truth = make_batch(h, w, batch, seed=batch)
            for device in devices:
                small = h * w * batch <= 120 * 160 * 8 or device.type == "cuda"
                reps = args.repeats if small else max(3, args.repeats // 4)
                res = {}
                for name, refit in (("per-image", refit_per_image), ("batched", REFIT)):
                    with_refit(refit)
                    try:
                        times, kpts = time_voting(mask, field, device, reps, refit_pixels=args.refit_pixels)
                    finally:
                        V._refit = REFIT
                    if device.type == "cuda":
                        reads = cuda_syncs(mask, field, refit, refit_pixels=args.refit_pixels)
                    else:
                        reads = count_reads(mask, field, refit, refit_pixels=args.refit_pixels)
                    res[name] = (times, kpts, reads)
                base = min(res["per-image"][0])
                same = np.allclose(res["per-image"][1], res["batched"][1], atol=1e-4, equal_nan=True)
                for name, (times, kpts, reads) in res.items():
                    err = np.linalg.norm(kpts - truth, axis=-1).max()
                    px = int(mask.sum()) // batch
                    size = f"{h}x{w}"
                    print(f"{device.type:6} {size:>8} {batch:5d} {px:8d} {name:>10} {1e3 * min(times) / batch:10.2f} "
                          f"{1e3 * statistics.median(times) / batch:10.2f} {base / min(times):8.2f} {err:10.2f} "
                          f"{reads:10d}")
                if not same:
                    raise SystemExit(f"{device} {h}x{w} batch {batch}: the two refits give other keypoints")


if __name__ == "__main__":
    main()
