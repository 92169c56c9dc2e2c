"""Benchmark: RANSAC voting, milliseconds per image, 9 keypoints, 120x160 and 480x640, CPU (and CUDA).

Masks are random smooth blobs covering about 15% of the image; the field is the exact one from
datagen.targets.vector_field with 5 degrees of angle noise and 10% outlier pixels, like a trained network's.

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
    head = ("device", "size", "batch", "mask px", "ms/img min", "ms/img med", "max err px")
    print(f"{head[0]:6} {head[1]:>8} {head[2]:>5} {head[3]:>8} {head[4]:>10} {head[5]:>10} {head[6]:>10}")
    for h, w in ((120, 160), (480, 640)):
        for batch in args.batch:
            mask, field, truth = make_batch(h, w, batch, seed=batch)
            for device in devices:
                small = h * w * batch <= 120 * 160 * 8 or device.type == "cuda"
                reps = args.repeats if small else max(3, args.repeats // 4)
                times, kpts = time_voting(mask, field, device, reps, refit_pixels=args.refit_pixels)
                err = np.linalg.norm(kpts - truth, axis=-1).max()
                px = int(mask.sum()) // batch
                size = f"{h}x{w}"
                print(f"{device.type:6} {size:>8} {batch:5d} {px:8d} {1e3 * min(times) / batch:10.2f} "
                      f"{1e3 * statistics.median(times) / batch:10.2f} {err:10.2f}")


if __name__ == "__main__":
    main()
