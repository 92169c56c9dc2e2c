"""Resident memory of one generation worker over a long run, for EGL and for OSMesa.

    python bench/memory.py [--frames 5000] [--warmup 300] [--platforms egl osmesa] [--pipeline pipelines/demo.yaml]
                           [--recreate-every N]

Each platform runs in its own subprocess (one GL platform per process) and makes ``--frames`` images of the
rendered split exactly as a generation worker does: the process context and its one renderer, a sampled
pose, random lighting and material, a random background, then ``write_frame`` (JPEG, depth and mask PNGs)
into a scratch scene (image ids cycle over 50, so the disk use stays small). Resident memory is VmRSS from
/proc/self/status, read after every image.

Prints per platform: RSS after the first image, after the warm-up, at the end, the largest after the
warm-up, growth (end - warm-up and max - warm-up) and images/s after the warm-up; the target is growth
< 50 MB. ``--recreate-every`` overrides the renderer's GL recreation interval (default: the backend's).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_MB = 50.0


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def child(args) -> None:
    import numpy as np

    from datagen.bop.writer import make_scene_dirs, write_frame
    from datagen.config.pipeline import load_pipeline
    from datagen.render import scenes
    from datagen.render.context import get_context
    from datagen.render.gl import RENDERERS
    from datagen.run.shards import image_rng

    cfg = load_pipeline(args.pipeline)
    cfg.render.platform = args.child
    ctx = get_context(cfg)
    rend = ctx.renderer
    if args.recreate_every is not None:     # set on the renderer: the config's 0 means "backend default"
        rend.recreate_every = args.recreate_every
    oids = sorted(ctx.meshes)
    rss = np.zeros(args.frames)
    with tempfile.TemporaryDirectory(prefix="bench_mem_") as tmp:
        scene = Path(tmp) / "000000"
        make_scene_dirs(scene)
        t_warm = t0 = time.perf_counter()
        for i in range(args.frames):
            oid = oids[i % len(oids)]
            frame = scenes.rendered_frame(ctx, image_rng(cfg.seed, oid, "train_render", i), oid)
            write_frame(scene, i % 50, frame, cfg.generate.jpeg_quality)
            rss[i] = rss_mb()
            if i + 1 == args.warmup:
                t_warm = time.perf_counter()
        t1 = time.perf_counter()
    w = min(args.warmup, args.frames) - 1
    out = {"platform": args.child, "frames": args.frames, "warmup": args.warmup,
           "recreate_every": rend.recreate_every, "size": [cfg.camera.width, cfg.camera.height],
           "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
           "rss_first_mb": round(rss[0], 1), "rss_warm_mb": round(rss[w], 1), "rss_end_mb": round(rss[-1], 1),
           "rss_max_after_warm_mb": round(rss[w:].max(), 1),
           "growth_end_mb": round(rss[-1] - rss[w], 1), "growth_max_mb": round(rss[w:].max() - rss[w], 1),
           "images_per_s": round((args.frames - w - 1) / max(t1 - t_warm, 1e-9), 2),
           "images_per_s_all": round(args.frames / (t1 - t0), 2),
           "rss_every_500_mb": [round(v, 1) for v in rss[::500]],
           "gl": RENDERERS[rend.platform].name}
    print(json.dumps(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--platforms", nargs="+", default=["egl", "osmesa"])
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "demo.yaml"))
    ap.add_argument("--recreate-every", type=int, default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.frames <= args.warmup:
        ap.error("--frames must exceed --warmup")
    if args.child:
        child(args)
        return 0
    results, ok = [], True
    for platform in args.platforms:
        env = dict(os.environ, DATAGEN_GL_PLATFORM=platform)
        env.pop("PYOPENGL_PLATFORM", None)
        cmd = [sys.executable, __file__, "--child", platform, "--frames", str(args.frames), "--warmup",
               str(args.warmup), "--pipeline", args.pipeline]
        if args.recreate_every is not None:
            cmd += ["--recreate-every", str(args.recreate_every)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"
            print(f"{platform}: failed: {last}")
            ok = False
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        passed = r["growth_end_mb"] < TARGET_MB and r["growth_max_mb"] < TARGET_MB
        ok &= passed
        print(f"{platform}: {r['frames']} images {r['size'][0]}x{r['size'][1]}, recreate_every "
              f"{r['recreate_every']}, LP_NUM_THREADS {r['lp_num_threads']}")
        print(f"  RSS first image {r['rss_first_mb']:.1f} MB, after {r['warmup']} (warm-up) "
              f"{r['rss_warm_mb']:.1f} MB, end {r['rss_end_mb']:.1f} MB, max after warm-up "
              f"{r['rss_max_after_warm_mb']:.1f} MB")
        print(f"  growth after warm-up: end {r['growth_end_mb']:+.1f} MB, max {r['growth_max_mb']:+.1f} MB "
              f"(target < {TARGET_MB:.0f} MB: {'ok' if passed else 'FAIL'}); {r['images_per_s']:.1f} images/s "
              f"after warm-up ({r['images_per_s_all']:.1f} overall)")
        print(f"  RSS every 500 images: {r['rss_every_500_mb']}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
