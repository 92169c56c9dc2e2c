"""Milliseconds per training step at 120x160 for each precision and memory format, with the speed-up over
fp32 NCHW measured in the same run.

    python bench/train_step.py [--device cpu|cuda] [--steps 3] [--batches 16 64] [--width 1.0]

PVNet: one forward + backward + Adam step. Innovation CNN: one update of the inner loop (forward of the
estimator and the autoencoder, L_innov + gamma L_state, backward, Adam step); a batch with T = 2 costs two.
Precisions: fp32 and bf16 (autocast; skipped on a CPU without bf16 units), and fp16 with a grad scaler on
CUDA; each in NCHW and channels_last. Losses run in fp32, as in training.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from innovcnn.losses import innovation_loss, pvnet_loss  # noqa: E402
from innovcnn.nets.innovation import InnovationCNN  # noqa: E402
from innovcnn.nets.pvnet import PVNet  # noqa: E402
from innovcnn.precision import cpu_has_bf16, resolve_precision  # noqa: E402
from innovcnn.train import backward_step  # noqa: E402


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def _step_fn(kind, net, opt, scaler, prec, x, X, mask, field):
    """One forward + backward + optimiser step of ``net`` on the fixed batch (the losses in fp32)."""
    def step():
        with prec.autocast():
            out = net(x) if kind == "pvnet" else net(x, X)
        if kind == "pvnet":
            loss = pvnet_loss({k: v.float() for k, v in out.items()}, mask, field)[0]
        else:
            loss = innovation_loss(out["innov"].float(), out["state_rec"].float(), X.float(), field, mask)[0]
        opt.zero_grad(set_to_none=True)
        backward_step(loss, opt, scaler)
    return step


def time_steps(step, steps, dev):
    step()
    step()
    sync(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    sync(dev)
    return 1000 * (time.perf_counter() - t0) / steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--width", type=float, default=1.0, help="network width multiplier (1.0: the paper's)")
    ap.add_argument("--models", nargs="+", default=["pvnet", "innov"])
    args = ap.parse_args()
    dev = torch.device(args.device)
    H, W, K = 120, 160, 9
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else \
        f"CPU, {torch.get_num_threads()} threads, bf16 units: {cpu_has_bf16()}"
    precisions = ["fp32", "bf16"] + (["fp16"] if dev.type == "cuda" else [])
    if dev.type == "cpu" and not cpu_has_bf16():
        precisions.remove("bf16")
    print(f"device: {name}; {H}x{W}, K = {K}, width {args.width}")
    print("| model | batch | precision | memory format | ms per step | speed-up over fp32 NCHW |\n|---|---|---|---|---|---|")
    for B in args.batches:
        img = torch.randn(B, 3, H, W, device=dev)
        mask = (torch.rand(B, H, W, device=dev) > 0.8).long()
        field = torch.nn.functional.normalize(torch.randn(B, 2 * K, H, W, device=dev), dim=1)
        for kind in args.models:
            base = None
            for pname in precisions:
                for cl in (False, True):
                    torch.manual_seed(0)
                    prec = resolve_precision(pname, dev, cl)
                    net = (PVNet(K, width=args.width) if kind == "pvnet" else
                           InnovationCNN(K, width=args.width)).to(dev).train()
                    prec.prepare(net)
                    opt = torch.optim.Adam(net.parameters(), 1e-3)
                    scaler = torch.amp.GradScaler("cuda") if prec.needs_scaler else None
                    x, X = prec.input(img), prec.input(field * mask.unsqueeze(1))

                    step = _step_fn(kind, net, opt, scaler, prec, x, X, mask, field)
                    ms = time_steps(step, args.steps, dev)
                    base = ms if base is None else base
                    print(f"| {kind} | {B} | {pname} | {'channels_last' if cl else 'NCHW'} | {ms:.0f} | "
                          f"{base / ms:.2f}x |", flush=True)
                    del net, opt, step


if __name__ == "__main__":
    main()
