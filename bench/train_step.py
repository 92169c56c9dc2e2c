"""Milliseconds per PVNet training step on this machine: the budget unit first, then, at the demo's and the
accuracy bench's sizes, eager fp32 NCHW, eager fp32 channels_last and compiled fp32 channels_last on one fixed
batch, and the trainer itself (data loading, augmentation, the field target and logging included) with the
pipeline's settings and with each loader choice, all with the speed-up over eager fp32 in the same run.

    python bench/train_step.py [--sizes demo accuracy] [--steps 8] [--trainer-steps 30] [--no-compile] [--data DIR]
    python bench/train_step.py --precisions      # also bf16 (CPUs with bf16 units, GPUs) and fp16 (GPUs)

Fixed-batch rows: ``--steps`` timed steps (the median) after two warm-up steps; the compiled row also prints
its warm-up (the first two steps, where torch.compile builds its kernels). Trainer rows: ``innovcnn.train``
on a small synthetic 640x480 JPEG dataset (tests/bop_fixture.py), or with ``--data DIR`` on a generated
dataset's object 1 and the pipeline's splits (e.g. the demo's), for ``--trainer-steps`` steps with
``log_every: 1``; ms per step is the training clock between step 6 and the last (validation off), and "waits
for data" is the part of it the step spent waiting for its batch. Every row uses the threads the trainer's
``num_threads: 0`` gives (the cores less the loader's workers). The budget unit is the fixed-batch eager fp32
channels_last step at 96x128, half width, batch 16 (:mod:`innovcnn.nets.budget`).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from datagen.config.pipeline import load_pipeline  # noqa: E402
from innovcnn.config import load_sections  # noqa: E402
from innovcnn.nets.budget import available_cores, cpu_model, measure_unit_ms, resolve_threads  # noqa: E402
from innovcnn.nets.innovation import InnovationCNN  # noqa: E402
from innovcnn.nets.losses import innovation_loss, pvnet_loss  # noqa: E402
from innovcnn.nets.precision import cpu_has_bf16, resolve_precision  # noqa: E402
from innovcnn.nets.pvnet import PVNet  # noqa: E402
from innovcnn.train.loop import train  # noqa: E402
from innovcnn.train.steps import backward_step  # noqa: E402

SIZES = {"demo": ROOT / "pipelines" / "demo.yaml", "accuracy": ROOT / "pipelines" / "accuracy.yaml"}


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def fixed_batch_ms(kind, B, H, W, width, prec, compiled, steps, dev, K=9):
    """(median ms per step, warm-up seconds of the first two steps) of forward + backward + Adam on one fixed
    batch (losses in fp32, as in training)."""
    g = torch.Generator().manual_seed(0)
    img = torch.randn(B, 3, H, W, generator=g).to(dev)
    mask = (torch.rand(B, H, W, generator=g) > 0.8).long().to(dev)
    field = torch.nn.functional.normalize(torch.randn(B, 2 * K, H, W, generator=g), dim=1).to(dev)
    torch.manual_seed(0)
    net = (PVNet(K, width=width) if kind == "pvnet" else InnovationCNN(K, width=width)).to(dev).train()
    prec.prepare(net)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    scaler = torch.amp.GradScaler("cuda") if prec.needs_scaler else None
    fwd = torch.compile(net) if compiled else net
    x, X = prec.input(img), prec.input(field * mask.unsqueeze(1))

    def step():
        with prec.autocast():
            out = fwd(x) if kind == "pvnet" else fwd(x, X)
        if kind == "pvnet":
            loss = pvnet_loss({k: v.float() for k, v in out.items()}, mask, field)[0]
        else:
            loss = innovation_loss(out["innov"].float(), out["state_rec"].float(), X.float(), field, mask)[0]
        opt.zero_grad(set_to_none=True)
        backward_step(loss, opt, scaler)

    t0 = time.perf_counter()
    step()
    step()
    sync(dev)
    warm = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        sync(dev)
        times.append(time.perf_counter() - t)
    times.sort()
    return 1000.0 * times[len(times) // 2], warm


def trainer_ms(data: Path, tc, steps: int, dev: str, real: bool = False) -> dict:
    """The trainer's ms per step (and ms a step waited for data) between step 6 and step ``steps``; ``real``:
    ``data`` is a generated dataset (the pipeline's splits), else the synthetic train_render split."""
    tc = dataclasses.replace(tc, max_steps=steps, log_every=1, val_every=0, val_every_steps=0, train_sources=[],
                             epochs=10_000, **({} if real else {"splits": ["train_render"]}))
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        s = train("pvnet", data, out, 1, tc, progress=False, device=dev)
        wall = time.perf_counter() - t0
        lines = [json.loads(x) for x in (Path(out) / "pvnet" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    rec = {m["step"]: m for m in lines if "loss" in m}
    a, b = rec[6], rec[steps]
    n = steps - 6
    return {"ms": 1000.0 * (b["train_s"] - a["train_s"]) / n, "wait_ms": 1000.0 * (b["data_s"] - a["data_s"]) / n,
            "threads": s["threads"], "first_steps_s": a["train_s"], "wall_s": wall}


def _trainer_variants(pv, dev, compile_rows: bool) -> list:
    """(name, settings changed) of the trainer rows: the pipeline's settings, then each loader choice and the
    other compile setting."""
    variants: list = [("trainer, the pipeline's settings (the default)", {})]
    if pv.num_workers == 0:
        variants.append(("trainer, loading in the step", {"prefetch": 0}) if pv.prefetch else
                        ("trainer, a prefetch thread", {"prefetch": 1}))
    for w in (0, 1):
        if w != pv.num_workers:
            variants.append((f"trainer, num_workers {w}", {"num_workers": w}))
    if compile_rows:
        variants.append((f"trainer, compile {not pv.compile}", {"compile": not pv.compile}))
    return variants


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--sizes", nargs="+", default=["demo", "accuracy"], choices=sorted(SIZES))
    ap.add_argument("--steps", type=int, default=8, help="timed fixed-batch steps per row (the median)")
    ap.add_argument("--trainer-steps", type=int, default=30)
    ap.add_argument("--no-compile", action="store_true", help="leave out the compiled rows")
    ap.add_argument("--data", default=None, help="a generated dataset (object 1) for the trainer rows instead of "
                    "the synthetic 64-image split, e.g. the demo's out/demo")
    ap.add_argument("--precisions", action="store_true", help="also every precision the device has, both models")
    args = ap.parse_args()
    dev = torch.device(args.device)
    from bop_fixture import write_tiny_bop

    if dev.type == "cpu":
        unit = measure_unit_ms(steps=args.steps)
        print(f"budget unit: {unit:.0f} ms (eager fp32 channels_last PVNet, 96x128, half width, batch 16, "
              f"{available_cores()} threads) on {cpu_model()}, bf16 units: {cpu_has_bf16()}", flush=True)
    else:
        print(f"device: {torch.cuda.get_device_name(dev)} (the budget unit is a CPU measure)", flush=True)
    tmp = tempfile.TemporaryDirectory()
    if args.data:
        data = Path(args.data)
    else:
        data = Path(tmp.name) / "data"
        write_tiny_bop(data, n_images=64, split="train_render", seed=1, size=(480, 640))
    print("\n| size | step | threads | ms per step | waits for data ms | speed-up over eager fp32 NCHW | "
          "over eager fp32 channels_last | compile warm-up s |\n|---|---|---|---|---|---|---|---|", flush=True)
    measured = {}
    for size in args.sizes:
        cfg = load_pipeline(SIZES[size])
        pv = load_sections(cfg, str(SIZES[size]))[0]
        B, H, W, width = pv.batch_size, pv.height, pv.width, pv.net_width
        label = f"{size} ({H}x{W}, width {width}, batch {B})"
        key = (B, H, W, width, pv.num_workers, pv.prefetch, pv.compile, pv.precision)
        if key in measured:                      # the same step and loader as a size already measured
            print(f"| {label} | the same step and settings as {measured[key]}: the rows above | | | | | | |",
                  flush=True)
            continue
        measured[key] = size
        threads = resolve_threads(0, 0)
        torch.set_num_threads(threads)
        fp32 = resolve_precision("fp32", dev, False)
        fp32_cl = resolve_precision("fp32", dev, True)
        base, _ = fixed_batch_ms("pvnet", B, H, W, width, fp32, False, args.steps, dev)
        cl, _ = fixed_batch_ms("pvnet", B, H, W, width, fp32_cl, False, args.steps, dev)

        def row(name, ms, thr, wait="", warm="", label=label, base=base, cl=cl):
            print(f"| {label} | {name} | {thr} | {ms:.0f} | {wait} | {base / ms:.2f}x | {cl / ms:.2f}x | {warm} |",
                  flush=True)

        row("eager fp32 NCHW, fixed batch", base, threads)
        row("eager fp32 channels_last, fixed batch", cl, threads)
        if not args.no_compile:
            ms, warm = fixed_batch_ms("pvnet", B, H, W, width, fp32_cl, True, args.steps, dev)
            row("compiled fp32 channels_last, fixed batch", ms, threads, warm=f"{warm:.0f}")
        for name, over in _trainer_variants(pv, dev, not args.no_compile):
            tc = dataclasses.replace(pv, **over)
            r = trainer_ms(data, tc, args.trainer_steps, args.device, real=bool(args.data))
            row(f"{name}: workers {tc.num_workers}, prefetch {tc.prefetch}, compile {tc.compile}, {tc.precision}",
                r["ms"], r["threads"],
                wait=f"{r['wait_ms']:.0f}", warm=f"{r['first_steps_s']:.0f} (6 steps)" if tc.compile else "")
    if args.precisions:
        print("\n| model | batch | precision | memory format | ms per step | speed-up over fp32 NCHW |\n"
              "|---|---|---|---|---|---|")
        precisions = ["fp32"] + (["bf16"] if dev.type == "cuda" or cpu_has_bf16() else []) + \
            (["fp16"] if dev.type == "cuda" else [])
        for kind in ("pvnet", "innov"):
            ref = None
            for pname in precisions:
                for cl_ in (False, True):
                    ms, _ = fixed_batch_ms(kind, 16, 120, 160, 1.0, resolve_precision(pname, dev, cl_), False,
                                           args.steps, dev)
                    ref = ref or ms
                    print(f"| {kind} | 16 | {pname} | {'channels_last' if cl_ else 'NCHW'} | {ms:.0f} | "
                          f"{ref / ms:.2f}x |", flush=True)
    tmp.cleanup()


if __name__ == "__main__":
    main()
