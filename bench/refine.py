"""Milliseconds per refinement iteration (Algorithm 1: X <- X - alpha F(I, X)) at 120x160.

    python bench/refine.py [--device cpu|cuda] [--batch 1 8] [--iters 10]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from innovcnn.infer.refine import network_innovation, refine  # noqa: E402
from innovcnn.nets.innovation import InnovationCNN  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--iters", type=int, default=10)
    args = ap.parse_args()
    dev = torch.device(args.device)
    net = InnovationCNN(9).to(dev).eval()
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"device: {name}; Innovation CNN (full width), 120x160, K = 9")
    print("| batch | ms per iteration | ms per image-iteration |\n|---|---|---|")
    for B in args.batch:
        img = torch.randn(B, 3, 120, 160, device=dev)
        mask = torch.zeros(B, 120, 160, dtype=torch.bool, device=dev)
        mask[:, 40:80, 50:110] = True
        X0 = torch.nn.functional.normalize(torch.randn(B, 18, 120, 160, device=dev), dim=1)
        F = network_innovation(net, img)
        refine(X0, mask, F, alpha=0.01, t_max=2, tol=0.0)           # warm-up
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        r = refine(X0, mask, F, alpha=0.01, t_max=args.iters, tol=0.0)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ms = 1000 * (time.perf_counter() - t0) / max(int(r.iterations.max()), 1)
        print(f"| {B} | {ms:.1f} | {ms / B:.1f} |", flush=True)


if __name__ == "__main__":
    main()
