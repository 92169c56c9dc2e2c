"""PVNet alone against PVNet + Innovation CNN on the `test` split of a generated set of the demo objects.

    python bench/accuracy.py [--pipeline pipelines/accuracy.yaml] [--device cpu|cuda] [--study RUNS ...]
    python bench/accuracy.py --study-only RUNS_A RUNS_B ... [--step-units U_A U_B ...]   # the study table

Runs the pipeline's stages (generate, train PVNet, train the Innovation CNN, evaluate; each resumes) and prints,
for PVNet and PVNet + Innovation on `test`: ADD(-S) at 0.1 d, the AUC of ADD(-S) over 0 .. 0.5 d, 2D projection
at 5 px, the median ADD(-S) (mm and d), the median voted-keypoint error (px at the network's resolution and at
the source's), the State Distance before and after refinement and ADD(-S) against rho; then the `val` curve
(ADD(-S), AUC, field cosine, mask IoU) against training minutes from each run's metrics.jsonl, and the
settings with the training budget. Nothing is chosen on `test`: the settings are the pipeline file's.
Training time is given in minutes and in budget units (:mod:`innovcnn.nets.budget`, measured at the start on a
CPU); the val curve is also drawn, against units, in ``RUNS/report/val_curve.png``.

``--study``: runs folders of other recipes (each trained with ``innovcnn train`` on the same data, for the same
budget): their val records side by side and ranked by val AUC at the training time they all reached (equal
budget where a step costs differently; the learning-efficiency study; ``--study-only`` prints just that, and
with ``--step-units`` (each recipe's measured cost of a step in units) it compares them at equal steps x cost,
which is what recipes trained side by side on a shared machine need: their minutes say little).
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
from datagen.config.pipeline import load_pipeline, to_dict  # noqa: E402
from datagen.run.generate import generate  # noqa: E402
from innovcnn.config import load_sections  # noqa: E402
from innovcnn.eval.evaluate import evaluate_object  # noqa: E402
from innovcnn.eval.report import finish_figure, summarize  # noqa: E402
from innovcnn.nets.budget import cpu_model, format_budget, read_unit, recorded_unit  # noqa: E402
from innovcnn.nets.checkpoints import RUN_NEUTRAL_KEYS, resolve_device, run_dir  # noqa: E402
from innovcnn.pipeline import evaluate_stage, object_ids, runs_root, train_stage  # noqa: E402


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


def _recipe(runs: Path) -> dict:
    """The PVNet settings a runs folder was trained with (its config.yaml), {} when it has none."""
    import yaml
    p = Path(runs) / "pvnet" / "obj_000001" / "config.yaml"
    try:
        return (yaml.safe_load(p.read_text()) or {}).get("train", {})
    except OSError:
        return {}


def study_table(run_folders: list, unit_ms: float | None, step_units: list | None = None) -> list[str]:
    """The learning-efficiency study: every recipe's val records (PVNet, object 1) as rows, with the settings
    that differ, then the ranking by val AUC at equal budget. The budget of a record is its step times the
    recipe's measured cost of a step in units (``step_units``, one per runs folder: recipes trained side by
    side on a shared machine, whose minutes say little), else its training minutes (in units where ``unit_ms``
    is known); recipes are compared at the budget every recipe reached, within 2%."""
    curves = {str(r): val_curve(Path(r) / "pvnet" / "obj_000001" / "metrics.jsonl") for r in run_folders}
    cost = dict(zip((str(r) for r in run_folders), step_units)) if step_units else {}
    curves = {k: v for k, v in curves.items() if v}
    if not curves:
        return ["(no val records in the study's runs)"]
    recipes = {k: _recipe(Path(k)) for k in curves}
    keys = sorted({key for r in recipes.values() for key in r if key not in RUN_NEUTRAL_KEYS})
    differ = [key for key in keys if len({json.dumps(r.get(key), sort_keys=True) for r in recipes.values()}) > 1]
    cols = ["recipe", *differ, "step", "minutes", "units", "val AUC", "val ADD(-S) %", "median ADD(-S) / d",
            "median kpt px"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]

    def budget(k: str, r: dict) -> float | None:
        if k in cost:
            return r["step"] * float(cost[k])
        return 60000.0 * r["minutes"] / unit_ms if unit_ms else None

    for k, curve in curves.items():
        cells = "".join(f"{json.dumps(recipes[k].get(d))} | " for d in differ)
        for r in curve:
            b = budget(k, r)
            units = f"{b:,.0f}" if b is not None else "-"
            out.append(f"| {Path(k).name} | {cells}{r['step']} | {r['minutes']:.1f} | {units} | "
                       f"{_f(r.get('auc'), 3)} | {_f(r.get('add_s'), 1)} | {_f(r.get('median_add_d'), 3)} | "
                       f"{_f(r.get('median_kpt_err'), 1)} |")
    # equal budget: what every recipe reached (recipes differ in the cost of a step), within 2%
    measure = {k: [(b if (b := budget(k, r)) is not None else r["minutes"], r) for r in c]
               for k, c in curves.items()}
    common = min(max(b for b, _ in m) for m in measure.values()) * 1.02
    at = {k: max(((b, r) for b, r in m if b <= common), key=lambda br: br[0], default=(None, None))[1]
          for k, m in measure.items()}
    ranked = sorted((k for k in at if at[k]), key=lambda k: -(at[k].get("auc") or 0.0))
    what = "units" if cost or unit_ms else "training minutes"
    out += ["", f"Ranked by val AUC at the last record within {common / 1.02:,.1f} {what} (+2%; the budget every "
            f"recipe reached): " + ", ".join(f"{Path(k).name} {at[k].get('auc', float('nan')):.3f} (step "
                                             f"{at[k]['step']})" for k in ranked)]
    return out


def plot_val_curve(curves: dict, path: Path, unit_ms: float | None) -> bool:
    """val AUC and ADD(-S) against training budget (units where known, else minutes), one line per run."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, curve in curves.items():
        x = [60000.0 * r["minutes"] / unit_ms if unit_ms else r["minutes"] for r in curve]
        axes[0].plot(x, [r.get("auc") for r in curve], "o-", label=name)
        axes[1].plot(x, [r.get("add_s") for r in curve], "o-", label=name)
    for a, ylabel in zip(axes, ("val ADD(-S) AUC (0-0.5 d)", "val ADD(-S) % (0.1 d)")):
        a.set_xlabel(f"training budget (units of {unit_ms:.0f} ms)" if unit_ms else "training budget (minutes)")
        a.set_ylabel(ylabel)
    finish_figure(fig, axes, path)
    return True


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "accuracy.yaml"))
    ap.add_argument("--device", default=None)
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3, 0.4],
                    help="test-time refinement steps tried on val; the best val AUC is used on test")
    ap.add_argument("--pnps", nargs="+", default=["iterative", "uncertainty"],
                    help="PnP solvers tried on val; the best PVNet val AUC is used on test")
    ap.add_argument("--val-images", type=int, default=100)
    ap.add_argument("--study", nargs="*", default=[], help="runs folders of other recipes, for the study table")
    ap.add_argument("--study-only", nargs="+", default=None, help="print the study table of these runs folders")
    ap.add_argument("--step-units", type=float, nargs="+", default=None,
                    help="with --study-only: each runs folder's measured cost of a training step in budget units "
                         "(the budget of a record is then its step times that)")
    args = ap.parse_args()
    setup_logging(-1)
    if args.study_only:
        unit = read_unit(args.study_only[0])
        if args.step_units and len(args.step_units) != len(args.study_only):
            ap.error(f"--step-units: {len(args.step_units)} values for {len(args.study_only)} runs folders")
        print("\n".join(study_table(args.study_only, unit["unit_ms"] if unit else None, args.step_units)))
        return
    cfg = load_pipeline(args.pipeline)
    pv, inn, ev = load_sections(cfg, args.pipeline)
    runs = runs_root(cfg)
    unit_ms = recorded_unit(runs, resolve_device(args.device or pv.device))
    print(f"budget unit: {unit_ms} ms on {cpu_model()}" if unit_ms else "budget unit: not measured (GPU)")
    timings = {}
    t = time.perf_counter()
    generate(cfg, out=cfg.output, resume=True, progress=False)
    timings["generate_s"] = round(time.perf_counter() - t, 1)
    for kind in ("pvnet", "innov"):
        t = time.perf_counter()
        train_stage(cfg, kind, Path(cfg.output), runs, device=args.device, where=args.pipeline, progress=False)
        timings[f"train_{kind}_s"] = round(time.perf_counter() - t, 1)
    # the PnP solver and the refinement step are chosen on val (never on test): the solver by PVNet's ADD(-S)
    # AUC, then alpha by PVNet + Innovation's AUC with that solver
    t = time.perf_counter()
    grid = {}
    for pnp in args.pnps:
        for alpha in args.alphas:
            evv = dataclasses.replace(ev, split="val", pnp=pnp, alpha=alpha, max_images=args.val_images, overlays=0)
            sums = [summarize(evaluate_object(cfg.output, oid, run_dir(runs, "pvnet", oid) / "checkpoint.pt", evv,
                                              innov_ckpt=run_dir(runs, "innov", oid) / "checkpoint.pt",
                                              device=args.device, progress=False))
                    for oid in object_ids(cfg, ev.objects)]
            grid[pnp, alpha] = (float(np.mean([s["pvnet"]["auc"] for s in sums])),
                                float(np.mean([s["innov"]["auc"] for s in sums])))
            print(f"val: pnp {pnp}, alpha {alpha}: ADD(-S) AUC PVNet {grid[pnp, alpha][0]:.3f}, "
                  f"PVNet + Innovation {grid[pnp, alpha][1]:.3f}", flush=True)
    best_pnp = max(args.pnps, key=lambda p: (grid[p, args.alphas[0]][0], p == ev.pnp))
    best_alpha = max(args.alphas, key=lambda a: grid[best_pnp, a][1])
    cfg.evaluate = {**cfg.evaluate, "pnp": best_pnp, "alpha": best_alpha}
    ev = dataclasses.replace(ev, pnp=best_pnp, alpha=best_alpha)
    timings["select_on_val_s"] = round(time.perf_counter() - t, 1)
    t = time.perf_counter()
    rep = evaluate_stage(cfg, Path(cfg.output), runs, device=args.device, where=args.pipeline, progress=False,
                         extra_settings={"timings": timings, "chosen_on_val": {"pnp": best_pnp,
                                                                              "alpha": best_alpha}})
    timings["evaluate_s"] = round(time.perf_counter() - t, 1)
    res = {"summaries": rep["summaries"], "report": rep["report"], "timings": timings}
    print(f"pipeline: {args.pipeline}")
    physics = f", {cfg.train_physics.count} physics images" if cfg.train_physics.count else ""
    print(f"data: {cfg.train_render.count} rendered + {cfg.train_fuse.count} fused per object{physics}, "
          f"val {cfg.val.count}, test {cfg.test.count} images")
    for kind, tc in (("pvnet", pv), ("innov", inn)):
        done = [json.loads(p.read_text()) for p in sorted((runs / kind).glob("obj_*/done.json"))]
        steps = ", ".join(f"obj {d['obj_id']}: {format_budget(d.get('budget'))}" for d in done)
        print(f"{kind}: {tc.height}x{tc.width}, batch {tc.batch_size}, net_width {tc.net_width}, "
              f"precision {tc.precision}, lr {tc.lr} {tc.lr_schedule} to {tc.lr_min}, zoom prob {tc.zoom.prob} "
              f"fill {tc.zoom.fill}; {steps}")
    print(f"pnp: {ev.pnp} (chosen on val from {args.pnps}); refinement: alpha {ev.alpha} (chosen on val from "
          f"{args.alphas}), t_max {ev.t_max}, tol {ev.tol}")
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
    def units(minutes):
        return f"{60000.0 * minutes / unit_ms:,.0f}" if unit_ms else "-"

    pv_curves = {}
    for kind in ("pvnet", "innov"):
        for mfile in sorted((runs / kind).glob("obj_*/metrics.jsonl")):
            curve = val_curve(mfile)
            if not curve:
                continue
            print(f"\n## val against training budget: {kind} {mfile.parent.name}\n")
            if kind == "pvnet":
                pv_curves[f"PVNet {mfile.parent.name}"] = curve
                print("| step | minutes | units | val ADD(-S) % | AUC | median ADD(-S) / d | median kpt err px | "
                      "field cosine | mask IoU |\n|---|---|---|---|---|---|---|---|---|")
                for r in curve:
                    print(f"| {r['step']} | {r['minutes']:.1f} | {units(r['minutes'])} | {_f(r.get('add_s'))} | "
                          f"{_f(r.get('auc'), 3)} | {_f(r.get('median_add_d'), 3)} | {_f(r.get('median_kpt_err'))} | "
                          f"{_f(r.get('field_cos'), 3)} | {_f(r.get('mask_iou'), 3)} |")
            else:
                print("| step | minutes | units | val loss |\n|---|---|---|---|")
                for r in curve:
                    print(f"| {r['step']} | {r['minutes']:.1f} | {units(r['minutes'])} | {_f(r.get('loss'), 4)} |")
    if pv_curves and plot_val_curve(pv_curves, runs / "report" / "val_curve.png", unit_ms):
        print(f"\nval curve: {runs / 'report' / 'val_curve.png'}")
    if args.study:
        print("\n## learning-efficiency study (val, PVNet object 1)\n")
        print("\n".join(study_table([str(runs)] + list(args.study), unit_ms)))
    print(f"\ntimings: {res['timings']}")
    print(f"settings: pvnet {json.dumps(to_dict(pv))}")
    print(f"settings: innov {json.dumps(to_dict(inn))}")
    print(f"report: {res['report']}")


if __name__ == "__main__":
    main()
