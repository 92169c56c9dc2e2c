"""Dataset generation: the driver that plans the shards (:mod:`datagen.run.shards`), owns the folder
(:mod:`datagen.bop.runlock`), writes the dataset-level files (:mod:`datagen.run.dataset_files`), runs the shards on
joblib or dask workers, finalises the scenes and checks the disk.

Work is split into shards (``shard_size`` consecutive images of one BOP scene of ``scene_size`` images).
A shard writes its image files into the scene's temporary folder ``<split>/.<scene>.tmp/`` and, once all are
written, an atomic marker ``.done_<first>.json`` holding its JSON entries. When every shard of a scene is
done the parent writes the scene JSON files and renames the folder to ``<split>/<scene>``. So a finished scene
is never rewritten, ``--resume`` skips finished scenes and shards, and a killed run leaves nothing a later
run trusts (a shard without its marker is redone; stray ``*.tmp`` files and markers are swept).

A run owns the folder through ``.datagen_run.json`` (run id, pid, host). Workers check it before every image
and before a marker: a worker orphaned by a killed parent (loky workers go on with their queue) stops as
soon as a later run takes the folder over, so it cannot write into a scene the new run finalises. A run
refuses a folder whose owner is alive on this host.

Splits, their seeds and scene numbering are the split registry's (:mod:`datagen.config.splits`): image ``i`` of
object ``o`` in split ``s`` draws all its randomness from ``numpy.random.default_rng([seed, o, SPLITS[s].code,
i])`` (``o = 0`` for multi-object splits), so the output is the same for any number of workers, any backend and
any interruption. Every split has its own code, so no two splits share an image seed: ``val`` is made exactly
like ``test`` (several objects rendered together over held-out backgrounds) from other seeds.

Phases (:data:`datagen.config.splits.PHASES`): the rendered splits (rendered, test, val) first; the fused split cuts
out of the finished rendered split, so it runs second. With ``objects`` a subset, the fused split is skipped
(with a warning) while the rendered split of some pipeline object is unfinished; a later run with ``--resume``
makes it.

Resume: the config (less its output-neutral keys, :data:`datagen.config.pipeline.OUTPUT_NEUTRAL_KEYS`) and the content
digests of the inputs (datagen.run.inputs: meshes, materials, textures, the background photo list) must equal those
in ``dataset.yaml``, else the run is refused naming what differs. Every finished scene is checked
(datagen.bop.integrity: each image's files exist, are not empty and end as their format ends); a scene with damaged
images is reopened: the markers of its intact shards are rebuilt from its JSON files, it goes back to its
temporary name, and the shards holding the damaged images are made again (the same bytes: an image depends on
its seed alone).

Overwrite: only a folder holding a ``dataset.yaml`` written by datagen is cleared, and only of the files a
datagen dataset has, by name at every depth (:mod:`datagen.bop.layout`: the dataset files, ``models/obj_*.ply``,
the scenes' images, masks, depth and JSON files, their temporary names, ``inspect.png``); anything else is
kept, with the folders holding it, and named in a warning; a symbolic link at one of datagen's names is
removed, never followed. A scene folder left holding only the user's files is made again around them. A
non-empty folder without it is refused. ``--overwrite`` with ``--resume`` is an error.

Links: no write follows a symbolic link. A file of the dataset that is a link (or a hard link) is replaced by
a new regular file when the run writes it (the file it pointed to is left as it was); a folder a run writes
into (``models/``, a split, a scene, its image folders) that is a link is refused, naming it, before anything
is written: writing into it would write outside the dataset, and replacing it would drop what it holds from
the dataset.

Disk: after every shard the space still needed is estimated from the bytes written so far (+5 %) and checked
against the free space; a full disk (ENOSPC, or an image OpenCV failed to write) stops the run with a
GenerationError; finished scenes and shards are kept for ``--resume``.

Worker threads: each worker sets ``LP_NUM_THREADS`` (Mesa llvmpipe's rasteriser threads) before its GL
context starts: the parent's ``LP_NUM_THREADS`` if set, else ``cpu_count // workers``; on a remote dask
scheduler the workers' own environment is kept.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..bop.runlock import RUN_FILE, GenerationError, claim_run, io_error, refuse_if_in_use, release_run
from ..config.pipeline import ConfigError, PipelineConfig, distractor_folder, distractor_source_key, resolve_path
from ..config.splits import FUSE, PHASES, RENDER, SPLITS, makes_physics_scenes
from ..config.validation import check_plan_size
from ..render.context import get_context
from ..scene.distractors import folder_mesh_files
from .dataset_files import prepare_output, refuse_linked_folders, write_dataset_files
from .inputs import input_digests
from .shards import (
    DISK_FULL,
    DISK_MARGIN,
    Shard,
    ShardResult,
    disk_full_error,
    done_marker,
    final_dir,
    finalize_scene,
    human_bytes,
    pending_shards,
    plan_shards,
    reopen_damaged_scenes,
    run_shard,
    scene_key,
    sweep_markers,
    tmp_scene_dir,
)

log = logging.getLogger(__name__)

__all__ = ["generate"]


def _check_disk(root: Path, bytes_per_image: float, images_left: int) -> None:
    """GenerationError when the images still to write (at ``bytes_per_image``, plus 5 %) exceed the free
    space of ``root``'s file system."""
    need = bytes_per_image * images_left * DISK_MARGIN
    free = shutil.disk_usage(root).free
    if need > free:
        raise GenerationError(f"{root}: not enough disk space: about {human_bytes(need)} still needed for "
                              f"{images_left} images ({human_bytes(bytes_per_image)} each, from the shards written), "
                              f"{human_bytes(free)} free; finished scenes are kept: free space and use --resume")


