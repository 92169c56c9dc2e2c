"""The ``innovcnn`` command: train, evaluate, run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from datagen.cli import run_cli, setup_logging

__all__ = ["main", "build_parser"]


def _expected() -> tuple:
    from .errors import InnovcnnError
    return (InnovcnnError,)


def _load(args):
    from datagen.config.pipeline import load_pipeline, override
    cfg = load_pipeline(args.pipeline)
    if getattr(args, "data", None):
        override(cfg, output=str(Path(args.data).resolve()))
    return cfg


def cmd_train(args) -> int:
    from .pipeline import runs_root, train_stage
    cfg = _load(args)
    if args.restart and args.resume:
        from .errors import TrainError
        raise TrainError("--restart and --resume exclude each other")
    summary = train_stage(cfg, args.model, Path(cfg.output), runs_root(cfg, args.out), resume=args.resume,
                          device=args.device, where=args.pipeline, progress=not args.quiet, restart=args.restart)
    print(json.dumps({str(k): v for k, v in summary.items()}))
    return 0


def cmd_evaluate(args) -> int:
    from .pipeline import evaluate_stage, runs_root
    cfg = _load(args)
    runs = runs_root(cfg, args.runs)
    over: dict[str, Any] = {}
    if args.test_data:
        over["data"] = {"root": str(Path(args.test_data).resolve()),
                        "split": args.split or (cfg.evaluate or {}).get("split", "test")}
    elif args.split:
        over["split"] = args.split
    if args.targets:
        over["test_targets"] = str(Path(args.targets).resolve())
    if args.objects:
        over["objects"] = list(args.objects)
    if args.min_visib_fract is not None:
        over["min_visib_fract"] = args.min_visib_fract
    if over:
        cfg.evaluate = {**(cfg.evaluate or {}), **over}
    rep = evaluate_stage(cfg, Path(cfg.output), runs, report_dir=args.out, pvnet=args.pvnet, innov=args.innov,
                         device=args.device, where=args.pipeline, with_innov=not args.no_innov,
                         progress=not args.quiet, bop_results=args.bop_results, bop_dataset=args.bop_dataset)
    print(json.dumps({"report": rep["report"], "bop_results": rep.get("bop_results"), "objects": [
        {k: s[k] for k in ("obj_id", "pvnet", "innov", "improvement") if k in s} for s in rep["summaries"]]}))
    return 0


def cmd_run(args) -> int:
    from .pipeline import run_pipeline
    cfg = _load(args)
    res = run_pipeline(cfg, args.pipeline, device=args.device, progress=not args.quiet)
    if res.get("rank", 0) == 0:
        print(json.dumps({"report": res["report"], "timings": res["timings"]}))
    return 0


def cmd_predict(args) -> int:
    from .config import load_sections
    from .errors import EvaluationError
    from .pipeline import object_ids, runs_root
    from .predict import Predictor, parse_K, predict_images
    cfg = _load(args)
    _, _, ev = load_sections(cfg, args.pipeline)
    try:
        K = parse_K(args.K)
    except ValueError as exc:
        raise EvaluationError(str(exc)) from None
    images = _image_files(args.images)
    ids = object_ids(cfg, args.objects or ev.objects, EvaluationError)
    pred = Predictor(cfg.output, runs_root(cfg, args.runs), ids, ev, refine=not args.no_refine, device=args.device)
    done = predict_images(pred, images, K, args.out, strict=args.strict)
    print(json.dumps({**done, "objects": ids, "out": str(args.out)}))
    return 0


def _image_files(items: list[str]) -> list[Path]:
    """The images named on the command line: files as given, folders' image files (by suffix) sorted by name."""
    from .errors import EvaluationError
    from .predict import IMAGE_SUFFIXES
    images = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            images += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            images.append(p)
        else:
            raise EvaluationError(f"{p}: no such image or folder")
    if not images:
        raise EvaluationError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {' '.join(items)}")
    return images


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
    for add in (_add_train, _add_evaluate, _add_ablate, _add_predict, _add_run):
        add(sub)
    return p


