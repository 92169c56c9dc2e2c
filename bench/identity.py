"""Byte-identity check for refactors: a fixed dataset and a seeded run, reduced to a manifest of digests.

    python bench/identity.py --out /tmp/ident_before.json            # before the change
    python bench/identity.py --out /tmp/ident_after.json --compare /tmp/ident_before.json

(from the same checkout: ``dataset.yaml`` records the paths of the meshes)

Generates a small dataset of the three demo objects with every split (train_render, train_fuse, test, val) on two
workers, then trains a seeded 20-step PVNet and a 20-step Innovation CNN on it and evaluates both on `test`. The
manifest holds the sha1 of every dataset file, the losses of every training step, the sha1 of every checkpoint's
weights (the tensors, not the file, whose metadata holds the training time) and the evaluation's per-image rows.
``--compare`` prints what differs and exits 1 when anything does: a refactor changes no output byte.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.cli import setup_logging  # noqa: E402
from datagen.config.pipeline import load_pipeline  # noqa: E402
from datagen.run.generate import generate  # noqa: E402
from innovcnn.nets.checkpoints import load_checkpoint  # noqa: E402
from innovcnn.pipeline import evaluate_stage, runs_root, train_stage  # noqa: E402

STEPS = {"max_steps": 20, "batch_size": 4, "height": 48, "width": 64, "net_width": 0.25, "num_workers": 0,
         "num_threads": 1, "val_every": 0, "log_every": 1}
# values that are times, not results
VOLATILE = {"time_s", "train_s", "data_s", "time", "seconds"}


def pipeline(tmp: Path) -> Path:
    objects = [{"id": i, "name": n, "mesh": str(ROOT / f"assets/objects/demo_0{i}_{n}.obj"), "units": "mm"}
               for i, n in ((1, "gourd"), (2, "horn"), (3, "tuber"))]
    p = tmp / "identity.yaml"
    p.write_text(yaml.safe_dump({
        "seed": 11, "output": str(tmp / "data"), "objects": objects,
        "camera": {"width": 160, "height": 120, "K": [[143.1, 0.0, 81.3], [0.0, 143.4, 60.5], [0.0, 0.0, 1.0]]},
        "train_render": {"count": 12}, "train_fuse": {"count": 12}, "test": {"count": 6}, "val": {"count": 4},
        "generate": {"workers": 2, "scene_size": 4, "shard_size": 2},
        "pvnet": {**STEPS, "objects": [1]}, "innov": {**STEPS, "T": 2, "objects": [1]},
        "evaluate": {"objects": [1], "t_max": 2, "overlays": 0, "batch_size": 3}}))
    return p


def sha1(b: bytes) -> str:
    return hashlib.sha1(b).hexdigest()


def manifest(tmp: Path) -> dict:
    p = pipeline(tmp)
    cfg = load_pipeline(p)
    data = Path(cfg.output)
    generate(cfg, out=data, progress=False)
    runs = runs_root(cfg)
    for kind in ("pvnet", "innov"):
        train_stage(cfg, kind, data, runs, where=str(p), progress=False)
    rep = evaluate_stage(cfg, data, runs, where=str(p), progress=False)
    # dataset.yaml records the working folder's path: hashed with it replaced, any --work compares
    files = {str(f.relative_to(data)): sha1(f.read_bytes().replace(str(tmp).encode(), b"<work>"))
             for f in sorted(data.rglob("*")) if f.is_file()}
    out = {"dataset": files, "losses": {}, "weights": {}}
    for kind in ("pvnet", "innov"):
        rdir = runs / kind / "obj_000001"
        out["losses"][kind] = [{k: v for k, v in json.loads(line).items() if k not in VOLATILE}
                               for line in (rdir / "metrics.jsonl").read_text().splitlines()]
        model = load_checkpoint(rdir / "checkpoint.pt")["model"]
        out["weights"][kind] = {k: sha1(v.numpy().tobytes()) for k, v in model.items()}
    res = json.loads((Path(rep["report"]).parent / "results.json").read_text())

    def strip(o):
        if isinstance(o, dict):
            return {k: strip(v) for k, v in o.items() if k not in VOLATILE}
        return [strip(v) for v in o] if isinstance(o, list) else o
    out["evaluation"] = strip(res["per_image"])
    return out


def compare(a: dict, b: dict) -> list[str]:
    """Keys whose values differ between two manifests (section/key)."""
    diff = []
    for sec in sorted(set(a) | set(b)):
        x, y = a.get(sec), b.get(sec)
        if isinstance(x, dict) and isinstance(y, dict):
            diff += [f"{sec}/{k}" for k in sorted(set(x) | set(y)) if x.get(k) != y.get(k)]
        elif x != y:
            diff.append(sec)
    return diff


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, help="manifest JSON to write")
    ap.add_argument("--compare", default=None, help="a manifest to compare with")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "innovcnn_identity"),
                    help="working folder, emptied first and removed after")
    args = ap.parse_args()
    setup_logging(-1)
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    m = manifest(work)
    shutil.rmtree(work, ignore_errors=True)
    Path(args.out).write_text(json.dumps(m, indent=1, sort_keys=True))
    print(f"{len(m['dataset'])} dataset files, {sum(len(v) for v in m['losses'].values())} metrics lines, "
          f"{sum(len(v) for v in m['weights'].values())} weight tensors -> {args.out}")
    if args.compare:
        diff = compare(json.loads(Path(args.compare).read_text()), m)
        print("identical" if not diff else f"{len(diff)} differ: " + ", ".join(diff[:20]))
        sys.exit(1 if diff else 0)


if __name__ == "__main__":
    main()
