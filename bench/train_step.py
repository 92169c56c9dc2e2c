"""Milliseconds per training step at 120x160, batch 8 and 64, on whatever device is present.

    python bench/train_step.py [--device cpu|cuda] [--steps 3]

PVNet: one forward + backward + Adam step. Innovation CNN: one update of the inner loop (forward of the
estimator and the autoencoder, L_innov + gamma L_state, backward, Adam step); a batch with T = 2 costs two.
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
from innovcnn.train import backward_step  # noqa: E402


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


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
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 64])
    args = ap.parse_args()
    dev = torch.device(args.device)
    amp = dev.type == "cuda"
    H, W, K = 120, 160, 9
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"device: {name}; 120x160, K = 9, mixed precision: {amp}")
    print("| model | batch | ms per step |\n|---|---|---|")
    for B in args.batches:
        img = torch.randn(B, 3, H, W, device=dev)
        mask = (torch.rand(B, H, W, device=dev) > 0.8).long()
        field = torch.nn.functional.normalize(torch.randn(B, 2 * K, H, W, device=dev), dim=1)
        scaler = torch.amp.GradScaler("cuda") if amp else None
        for kind in ("pvnet", "innov"):
            net = (PVNet(K) if kind == "pvnet" else InnovationCNN(K)).to(dev).train()
            opt = torch.optim.Adam(net.parameters(), 1e-3)

            def step():
                with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=amp):
                    if kind == "pvnet":
                        out = net(img)
                    else:
                        out = net(img, field * mask.unsqueeze(1))
                if kind == "pvnet":
                    loss = pvnet_loss({k: v.float() for k, v in out.items()}, mask, field)[0]
                else:
                    loss = innovation_loss(out["innov"].float(), out["state_rec"].float(), field, field, mask)[0]
                opt.zero_grad(set_to_none=True)
                backward_step(loss, opt, scaler)
            print(f"| {kind} | {B} | {time_steps(step, args.steps, dev):.0f} |", flush=True)


if __name__ == "__main__":
    main()