def _add_train(sub) -> None:
    t = sub.add_parser("train", help="train PVNet or the Innovation CNN, one model per object")
    t.add_argument("pipeline")
    t.add_argument("--model", choices=["pvnet", "innov"], required=True)
    t.add_argument("--data", default=None, help="dataset folder (default: the pipeline's 'output')")
    t.add_argument("--out", default=None, help="runs folder (default: <output>_runs)")
    t.add_argument("--device", choices=["cpu", "cuda"], default=None)
    t.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    t.add_argument("--restart", action="store_true",
                   help="delete the object's run (checkpoint, metrics, done marker) and train from scratch")
    t.set_defaults(fn=cmd_train)


def _add_evaluate(sub) -> None:
    e = sub.add_parser("evaluate", help="evaluate on the test split and write the report")
    e.add_argument("pipeline")
    e.add_argument("--data", default=None)
    e.add_argument("--runs", default=None, help="runs folder (default: <output>_runs)")
    e.add_argument("--pvnet", default=None, help="PVNet checkpoint file (one object) or runs folder")
    e.add_argument("--innov", default=None, help="Innovation CNN checkpoint file (one object) or runs folder")
    e.add_argument("--no-innov", action="store_true", help="evaluate PVNet alone")
    e.add_argument("--test-data", default=None, metavar="ROOT",
                   help="a BOP dataset to score instead of the generated test split (sets evaluate.data)")
    e.add_argument("--split", default=None, help="the split scored (default: evaluate.split, test)")
    e.add_argument("--targets", default=None, metavar="FILE", help="a BOP targets file (test_targets_bop19.json)")
    e.add_argument("--objects", type=int, nargs="+", default=None, help="object ids scored (evaluate.objects)")
    e.add_argument("--min-visib-fract", type=float, default=None,
                   help="score instances at least this visible (default 0.1 on --test-data, else 0)")
    e.add_argument("--out", default=None, help="report folder (default: RUNS/report)")
    e.add_argument("--device", choices=["cpu", "cuda"], default=None)
    e.add_argument("--bop-results", default=None, metavar="DIR",
                   help="also write BOP19 CSVs (METHOD_DATASET-SPLIT.csv) for PVNet and PVNet + Innovation")
    e.add_argument("--bop-dataset", default=None, help="DATASET in the CSV names (default: the data folder's name)")
    e.set_defaults(fn=cmd_evaluate)


def _add_ablate(sub) -> None:
    a = sub.add_parser("ablate", help="train and score the Innovation CNN variants of the 'ablation' section")
    a.add_argument("pipeline")
    a.add_argument("--data", default=None)
    a.add_argument("--runs", default=None)
    a.add_argument("--device", choices=["cpu", "cuda"], default=None)
    a.set_defaults(fn=cmd_ablate)


def _add_predict(sub) -> None:
    pr = sub.add_parser("predict", help="estimate poses on new images with the trained models")
    pr.add_argument("pipeline")
    pr.add_argument("images", nargs="+", metavar="IMAGE_OR_DIR")
    pr.add_argument("--K", required=True, help="fx,fy,cx,cy or a JSON file (3x3, BOP camera.json or cam_K)")
    pr.add_argument("--objects", type=int, nargs="+", default=None)
    pr.add_argument("--no-refine", action="store_true", help="PVNet's pose only (no Innovation CNN)")
    pr.add_argument("--out", required=True, help="folder for predictions.jsonl, predictions_bop19.csv, overlays/ "
                    "(replacing an earlier predict run's files there)")
    pr.add_argument("--strict", action="store_true",
                    help="stop at the first bad (empty, undecodable) image instead of skipping it with a warning")
    pr.add_argument("--data", default=None, help="the dataset the models were trained on (default: output)")
    pr.add_argument("--runs", default=None)
    pr.add_argument("--device", choices=["cpu", "cuda"], default=None)
    pr.set_defaults(fn=cmd_predict)


def _add_run(sub) -> None:
    r = sub.add_parser("run", help="generate, train both models, evaluate; every stage resumes")
    r.add_argument("pipeline")
    r.add_argument("--device", choices=["cpu", "cuda"], default=None)
    r.set_defaults(fn=cmd_run)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(-1 if args.quiet else args.verbose)
    try:
        return run_cli("innovcnn", args.fn, args, extra_errors=_expected())
    finally:
        _destroy_process_group()


def _destroy_process_group() -> None:
    """End a torchrun run's process group (started by training), so that it exits cleanly."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
