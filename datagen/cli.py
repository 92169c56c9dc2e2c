"""The ``datagen`` command: keypoints, generate, inspect, export-pvnet.

The library never parses argv; this module maps flags onto the typed config and reports errors as one
line on stderr with a non-zero exit.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .config.splits import SPLITS, TRAINING_SPLITS

__all__ = ["main", "build_parser", "setup_logging", "run_cli"]

log = logging.getLogger("datagen")


def setup_logging(verbose: int = 0) -> None:
    level = logging.DEBUG if verbose > 1 else logging.INFO if verbose >= 0 else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for noisy in ("trimesh", "distributed", "PIL", "matplotlib"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _expected_errors() -> tuple:
    """datagen's error base class (every module's errors derive from it) and the operating system's."""
    from .errors import DatagenError
    return (DatagenError, OSError)


def _message(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror}"
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def run_cli(prog: str, fn, args, extra_errors: tuple = ()) -> int:
    """Run ``fn(args)``; expected errors (datagen's, the operating system's and ``extra_errors``) become one
    line on stderr and exit code 2."""
    try:
        rc = fn(args)
        return int(rc or 0)
    except _expected_errors() + tuple(extra_errors) as exc:
        print(f"{prog}: error: {_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


# -------------------------------------------------------------------------------------------- commands


def cmd_keypoints(args) -> int:
    from . import keypoints
    from .models import mesh
    m = mesh.load_mesh(args.mesh, units=args.units, texture=None)
    try:
        kp = keypoints.keypoints_json(m.vertices, args.num_fps, not args.no_center, source=args.mesh)
    except keypoints.KeypointError as exc:
        raise exc.with_hint("lower --num-fps or use a mesh with more vertices") from None
    if args.out:
        from .bop.format import write_json_atomic
        write_json_atomic(args.out, kp)
    if args.json or not args.out:
        if args.json:
            print(json.dumps(kp))
        else:
            for i, p in enumerate(kp["fps"]):
                print(f"fps {i}: {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} mm")
            if kp["center"] is not None:
                c = kp["center"]
                print(f"center: {c[0]:.4f} {c[1]:.4f} {c[2]:.4f} mm")
    return 0


def load_config_with_flags(args):
    from .config.pipeline import load_pipeline, override
    from .config.validation import validate
    cfg = load_pipeline(args.pipeline)
    out = getattr(args, "out", None)
    override(cfg, **{"output": str(Path(out).resolve()) if out else None, "seed": getattr(args, "seed", None),
                     **{s.count_key: getattr(args, s.short, None) for s in SPLITS.values()},
                     "generate.workers": getattr(args, "workers", None),
                     "generate.backend": getattr(args, "backend", None),
                     "generate.scheduler": getattr(args, "scheduler", None),
                     "render.platform": getattr(args, "platform", None)})
    validate(cfg, f"{args.pipeline} (with command-line flags)")
    return cfg


def cmd_generate(args) -> int:
    from .run.generate import generate
    cfg = load_config_with_flags(args)
    summary = generate(cfg, out=cfg.output, objects=args.objects, resume=args.resume, overwrite=args.overwrite,
                       progress=not args.quiet, dask_timeout_s=args.scheduler_timeout)
    print(json.dumps(summary))
    return 0


def cmd_examples(args) -> int:
    from .tools.examples import copy_examples
    for d in copy_examples(args.dest):
        print(d)
    return 0


def cmd_inspect(args) -> int:
    from .tools.inspection import SHEET_NAME, inspect_dataset
    sheet = args.sheet or (Path(args.out) / SHEET_NAME if args.out else None)
    report = inspect_dataset(args.dir, sheet=sheet, samples=args.samples, verify=args.verify)
    print(json.dumps(report, indent=1))
    problems = report["problems"]
    if problems:
        more = f" (and {len(problems) - 1} more, listed in the report)" if len(problems) > 1 else ""
        print(f"datagen: {args.dir}: {len(problems)} problem(s): {problems[0]}{more}", file=sys.stderr)
        return 1
    return 0


def cmd_export_pvnet(args) -> int:
    from .tools.export import export_pvnet
    n = export_pvnet(args.dir, args.object, args.out, splits=args.splits)
    print(json.dumps({"exported": n, "out": str(args.out)}))
    return 0


def _count(s: str) -> int:
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {s!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="datagen", description="Headless synthetic training data for 6D pose "
                                "estimation, in the BOP format.")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, warnings only")
    sub = p.add_subparsers(dest="command", required=True)

    k = sub.add_parser("keypoints", help="FPS keypoints of a mesh (mm)")
    k.add_argument("mesh")
    k.add_argument("--num-fps", type=_count, default=8, help="FPS keypoints to pick (default 8)")
    k.add_argument("--no-center", action="store_true", help="do not append the bounding-box centre")
    k.add_argument("--units", choices=["mm", "m"], default=None, help="mesh units (default: guessed, with a warning)")
    k.add_argument("--json", action="store_true", help="print JSON")
    k.add_argument("--out", type=Path, default=None, help="write the JSON to this file")
    k.set_defaults(fn=cmd_keypoints)

    g = sub.add_parser("generate", help="generate the dataset of a pipeline")
    g.add_argument("pipeline")
    g.add_argument("--out", default=None, help="output folder (default: the pipeline's 'output')")
    g.add_argument("--objects", type=int, nargs="+", default=None, help="object ids to generate")
    for s in SPLITS.values():
        g.add_argument(f"--{s.short}", type=_count, default=None, help=s.help)
    g.add_argument("--workers", type=int, default=None)
    g.add_argument("--backend", choices=["loky", "dask"], default=None)
    g.add_argument("--scheduler", default=None, help="dask scheduler address (default: a LocalCluster)")
    g.add_argument("--scheduler-timeout", type=float, default=None,
                   help="seconds to wait for the dask scheduler (default 20, or env DATAGEN_DASK_TIMEOUT_S)")
    g.add_argument("--platform", choices=["egl", "osmesa"], default=None, help="OpenGL platform")
    g.add_argument("--seed", type=int, default=None)
    g.add_argument("--resume", action="store_true", help="continue an interrupted run (inputs must be unchanged)")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the dataset in the output folder (only a folder datagen wrote)")
    g.set_defaults(fn=cmd_generate)

    x = sub.add_parser("examples", help="copy the demo objects and pipelines into a folder (run them from there)")
    x.add_argument("dest")
    x.set_defaults(fn=cmd_examples)

    i = sub.add_parser("inspect", help="dataset summary, completeness and damage checks, a contact sheet PNG",
                       description="Counts, pose coverage and a contact sheet; the images, objects and splits "
                       "that dataset.yaml promises and the dataset lacks; with --verify every file decoded. "
                       "Exits 1 when anything is missing or broken.")
    i.add_argument("dir")
    i.add_argument("--verify", action="store_true", help="decode every image, depth and mask file")
    i.add_argument("--out", default=None, help="folder for the contact sheet inspect.png (default: DIR)")
    i.add_argument("--sheet", default=None, help="contact sheet file (overrides --out)")
    i.add_argument("--samples", type=_count, default=16, help="images on the contact sheet (0: no sheet)")
    i.set_defaults(fn=cmd_inspect)

    e = sub.add_parser("export-pvnet", help="export one object to clean-pvnet's custom format")
    e.add_argument("dir")
    e.add_argument("--object", type=int, required=True)
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--splits", nargs="+", default=list(TRAINING_SPLITS))
    e.set_defaults(fn=cmd_export_pvnet)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(-1 if args.quiet else args.verbose)
    return run_cli("datagen", args.fn, args)


if __name__ == "__main__":
    sys.exit(main())
