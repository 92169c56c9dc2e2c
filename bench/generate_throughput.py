"""Generation throughput at 640x480, all files written, against a bare render + JPEG loop.

    python bench/generate_throughput.py [--pipeline pipelines/demo.yaml] [--images 1000] [--workers 2]
    python bench/generate_throughput.py --full      # the default per-object job: 10,000 rendered + 10,000 fused
    python bench/generate_throughput.py --split train_physics [--views 25]   # physics scenes against rendered

Prints rendered images/s of `datagen generate` (the library call behind it; runs after a first equal run,
so worker start-up is not counted, as in a long job; the first run's rate is printed too), the rate of a bare
loop in the same run (render + JPEG encode only, same mesh, same worker count, through the same loky
workers), their ratio, and fused images/s. Generate and bare loop run --repeat times, interleaved; the best of
each is compared (the machine's other load only slows a run down). --full also prints a table for 1 and 2
workers on a smaller job.

``--split train_physics``: the physics split (every object of the pipeline in each scene, ``--views`` images a
scene, the pipeline's ``train_physics`` settings otherwise) against the rendered split in the same run,
interleaved, --images each, all files written; and the share of the workers' time spent making the scenes
(the sum of ``wall_s`` of the scenes' ``scene_physics.json``: drawing, simulating and checking, retries
included) and the attempts a scene took. The convex decompositions are made once, before the timing, and
shared by the runs (``DATAGEN_COLLISION_CACHE``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.config.pipeline import load_pipeline  # noqa: E402
from datagen.run.generate import generate  # noqa: E402


def bare_chunk(cfg, obj_id: int, n: int, seed: int, threads: int) -> int:
    """Render + JPEG encode ``n`` frames of one object at sampled poses (no background, no files)."""
    os.environ["LP_NUM_THREADS"] = str(threads)
    import cv2
    import numpy as np

    from datagen.render.context import get_context
    from datagen.render.lighting import sample_lighting
    ctx = get_context(cfg)
    rend = ctx.renderer
    rng = np.random.default_rng(seed)
    for _ in range(n):
        R, t = ctx.samplers[obj_id].sample(rng)
        out = rend.render([(obj_id, R, t)], ctx.K, lighting=sample_lighting(rng, cfg.render.lighting, t))
        cv2.imencode(".jpg", out.color, [cv2.IMWRITE_JPEG_QUALITY, cfg.generate.jpeg_quality])
    return n


def bare_loop(cfg, obj_id: int, n: int, workers: int) -> float:
    import joblib
    threads = max(1, (os.cpu_count() or 1) // workers)
    per = [n // workers + (i < n % workers) for i in range(workers)]
    with joblib.parallel_config(backend="loky", n_jobs=workers):
        joblib.Parallel()(joblib.delayed(bare_chunk)(cfg, obj_id, 8, 99 + i, threads) for i in range(workers))  # warm
        t0 = time.perf_counter()
        joblib.Parallel()(joblib.delayed(bare_chunk)(cfg, obj_id, k, i, threads) for i, k in enumerate(per))
        return n / (time.perf_counter() - t0)


def job(cfg, rendered: int, fused: int, workers: int, obj_id: int, out: Path, physics: int = 0,
        views: int = 25) -> dict:
    c = dataclasses.replace(cfg, train_render=dataclasses.replace(cfg.train_render, count=rendered),
                            train_fuse=dataclasses.replace(cfg.train_fuse, count=fused),
                            test=dataclasses.replace(cfg.test, count=0),
                            val=dataclasses.replace(cfg.val, count=0),
                            train_physics=dataclasses.replace(cfg.train_physics, count=physics, views=views),
                            generate=dataclasses.replace(cfg.generate, workers=workers))
    if out.exists():
        shutil.rmtree(out)
    return generate(c, out=out, objects=[obj_id] if fused == 0 and not physics else None, progress=False)


def physics_records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "train_physics").glob("*/scene_physics.json"))]


def physics_bench(cfg, args, tmp: Path, obj: int) -> None:
    """The physics split against the rendered split, interleaved, the best of --repeat each."""
    import numpy as np
    os.environ.setdefault("DATAGEN_COLLISION_CACHE", str(tmp / "collision_cache"))
    n = args.images
    job(cfg, n // 4, 0, args.workers, obj, tmp / "cold_render")                 # worker start-up, contexts
    job(cfg, 0, 0, args.workers, obj, tmp / "cold_physics", physics=2 * args.views, views=args.views)
    rendered, phys, share, attempts = [], [], [], []
    for r in range(args.repeat):
        settle(tmp)
        s = job(cfg, n, 0, args.workers, obj, tmp / f"render{r}")
        rendered.append(n / s["phase_seconds"]["render"])
        settle(tmp)
        out = tmp / f"physics{r}"
        s = job(cfg, 0, 0, args.workers, obj, out, physics=n, views=args.views)
        secs = s["phase_seconds"]["render"]
        phys.append(n / secs)
        recs = physics_records(out)
        share.append(sum(rec["wall_s"] for rec in recs) / (secs * args.workers))
        attempts += [rec["attempts"] for rec in recs]
    best_r, best_p = max(rendered), max(phys)
    print(f"rendered split: {best_r:.1f} images/s, best of {args.repeat} ({', '.join(f'{v:.1f}' for v in rendered)})")
    print(f"physics split ({args.views} views a scene, {len(cfg.objects)} objects, "
          f"{cfg.train_physics.placement}): {best_p:.1f} images/s, best of {args.repeat} "
          f"({', '.join(f'{v:.1f}' for v in phys)}); all files written")
    pairs = [p / r for p, r in zip(phys, rendered)]
    print(f"ratio physics / rendered: {best_p / best_r:.2f} best against best (target >= 0.5); run by run "
          f"(interleaved, the same load): {', '.join(f'{v:.2f}' for v in pairs)}, median {np.median(pairs):.2f}")
    print(f"share of the workers' time making the scenes (physics, checks, retries): "
          f"{', '.join(f'{100 * v:.1f}%' for v in share)}; attempts a scene: mean {np.mean(attempts):.2f}, "
          f"max {max(attempts)} ({len(attempts)} scenes)")


def settle(tmp: Path) -> None:
    """Remove the sets written so far and flush the page cache, so that a measured run does not pay for the
    write-back of an earlier one."""
    for p in tmp.iterdir():
        shutil.rmtree(p, ignore_errors=True)
    os.sync()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "demo.yaml"))
    ap.add_argument("--images", type=int, default=1000, help="rendered images per measured run")
    ap.add_argument("--fused", type=int, default=600, help="fused images per measured run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3, help="measured runs of each loop (the best is used)")
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--dir", default=None, help="where the generated sets are written (default: the system's "
                                                 "temporary folder)")
    ap.add_argument("--split", default="train_render", choices=["train_render", "train_physics"],
                    help="train_physics: the physics split against the rendered split")
    ap.add_argument("--views", type=int, default=25, help="views a physics scene (--split train_physics)")
    args = ap.parse_args()
    cfg = load_pipeline(args.pipeline)
    obj = cfg.objects[0].id
    tmp = Path(tempfile.mkdtemp(prefix="bench_gen_", dir=args.dir))
    try:
        print(f"pipeline {args.pipeline}, {cfg.camera.width}x{cfg.camera.height}, object {obj}, "
              f"{args.workers} workers, {os.cpu_count()} cores")
        if args.split == "train_physics":
            physics_bench(cfg, args, tmp, obj)
            return
        # the first run starts the loky workers and builds each worker's context (meshes, keypoints, renderer
        # objects, background pool); the second, same settings into another folder, is the steady state of a
        # long job
        cold = job(cfg, args.images, 0, args.workers, obj, tmp / "cold")
        gen_rates, bare_rates = [], []
        for r in range(args.repeat):                 # interleaved, so both see the same machine load
            settle(tmp)
            s = job(cfg, args.images, 0, args.workers, obj, tmp / f"render{r}")
            gen_rates.append(args.images / s["phase_seconds"]["render"])
            settle(tmp)
            bare_rates.append(bare_loop(cfg, obj, args.images, args.workers))
        gen_rate, bare = max(gen_rates), max(bare_rates)
        print(f"datagen generate, rendered split: {gen_rate:.1f} images/s, best of {args.repeat} "
              f"({', '.join(f'{v:.1f}' for v in gen_rates)}; all files written; the first run, with worker "
              f"start-up, {args.images / cold['seconds']:.1f} images/s over {cold['seconds']:.1f} s)")
        print(f"bare loop (render + JPEG encode): {bare:.1f} images/s, best of {args.repeat} "
              f"({', '.join(f'{v:.1f}' for v in bare_rates)})")
        print(f"ratio generate / bare: {gen_rate / bare:.2f} (best against best; run by run: "
              f"{', '.join(f'{g / b:.2f}' for g, b in zip(gen_rates, bare_rates))})")
        f = job(cfg, max(40, args.fused // 4), args.fused, args.workers, obj, tmp / "fuse")
        print(f"datagen generate, fused split: {args.fused / f['phase_seconds']['fuse']:.1f} images/s "
              f"({len(cfg.objects)} objects per image, all files written)")
        if args.full:
            rows = []
            for w in (1, 2):
                r = job(cfg, 400, 400, w, obj, tmp / f"w{w}")
                rows.append((w, r["images"]["train_render"] / r["phase_seconds"]["render"],
                             r["images"]["train_fuse"] / r["phase_seconds"]["fuse"]))
            print("| workers | rendered images/s | fused images/s |\n|---|---|---|")
            for w, a, b in rows:
                print(f"| {w} | {a:.1f} | {b:.1f} |")
            t0 = time.perf_counter()
            full_cfg = dataclasses.replace(cfg, objects=[cfg.objects[0]])
            r = job(full_cfg, 10000, 10000, args.workers, obj, tmp / "full")
            print(f"full per-object job (10,000 rendered + 10,000 fused, object {obj}): "
                  f"{time.perf_counter() - t0:.0f} s wall ({r['phase_seconds']})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