def _lp_threads(cfg: PipelineConfig, n_jobs: int) -> int:
    env = os.environ.get("LP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    if cfg.generate.backend == "dask" and cfg.generate.scheduler:
        return 0
    return max(1, (os.cpu_count() or 1) // n_jobs)


def _parallel(cfg: PipelineConfig, n_jobs: int, dask_timeout_s: float | None):
    import joblib
    if cfg.generate.backend == "dask":
        from .cluster import dask_client
        client = dask_client(cfg.generate.scheduler, n_workers=n_jobs, timeout_s=dask_timeout_s)
        return client, joblib.parallel_config(backend="dask")
    return None, joblib.parallel_config(backend="loky", n_jobs=n_jobs)


def _close_client(client, own_cluster: bool) -> None:
    cluster = getattr(client, "cluster", None) if own_cluster else None
    client.close()
    if cluster is not None:
        cluster.close()


@dataclass
class _Progress:
    """Parent-side bookkeeping of a run: images and bytes written, per split and per worker process."""
    written: int = 0
    nbytes: int = 0
    counts: dict = field(default_factory=dict)
    workers: dict = field(default_factory=dict)     # pid -> {"shards", "lp_num_threads", "renderers": set}

    def add(self, r: ShardResult) -> None:
        self.written += r.shard.count
        self.nbytes += r.nbytes
        self.counts[r.shard.split] = self.counts.get(r.shard.split, 0) + r.shard.count
        w = self.workers.setdefault(r.pid, {"shards": 0, "lp_num_threads": r.lp_num_threads, "renderers": set()})
        w["shards"] += 1
        if r.renderer_id is not None:
            w["renderers"].add(r.renderer_id)

    def worker_summary(self) -> list:
        return [{"pid": pid, "shards": w["shards"], "lp_num_threads": w["lp_num_threads"],
                 "renderers": len(w["renderers"])} for pid, w in sorted(self.workers.items())]


_LARGE_PLAN = 50_000       # shards: a plan this large takes a second or more to check, so it is announced


class _Job:
    """One generate() call on a claimed folder: the shard plan, what is left, scene finalisation."""

    def __init__(self, cfg: PipelineConfig, root: Path, objects: list[int] | None, run_id: str,
                 inputs: dict | None = None):
        self.cfg, self.root, self.objects, self.run_id, self.inputs = cfg, root, objects, run_id, inputs
        self.shards = plan_shards(cfg, objects)
        if len(self.shards) > _LARGE_PLAN:
            log.info("%s: %d shards planned; checking which are done", root, len(self.shards))
        self.by_scene: dict[tuple[str, int], list[Shard]] = {}
        for sh in self.shards:
            self.by_scene.setdefault(scene_key(sh), []).append(sh)
        self.repaired = reopen_damaged_scenes(root, self.by_scene,
                                              frozenset(n for n, s in SPLITS.items() if s.is_physics(cfg)))
        self.todo = pending_shards(root, self.shards)
        self.total = sum(sh.count for sh in self.shards)
        self.pending = sum(sh.count for sh in self.todo)
        self.skipped: dict[str, str] = {}
        self._done: set = set()

    def maybe_finalize(self, key: tuple[str, int]) -> None:
        if key in self._done:
            return
        final = final_dir(self.root, key)
        if final.is_dir():
            sweep_markers(final)            # a kill between the rename and the marker clean-up
            self._done.add(key)
            return
        tmp = tmp_scene_dir(self.root, *key)
        if all(done_marker(tmp, s.first).is_file() for s in self.by_scene[key]):
            finalize_scene(self.root, key[0], key[1], self.by_scene[key])
            self._done.add(key)

    def defer_fusion_if_waiting(self) -> None:
        """With ``objects`` a subset, fusion (cutting out of this dataset's rendered split) waits for the
        rendered split of every object."""
        cfg = self.cfg
        fusing = sorted({sh.split for sh in self.todo if SPLITS[sh.split].phase == FUSE})
        if not (self.objects and cfg.train_fuse.reads_dataset and fusing):
            return
        source = SPLITS[cfg.train_fuse.source]
        others = [o for o in _unfinished_objects(self.root, cfg, source.name) if o not in self.objects]
        if others:
            for split in fusing:
                self.skipped[split] = (f"the {source.short} split of object(s) {others} is not finished; run "
                                       f"again with --resume once it is")
                log.warning("%s skipped: %s", split, self.skipped[split])
            self.todo = [sh for sh in self.todo if sh.split not in fusing]

    def execute(self, par_ctx, progress: bool) -> dict:
        import joblib
        from tqdm import tqdm

        cfg, root = self.cfg, self.root
        write_dataset_files(cfg, root, self.inputs)
        if any(SPLITS[sh.split].is_physics(cfg) for sh in self.todo):   # VHACD once, before the workers
            from ..render.physics_scenes import prepare_collision
            prepare_collision(get_context(cfg), root)
        for key in self.by_scene:            # scenes whose shards all finished before an interruption
            self.maybe_finalize(key)
        self.defer_fusion_if_waiting()
        left = sum(sh.count for sh in self.todo)
        n_jobs = max(1, cfg.generate.workers)
        threads = _lp_threads(cfg, n_jobs)
        t0 = time.perf_counter()
        prog = _Progress()
        phase_s: dict[str, float] = {}
        bar = tqdm(total=left, unit="img", disable=not progress or not left, desc="generate", smoothing=0.1)
        # fusion cuts out of the finished rendered split, so it runs as a second phase
        phases = {phase: [sh for sh in self.todo if SPLITS[sh.split].phase == phase] for phase in PHASES}
        try:
            with par_ctx, warnings.catch_warnings():
                # a shard that fails stops the run with its own one-line error: joblib's note that it cancelled
                # the other shards in flight says nothing more
                warnings.filterwarnings("ignore", message=r".*tasks which were still being processed by the "
                                        r"workers have been cancelled", category=UserWarning)
                for name, phase in phases.items():
                    if not phase:
                        continue
                    tp = time.perf_counter()
                    jobs = (joblib.delayed(run_shard)(cfg, str(root), sh, threads, self.run_id, i % n_jobs)
                            for i, sh in enumerate(phase))
                    runner = joblib.Parallel(n_jobs=n_jobs if cfg.generate.backend == "loky" else None,
                                             return_as="generator_unordered")
                    for res in runner(jobs):
                        prog.add(res)
                        bar.update(res.shard.count)
                        self.maybe_finalize(scene_key(res.shard))
                        _check_disk(root, prog.nbytes / max(prog.written, 1), left - prog.written)
                    phase_s[name] = round(time.perf_counter() - tp, 2)
        finally:
            bar.close()
        secs = time.perf_counter() - t0
        rate = round(prog.written / secs, 2) if secs > 0 and prog.written else 0.0
        summary = {"images": prog.counts, "written": prog.written, "already_done": self.total - self.pending,
                   "seconds": round(secs, 2), "images_per_s": rate, "out": str(root), "phase_seconds": phase_s,
                   "skipped": self.skipped, "workers": prog.worker_summary(),
                   "repaired": {k: len(v) for k, v in self.repaired.items()}}
        log.info("generated %d images (%s) in %.1f s, %.1f images/s; %d already done%s", prog.written,
                 ", ".join(f"{k}: {v}" for k, v in prog.counts.items()) or "none", secs, rate,
                 summary["already_done"], "".join(f"; {k} skipped" for k in self.skipped))
        return summary


def _unfinished_objects(root: Path, cfg: PipelineConfig, split: str) -> list[int]:
    """The objects whose images of the per-object split ``split`` are not all in finished scenes."""
    shards = [sh for sh in plan_shards(cfg) if sh.split == split]
    return sorted({sh.obj_id for sh in shards if not final_dir(root, scene_key(sh)).is_dir()})


def _preflight(cfg: PipelineConfig, ctx) -> None:
    """Settings that cannot work, caught in the parent before anything is written: a shard plan too large to
    hold (:func:`datagen.config.validation.check_plan_size`, for a config built in code: planning it would fill the
    memory first), a missing fusion source, and a pose sampler that finds no acceptable pose (e.g. a mesh 1000
    times too large for its ``units``), a physics split's distractor folder and bin (which need the meshes:
    :func:`datagen.render.physics_scenes.check_physics_inputs`) and the fused images' distractor folder
    (``train_fuse.mesh_distractors.source``). The other settings were checked at load
    (:mod:`datagen.config.validation`)."""
    from ..render.physics_scenes import check_physics_inputs
    from ..scene.poses import PoseSamplingError
    check_plan_size(cfg)
    if makes_physics_scenes(cfg):
        check_physics_inputs(cfg, ctx.meshes)
    if cfg.train_fuse.count and not cfg.train_fuse.reads_dataset \
            and not resolve_path(cfg, cfg.train_fuse.source).is_dir():
        raise ConfigError(f"'train_fuse.source': {resolve_path(cfg, cfg.train_fuse.source)}: BOP split "
                          f"folder not found")
    folder = distractor_folder(cfg, "train_fuse")
    if cfg.train_fuse.pastes_mesh_distractors and folder is not None:
        folder_mesh_files(folder, distractor_source_key("train_fuse"))
    if not any(s.count(cfg) for s in SPLITS.values() if s.phase == RENDER):     # no split samples poses
        return
    for i, o in enumerate(cfg.objects):
        try:
            ctx.samplers[o.id].sample(np.random.default_rng([int(cfg.seed), int(o.id), 0xF11]))
        except PoseSamplingError as exc:
            m = ctx.meshes[o.id]
            hint = ""
            if not 1.0 <= m.diameter <= max(cfg.poses.distance_mm):
                hint = (f"; the object is {m.diameter:.4g} mm across read with units '{m.units_in_file}': check "
                        f"'objects[{i}].units'")
            raise PoseSamplingError(f"objects[{i}] (id {o.id}, {m.path}): {exc}{hint}") from None


def generate(cfg: PipelineConfig, out: str | Path | None = None, objects: list[int] | None = None,
             resume: bool = False, overwrite: bool = False, progress: bool = True,
             dask_timeout_s: float | None = None) -> dict:
    """Generate the dataset of ``cfg`` into ``out`` (default ``cfg.output``).

    ``objects``: ids whose rendered split is made (default all). ``resume``: continue the dataset in ``out``
    (same config and inputs; damaged images of finished scenes are made again). ``overwrite``: replace the
    dataset in ``out`` (only a folder with a datagen ``dataset.yaml``). ``dask_timeout_s``: how long a dask
    scheduler may take to answer (default: env DATAGEN_DASK_TIMEOUT_S, else 20 s).

    Returns a summary: {"images": {split: n written}, "written": n, "already_done": n, "seconds": s,
    "images_per_s": r, "out": path, "phase_seconds": {...}, "skipped": {split: reason}, "workers":
    [{"pid", "shards", "lp_num_threads", "renderers"}, ...], "repaired": {"split/scene": n damaged files}}."""
    root = Path(out or cfg.output)
    if resume and overwrite:
        raise GenerationError("--resume and --overwrite exclude each other: --resume continues the dataset in "
                              "the folder, --overwrite replaces it")
    known = {o.id for o in cfg.objects}
    if objects:
        bad = [o for o in objects if o not in known]
        if bad:
            raise ConfigError(f"--objects: unknown object id(s) {bad}; the pipeline has {sorted(known)}")
        objects = sorted(set(objects))
    cfg = dataclasses.replace(cfg, output=str(root))   # workers find the dataset root through cfg.output
    ctx = get_context(cfg)         # meshes, samplers, backgrounds: bad input fails before anything is written
    _preflight(cfg, ctx)
    inputs = input_digests(cfg)
    created = not root.exists()
    try:
        if root.is_dir():
            refuse_if_in_use(root)
        prepare_output(cfg, root, resume, overwrite, inputs)
        refuse_linked_folders(root)          # never write through a link: refused before anything is written
        run_id = claim_run(root)
    except OSError as exc:
        if created:                          # the folder this call made: leave nothing behind
            with contextlib.suppress(OSError):
                (root / (RUN_FILE + ".tmp")).unlink(missing_ok=True)
                root.rmdir()
        if exc.errno in DISK_FULL:
            raise disk_full_error(Path(exc.filename) if exc.filename else root, exc) from None
        raise io_error(exc) from None
    client = None
    try:
        job = _Job(cfg, root, objects, run_id, inputs)
        # connect (or start the LocalCluster) before writing anything: an unreachable scheduler fails at once
        client, par_ctx = (_parallel(cfg, max(1, cfg.generate.workers), dask_timeout_s) if job.todo
                           else (None, contextlib.nullcontext()))
        return job.execute(par_ctx, progress)
    except OSError as exc:
        if exc.errno in DISK_FULL:
            raise disk_full_error(Path(exc.filename) if exc.filename else root, exc) from None
        raise io_error(exc) from None
    finally:
        if client is not None:
            _close_client(client, own_cluster=cfg.generate.scheduler is None)
        with contextlib.suppress(OSError):
            release_run(root, run_id)
