"""PVNet alone against PVNet + Innovation CNN on the `test` split of a generated set of the demo objects.

    python bench/accuracy.py [--pipeline pipelines/accuracy.yaml] [--device cpu|cuda]

Runs the pipeline's stages (generate, train PVNet, train the Innovation CNN, evaluate; each resumes) and prints,
for PVNet and PVNet + Innovation on `test`: ADD(-S) at 0.1 d, the AUC of ADD(-S) over 0 .. 0.5 d, 2D projection
at 5 px, the median ADD(-S) (mm and d), the median voted-keypoint error (px at the network's resolution and at
the source's), the State Distance before and after refinement and ADD(-S) against rho; then the `val` curve
(ADD(-S), AUC, field cosine, mask IoU) against training minutes from each run's metrics.jsonl, and the
settings with the training budget. Nothing is chosen on `test`: the settings are the pipeline file's.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.cli import setup_logging  # noqa: E402
from datagen.config import load_pipeline, to_dict  # noqa: E402
from datagen.generate import generate  # noqa: E402
from innovcnn.checkpoints import run_dir  # noqa: E402
from innovcnn.config import load_sections  # noqa: E402
from innovcnn.evaluate import evaluate_object  # noqa: E402
from innovcnn.pipeline import evaluate_stage, object_ids, runs_root, train_stage  # noqa: E402
from innovcnn.report import summarize  # noqa: E402


def _f(v, nd=2):
    return "-" if v is None or v != v or v in (float("inf"), float("-inf")) else f"{v:.{nd}f}"


def val_curve(metrics: Path) -> list[dict]:
    """The validation records of a metrics.jsonl: [{step, minutes, val...}] (training time, validation excluded)."""
    out = []
    if not metrics.is_file():
        return out
    for line in metrics.read_text().splitlines():
        rec = json.loads(line)
        if rec.get("val") and "train_s" in rec:
            out.append({"step": rec["step"], "minutes": rec["train_s"] / 60.0, **rec["val"]})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "accuracy.yaml"))
    ap.add_argument("--device", default=None)
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.05, 0.1, 0.2],
                    help="test-time refinement steps tried on val; the best val AUC is used on test")
    ap.add_argument("--val-images", type=int, default=100)
    args = ap.parse_args()
    setup_logging(-1)
    cfg = load_pipeline(args.pipeline)
    pv, inn, ev = load_sections(cfg, args.pipeline)
    runs = runs_root(cfg)
    timings = {}
    t = time.perf_counter()
    generate(cfg, out=cfg.output, resume=True, progress=False)
    timings["generate_s"] = round(time.perf_counter() - t, 1)
    for kind in ("pvnet", "innov"):
        t = time.perf_counter()
        train_stage(cfg, kind, Path(cfg.output), runs, device=args.device, where=args.pipeline, progress=False)
        timings[f"train_{kind}_s"] = round(time.perf_counter() - t, 1)
    # the refinement step is chosen on val (never on test): ADD(-S) AUC of PVNet + Innovation per alpha
    t = time.perf_counter()
    choice = []
    for alpha in args.alphas:
        evv = dataclasses.replace(ev, split="val", alpha=alpha, max_images=args.val_images, overlays=0)
        aucs = []
        for oid in object_ids(cfg, ev.objects):
            r = evaluate_object(cfg.output, oid, run_dir(runs, "pvnet", oid) / "checkpoint.pt", evv,
                                innov_ckpt=run_dir(runs, "innov", oid) / "checkpoint.pt", device=args.device,
                                progress=False)
            aucs.append(summarize(r)["innov"]["auc"])
        choice.append((float(np.mean(aucs)), alpha))
        print(f"val: alpha {alpha}: PVNet + Innovation ADD(-S) AUC {np.mean(aucs):.3f}", flush=True)
    best_alpha = max(choice)[1]
    cfg.evaluate = {**cfg.evaluate, "alpha": best_alpha}
    ev = dataclasses.replace(ev, alpha=best_alpha)
    timings["select_alpha_s"] = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    rep = evaluate_stage(cfg, Path(cfg.output), runs, device=args.device, where=args.pipeline, progress=False,
                         extra_settings={"timings": timings, "alpha_chosen_on_val": best_alpha})
    timings["evaluate_s"] = round(time.perf_counter() - t, 1)
    res = {"summaries": rep["summaries"], "report": rep["report"], "timings": timings}
    print(f"pipeline: {args.pipeline}")
    print(f"data: {cfg.train_render.count} rendered + {cfg.train_fuse.count} fused per object, "
          f"val {cfg.val.count}, test {cfg.test.count} images")
    for kind, tc in (("pvnet", pv), ("innov", inn)):
        done = [json.loads(p.read_text()) for p in sorted((runs / kind).glob("obj_*/done.json"))]
        steps = ", ".join(f"obj {d['obj_id']}: {d['steps']} steps, {d['seconds'] / 60:.1f} min on {d['device']}"
                          for d in done)
        print(f"{kind}: {tc.height}x{tc.width}, batch {tc.batch_size}, net_width {tc.net_width}, "
              f"precision {tc.precision}, lr {tc.lr} {tc.lr_schedule} to {tc.lr_min}, zoom prob {tc.zoom.prob} "
              f"fill {tc.zoom.fill}; {steps}")
    print(f"refinement: alpha {ev.alpha} (chosen on val from {args.alphas}), t_max {ev.t_max}, tol {ev.tol}")
    print("\n## test\n")
    print("| object | model | ADD(-S) % | AUC | 2D proj % | median ADD(-S) mm | median / d | median kpt err px "
          "(net) | (source) | SD |\n|---|---|---|---|---|---|---|---|---|---|")
    for s in res["summaries"]:
        for name, label in (("pvnet", "PVNet"), ("innov", "PVNet + Innovation")):
            if name not in s:
                continue
            e = s[name]
            print(f"| {s['obj_id']} | {label} | {_f(e['add_s'])} | {_f(e['auc'], 3)} | {_f(e['proj'])} | "
                  f"{_f(e['median_add_mm'], 1)} | {_f(e['median_add_d'], 3)} | {_f(e['median_kpt_err'])} | "
                  f"{_f(e['median_kpt_err_src'])} | {_f(e['sd'], 3)} |")
        if "improvement" in s:
            i = s["improvement"]
            print(f"| {s['obj_id']} | improvement | {i['add_s']:+.2f} | {i['auc']:+.3f} | {i['proj']:+.2f} | | | | | |")
        c = s.get("curve")
        if c:
            print("\nADD(-S) and SD against rho = alpha t:")
            print("| t | rho | SD | ADD(-S) % |\n|---|---|---|---|")
            for t, rho, sd, acc in zip(c["t"], c["rho"], c["sd"], c["add_acc"]):
                print(f"| {t} | {rho:.2f} | {sd:.4f} | {acc:.2f} |")
    for kind in ("pvnet", "innov"):
        for mfile in sorted((runs / kind).glob("obj_*/metrics.jsonl")):
            curve = val_curve(mfile)
            if not curve:
                continue
            print(f"\n## val against training minutes: {kind} {mfile.parent.name}\n")
            if kind == "pvnet":
                print("| step | minutes | val ADD(-S) % | AUC | median kpt err px | field cosine | mask IoU |\n"
                      "|---|---|---|---|---|---|---|")
                for r in curve:
                    print(f"| {r['step']} | {r['minutes']:.1f} | {_f(r.get('add_s'))} | {_f(r.get('auc'), 3)} | "
                          f"{_f(r.get('median_kpt_err'))} | {_f(r.get('field_cos'), 3)} | {_f(r.get('mask_iou'), 3)} |")
            else:
                print("| step | minutes | val loss |\n|---|---|---|")
                for r in curve:
                    print(f"| {r['step']} | {r['minutes']:.1f} | {_f(r.get('loss'), 4)} |")
    print(f"\ntimings: {res['timings']}")
    print(f"settings: pvnet {json.dumps(to_dict(pv))}")
    print(f"settings: innov {json.dumps(to_dict(inn))}")
    print(f"report: {res['report']}")


if __name__ == "__main__":
    main()
