"""One check of the GPU paths, in about 8 minutes on a machine with an NVIDIA GPU.

    python bench/gpu_check.py [--out /tmp/gpu_check] [--images 400] [--steps 600]

Prints one table: EGL rendering images/s (the demo objects, every file written; the GL renderer string, with
a warning where it is Mesa's llvmpipe although a GPU is present), PVNet and Innovation CNN training ms per
step (bf16 and fp16 autocast, NCHW and channels_last, batch 64, 120x160, through bench/train_step.py), RANSAC
voting ms per image on CUDA (bench/voting.py), and a short PVNet training run's val ADD(-S) and AUC on the
rendered images (a smoke test of the whole CUDA training and evaluation path, not an accuracy figure).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run(cmd: list[str], timeout: int) -> str:
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    print(f"$ {' '.join(cmd)}  ({time.perf_counter() - t:.0f} s, exit {p.returncode})", flush=True)
    if p.returncode:
        print(p.stderr[-2000:])
    return p.stdout


def gl_renderer() -> str:
    from datagen.render.renderer import Renderer  # noqa: F401  (sets up the platform)
    try:
        import pyrender
        from OpenGL import GL
        r = pyrender.OffscreenRenderer(64, 64)
        name = GL.glGetString(GL.GL_RENDERER).decode()
        r.delete()
        return name
    except Exception as exc:  # report, do not stop the check
        return f"unknown ({type(exc).__name__}: {exc})"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/gpu_check")
    ap.add_argument("--images", type=int, default=400, help="rendered images per object for the render check")
    ap.add_argument("--steps", type=int, default=600, help="PVNet training steps of the smoke run")
    args = ap.parse_args()
    import torch

    from datagen.cli import setup_logging
    from datagen.config.pipeline import load_pipeline
    from datagen.run.generate import generate
    from innovcnn.config import load_sections
    from innovcnn.train.loop import train

    setup_logging(-1)
    rows = []
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    renderer = gl_renderer()
    rows.append(("GPU", gpu))
    rows.append(("GL renderer", renderer + ("  (WARNING: software rendering on a GPU machine)"
                                            if "llvmpipe" in renderer.lower() and gpu != "none" else "")))
    cfg = load_pipeline(ROOT / "pipelines" / "demo.yaml")
    cfg.train_render.count, cfg.train_fuse.count, cfg.test.count, cfg.val.count = args.images, 0, 0, 64
    out = Path(args.out) / "data"
    import shutil
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    s = generate(cfg, out=out, resume=False, progress=False)
    n = args.images * len(cfg.objects) + cfg.val.count
    rows.append(("EGL rendering, images/s (640x480, all files written)",
                 f"{n / (time.perf_counter() - t):.1f} ({n} images, {s.get('workers', cfg.generate.workers)} workers)"))

    for line in run([sys.executable, "bench/train_step.py", "--batches", "64", "--steps", "5"], 300).splitlines():
        if line.startswith("| pvnet") or line.startswith("| innov"):
            c = [x.strip() for x in line.strip("|").split("|")]
            rows.append((f"train {c[0]} batch {c[1]} {c[2]} {c[3]}, ms/step", f"{c[4]} ({c[5]} over fp32)"))
    for line in run([sys.executable, "bench/voting.py", "--repeats", "10"], 200).splitlines():
        if "cuda" in line.lower() and "|" in line:
            rows.append(("voting " + " ".join(x.strip() for x in line.strip("|").split("|")[:-1]),
                         line.strip("|").split("|")[-1].strip()))

    pv, _, _ = load_sections(cfg, "demo.yaml")
    pv.max_steps, pv.batch_size, pv.height, pv.width, pv.net_width = args.steps, 32, 120, 160, 1.0
    pv.val_every, pv.val_every_steps, pv.val_images, pv.objects, pv.splits = 0, args.steps, 64, [1], ["train_render"]
    pv.num_workers, pv.precision, pv.device = 6, "auto", "cuda" if torch.cuda.is_available() else "cpu"
    runs = Path(args.out) / "runs"
    shutil.rmtree(runs, ignore_errors=True)
    summ = train("pvnet", out, runs, 1, pv, progress=False)
    val = [json.loads(x) for x in (runs / "pvnet" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    val = [r["val"] for r in val if r.get("val")]
    v = val[-1] if val else {}
    rows.append((f"PVNet {args.steps} steps of 32 at 120x160 ({summ['precision']}), s",
                 f"{summ['seconds']:.0f} ({1000 * summ['seconds'] / max(summ['steps'], 1):.0f} ms/step with loading)"))
    rows.append(("  its val ADD(-S) % / AUC / mask IoU",
                 f"{v.get('add_s', float('nan')):.1f} / {v.get('auc', float('nan')):.3f} / "
                 f"{v.get('mask_iou', float('nan')):.3f}"))
    print("\n| check | result |\n|---|---|")
    for k, val_ in rows:
        print(f"| {k} | {val_} |")


if __name__ == "__main__":
    main()
