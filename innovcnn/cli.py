"""The ``innovcnn`` command: train, evaluate, run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from datagen.cli import run_cli, setup_logging

__all__ = ["main", "build_parser"]


def _expected() -> tuple:
    from .data import DatasetError
    from .evaluate import EvaluationError
    from .train import TrainError
    errs = [TrainError, DatasetError, EvaluationError]
    try:
        from .metrics import UnitsError
        errs.append(UnitsError)
    except ImportError:
        pass
    return tuple(errs)


def _load(args):
    from datagen.config import load_pipeline, override
    cfg = load_pipeline(args.pipeline)
    if getattr(args, "data", None):
        override(cfg, output=str(Path(args.data).resolve()))
    return cfg


def cmd_train(args) -> int:
    from .pipeline import runs_root, train_stage
    cfg = _load(args)
    summary = train_stage(cfg, args.model, Path(cfg.output), runs_root(cfg, args.out), resume=args.resume,
                          device=args.device, where=args.pipeline, progress=not args.quiet)
    print(json.dumps({str(k): v for k, v in summary.items()}))
    return 0


def cmd_evaluate(args) -> int:
    from .pipeline import evaluate_stage, runs_root
    cfg = _load(args)
    runs = runs_root(cfg, args.runs)
    rep = evaluate_stage(cfg, Path(cfg.output), runs, report_dir=args.out, pvnet=args.pvnet, innov=args.innov,
                         device=args.device, where=args.pipeline, with_innov=not args.no_innov,
                         progress=not args.quiet)
    print(json.dumps({"report": rep["report"], "objects": [
        {k: s[k] for k in ("obj_id", "pvnet", "innov", "improvement") if k in s} for s in rep["summaries"]]}))
    return 0


def cmd_run(args) -> int:
    from .pipeline import run_pipeline
    cfg = _load(args)
    res = run_pipeline(cfg, args.pipeline, device=args.device, progress=not args.quiet)
    print(json.dumps({"report": res["report"], "timings": res["timings"]}))
    return 0


def cmd_ablate(args) -> int:
    from .pipeline import ablation_stage, runs_root
    cfg = _load(args)
    table = ablation_stage(cfg, Path(cfg.output), runs_root(cfg, args.runs), where=args.pipeline,
                           device=args.device, progress=not args.quiet)
    print(json.dumps(table))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="innovcnn", description="PVNet and the Innovation CNN: train, evaluate, run.")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train PVNet or the Innovation CNN, one model per object")
    t.add_argument("pipeline")
    t.add_argument("--model", choices=["pvnet", "innov"], required=True)
    t.add_argument("--data", default=None, help="dataset folder (default: the pipeline's 'output')")
    t.add_argument("--out", default=None, help="runs folder (default: <output>_runs)")
    t.add_argument("--device", choices=["cpu", "cuda"], default=None)
    t.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    t.set_defaults(fn=cmd_train)

    e = sub.add_parser("evaluate", help="evaluate on the test split and write the report")
    e.add_argument("pipeline")
    e.add_argument("--data", default=None)
    e.add_argument("--runs", default=None, help="runs folder (default: <output>_runs)")
    e.add_argument("--pvnet", default=None, help="PVNet checkpoint file (one object) or runs folder")
    e.add_argument("--innov", default=None, help="Innovation CNN checkpoint file (one object) or runs folder")
    e.add_argument("--no-innov", action="store_true", help="evaluate PVNet alone")
    e.add_argument("--out", default=None, help="report folder (default: RUNS/report)")
    e.add_argument("--device", choices=["cpu", "cuda"], default=None)
    e.set_defaults(fn=cmd_evaluate)

    a = sub.add_parser("ablate", help="train and score the Innovation CNN variants of the 'ablation' section")
    a.add_argument("pipeline")
    a.add_argument("--data", default=None)
    a.add_argument("--runs", default=None)
    a.add_argument("--device", choices=["cpu", "cuda"], default=None)
    a.set_defaults(fn=cmd_ablate)

    r = sub.add_parser("run", help="generate, train both models, evaluate; every stage resumes")
    r.add_argument("pipeline")
    r.add_argument("--device", choices=["cpu", "cuda"], default=None)
    r.set_defaults(fn=cmd_run)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(-1 if args.quiet else args.verbose)
    return run_cli("innovcnn", args.fn, args, extra_errors=_expected())


if __name__ == "__main__":
    sys.exit(main())
