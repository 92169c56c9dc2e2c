"""PVNet alone against PVNet + Innovation CNN on the `test` split of a generated set of the demo objects.

    python bench/accuracy.py [--pipeline pipelines/demo.yaml] [--device cpu|cuda]

Runs the pipeline's stages (generate, train PVNet, train the Innovation CNN, evaluate; each resumes) and prints
ADD(-S) and 2D projection side by side with the training budget used. Nothing is tuned on the test split: the
settings are the pipeline file's.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.cli import setup_logging  # noqa: E402
from datagen.config import load_pipeline  # noqa: E402
from innovcnn.config import load_sections  # noqa: E402
from innovcnn.pipeline import run_pipeline, runs_root  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "demo.yaml"))
    ap.add_argument("--device", default=None)
    args = ap.parse_args()
    setup_logging(-1)
    cfg = load_pipeline(args.pipeline)
    pv, inn, ev = load_sections(cfg, args.pipeline)
    res = run_pipeline(cfg, args.pipeline, device=args.device, progress=False)
    runs = runs_root(cfg)
    print(f"pipeline: {args.pipeline}")
    print(f"data: {cfg.train_render.count} rendered + {cfg.train_fuse.count} fused per object, "
          f"test {cfg.test.count} images")
    for kind, tc in (("pvnet", pv), ("innov", inn)):
        done = [json.loads(p.read_text()) for p in sorted((runs / kind).glob("obj_*/done.json"))]
        steps = ", ".join(f"obj {d['obj_id']}: {d['steps']} steps, {d['seconds']:.0f} s on {d['device']}" for d in done)
        print(f"{kind}: {tc.height}x{tc.width}, batch {tc.batch_size}, net_width {tc.net_width}; {steps}")
    print(f"refinement: alpha {ev.alpha}, t_max {ev.t_max}, tol {ev.tol}")
    print("| object | PVNet ADD(-S) | + Innovation | PVNet 2D proj | + Innovation |\n|---|---|---|---|---|")
    for s in res["summaries"]:
        i = s.get("innov", {})
        print(f"| {s['obj_id']} | {s['pvnet']['add_s']:.2f} | {i.get('add_s', float('nan')):.2f} | "
              f"{s['pvnet']['proj']:.2f} | {i.get('proj', float('nan')):.2f} |")
    print(f"timings: {res['timings']}")
    print(f"report: {res['report']}")


if __name__ == "__main__":
    main()
