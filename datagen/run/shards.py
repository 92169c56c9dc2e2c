"""Shards: the units of generation work, their seeds, and what a worker does with one.

Work is split into shards (``shard_size`` consecutive images of one BOP scene of ``scene_size`` images; a
physics scene is one shard of ``train_physics.views`` images: :meth:`datagen.config.splits.Split.scene_size`).
A shard writes its image files into the scene's temporary folder ``<split>/.<scene>.tmp/`` and, once all are
written, an atomic marker ``.done_<first>.json`` holding its JSON entries (a physics scene writes its record
``scene_physics.json`` just before). When every shard of a scene is
done the parent writes the scene JSON files and renames the folder to ``<split>/<scene>`` (see
:mod:`datagen.run.generate` for resume, repair and the phases).

Seeds and scene numbering are the split registry's (:mod:`datagen.config.splits`): image ``i`` of object ``o`` in
split ``s`` draws all its randomness from ``numpy.random.default_rng([seed, o, SPLITS[s].code, i])`` (``o = 0``
for multi-object splits); a per-object split puts object ``o``'s image ``i`` in scene ``o * 1000 + i //
scene_size``, a multi-object split in scene ``i // scene_size``.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bop import format as bop
from ..bop.integrity import check_scene
from ..bop.layout import SCENE, has_datagen_files, remove_datagen_entries, remove_temporary_files
from ..bop.runlock import GenerationError, check_owner
from ..bop.writer import make_scene_dirs, read_scene_json, write_frame, write_scene_json
from ..config.pipeline import PipelineConfig
from ..config.splits import SPLITS
from ..render.context import get_context

__all__ = ["image_rng", "Shard", "ShardResult", "plan_shards", "run_shard", "finalize_scene", "tmp_scene_dir",
           "pending_shards", "reopen_damaged_scenes"]

log = logging.getLogger(__name__)

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
DISK_MARGIN = 1.05                  # the estimate of the space still needed, times this


def image_rng(seed: int, obj_id: int, split: str, index: int) -> np.random.Generator:
    """The generator of one image; depends on (seed, object, split, index) alone."""
    return np.random.default_rng([int(seed), int(obj_id), SPLITS[split].code, int(index)])


def human_bytes(nbytes: float) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(nbytes) >= size:
            return f"{nbytes / size:.2f} {unit}"
    return f"{nbytes:.0f} B"


@dataclass(frozen=True)
class Shard:
    split: str
    obj_id: int          # 0 for multi-object splits
    scene_id: int
    first: int           # first local image index (seeding index) of the shard
    count: int
    scene_first: int     # local index of the scene's first image

    @property
    def im_ids(self) -> range:
        return range(self.first - self.scene_first, self.first - self.scene_first + self.count)


@dataclass
class ShardResult:
    """What a worker reports for one shard: bytes of image files written, seconds, and the worker process
    (pid, its LP_NUM_THREADS, the id of its renderer or None when the shard rendered nothing)."""
    shard: Shard
    nbytes: int
    seconds: float
    pid: int
    lp_num_threads: str | None
    renderer_id: int | None


def plan_shards(cfg: PipelineConfig, objects: list[int] | None = None) -> list[Shard]:
    """Every shard of the configured splits, in a fixed order (the registry's; ``objects`` restricts the
    per-object splits)."""
    oids = objects or [o.id for o in cfg.objects]
    shards = []

    def add(split, oid, n, scene_base, scene_size, shard_size):
        for s0 in range(0, n, scene_size):
            scene_id = scene_base + s0 // scene_size
            for f in range(s0, min(s0 + scene_size, n), shard_size):
                shards.append(Shard(split, oid, scene_id, f, min(shard_size, n - f, s0 + scene_size - f), s0))

    for split in SPLITS.values():
        for oid in (oids if split.per_object else [0]):
            add(split.name, oid, split.count(cfg), split.first_scene(oid), split.scene_size(cfg),
                split.shard_size(cfg))
    return shards


_OWNER_CHECK_S = 0.25     # a shard re-reads the run file at most this often (and before its done marker)


def done_marker_name(first: int) -> str:
    """The file name of the done marker of the shard whose first image is ``first``."""
    return f".done_{first:06d}.json"


def done_marker(tmp_scene: Path, first: int) -> Path:
    return tmp_scene / done_marker_name(first)


def tmp_scene_dir(root: Path, split: str, scene_id: int) -> Path:
    return Path(root) / split / f".{scene_id:06d}.tmp"


def _frame_files(scene: Path, im_id: int, frame) -> list[Path]:
    files = [bop.rgb_path(scene, im_id)]
    if frame.depth is not None:
        files.append(bop.depth_path(scene, im_id))
    for j in range(len(frame.instances)):
        files += [bop.mask_path(scene, im_id, j), bop.mask_visib_path(scene, im_id, j)]
    return files


def disk_full_error(where: Path, exc: BaseException | None = None) -> GenerationError:
    try:
        free = f"; {human_bytes(shutil.disk_usage(where if where.exists() else where.parent).free)} free"
    except OSError:
        free = ""
    what = f" ({exc.strerror})" if isinstance(exc, OSError) and exc.strerror else ""
    return GenerationError(f"disk full while writing {where}{what}{free}: finished scenes are kept; free "
                           f"space and run again with --resume")


def run_shard(cfg: PipelineConfig, root: str | Path, shard: Shard, threads: int = 0,
              run_id: str | None = None, slot: int | None = None) -> ShardResult:
    """Generate and write one shard (in a worker process).

    ``threads`` > 0 sets LP_NUM_THREADS before this process's GL context starts. ``run_id``: the run that
    owns ``root``; the shard stops (GenerationError) once the folder belongs to another run. ``slot``: the
    worker's place among the workers, for a process whose GL context has not started yet: on a machine with
    several NVIDIA GPUs it renders on GPU ``slot mod n`` (:mod:`datagen.render.egl_devices`)."""
    if threads:
        os.environ["LP_NUM_THREADS"] = str(threads)
    if slot is not None:
        os.environ.setdefault("DATAGEN_RENDER_SLOT", str(slot))
    t0 = time.perf_counter()
    root = Path(root)
    ctx = get_context(cfg)        # shared by configs differing in their output only: the root is passed on
    split = SPLITS[shard.split]
    tmp = tmp_scene_dir(root, shard.split, shard.scene_id)
    entries = {}
    nbytes = 0
    record = None
    try:
        check_owner(root, run_id)
        checked = time.monotonic()
        make_scene_dirs(tmp, depth=split.depth)
        for k, im_id in enumerate(shard.im_ids):
            index = shard.first + k
            frame = split.frame(ctx, image_rng(cfg.seed, shard.obj_id, shard.split, index), shard.obj_id, root,
                                index)
            if time.monotonic() - checked > _OWNER_CHECK_S:
                check_owner(root, run_id)
                checked = time.monotonic()
            entries[im_id] = write_frame(tmp, im_id, frame, cfg.generate.jpeg_quality)
            record = frame.scene_record if frame.scene_record is not None else record
            for p in _frame_files(tmp, im_id, frame):
                try:
                    nbytes += p.stat().st_size
                except FileNotFoundError:
                    raise disk_full_error(p) from None
        check_owner(root, run_id)
        if record is not None:           # a physics scene's record (a scene is one shard), before its marker
            bop.write_json_atomic(tmp / bop.SCENE_RECORD, record)
        bop.write_json_atomic(done_marker(tmp, shard.first), entries)
    except OSError as exc:
        if exc.errno in DISK_FULL:
            raise disk_full_error(Path(exc.filename) if exc.filename else tmp, exc) from None
        raise
    return ShardResult(shard, nbytes, time.perf_counter() - t0, os.getpid(), os.environ.get("LP_NUM_THREADS"),
                       ctx.renderer_id)


def finalize_scene(root: Path, split: str, scene_id: int, shards: list[Shard]) -> Path:
    """Merge the shard markers of a scene into its JSON files and rename it into place."""
    tmp = tmp_scene_dir(root, split, scene_id)
    entries = {}
    for sh in shards:
        entries.update(bop.load_json(done_marker(tmp, sh.first), keys_to_int=True))
    remove_temporary_files(tmp, SCENE)         # atomic writes cut short by a kill (the user's files stay)
    try:
        write_scene_json(tmp, dict(sorted(entries.items())))
    except OSError as exc:
        if exc.errno in DISK_FULL:
            raise disk_full_error(tmp, exc) from None
        raise
    final = bop.scene_dir(root, split, scene_id)
    os.replace(tmp, final)
    sweep_markers(final)
    return final


def sweep_markers(scene: Path) -> None:
    for p in scene.glob(".done_*.json"):
        p.unlink()


def scene_key(sh: Shard) -> tuple[str, int]:
    return sh.split, sh.scene_id


def final_dir(root: Path, key: tuple[str, int]) -> Path:
    return bop.scene_dir(root, key[0], key[1])


def reopen_damaged_scenes(root: Path, by_scene: dict, records: frozenset = frozenset()) -> dict[str, list[str]]:
    """Check every finished scene of ``by_scene`` ({(split, scene_id): [Shard, ...]}) with
    :func:`datagen.bop.integrity.check_scene` (``records``: the splits whose scenes are physics scenes, with
    a ``scene_physics.json``); a scene with damaged or missing files goes back to its temporary
    name with the done markers of its intact shards (rebuilt from its JSON files), so that the shards holding
    the damaged images are made again and the scene is finalised anew. Returns {"split/scene": [problem, ...]}
    of the scenes reopened.

    Kill-safe: the markers are written inside the finished scene before it is renamed; a kill before the
    rename leaves a finished scene that is still damaged (found again next time), one after it a temporary
    scene with markers for its intact shards only."""
    reopened = {}
    for key, shards in by_scene.items():
        final = final_dir(root, key)
        if not final.is_dir():
            continue
        if not has_datagen_files(final, SCENE):
            _reopen_user_folder(root, key)
            continue
        chk = check_scene(final, depth=SPLITS[key[0]].depth, root=Path(root), record=key[0] in records)
        if chk.ok:
            continue
        problems = chk.problems()
        entries = {}
        if not chk.scene_problems:
            try:
                entries = read_scene_json(final)
            except bop.BopError:
                entries = {}
        redo = 0
        for sh in shards:
            ids = set(sh.im_ids)
            if ids <= set(entries) and not ids & set(chk.images):
                bop.write_json_atomic(done_marker(final, sh.first), {i: entries[i] for i in sh.im_ids})
            else:
                redo += sh.count
        tmp = tmp_scene_dir(root, *key)
        _drop_stray_tmp(tmp)                # a stray temporary copy (an orphaned worker's): the scene wins
        os.replace(final, tmp)
        log.warning("%s: %d damaged or missing file(s) (%s%s); making its %d image(s) in the affected shards "
                    "again", final, len(problems), problems[0], ", ..." if len(problems) > 1 else "", redo)
        reopened[f"{key[0]}/{key[1]:06d}"] = problems
    return reopened


def _done_markers(tmp_scene: Path) -> set[str]:
    """The names of the done markers in a temporary scene folder (empty when there is none)."""
    try:
        with os.scandir(tmp_scene) as entries:
            return {e.name for e in entries if e.name.startswith(".done_") and e.is_file()}
    except (FileNotFoundError, NotADirectoryError):
        return set()


def _drop_stray_tmp(tmp: Path) -> None:
    """Remove a stray temporary scene folder that a finished scene (or a folder of the user's) replaces; files
    in it that datagen did not write are never deleted: GenerationError naming them."""
    if not tmp.is_dir():
        return
    kept = remove_datagen_entries(tmp, SCENE)
    if kept:
        raise GenerationError(f"{tmp}: a temporary scene folder holding {len(kept)} entr"
                              f"{'y' if len(kept) == 1 else 'ies'} datagen did not write ({', '.join(kept[:3])}"
                              f"{', ...' if len(kept) > 3 else ''}); move them out of it and run again")
    tmp.rmdir()


def _reopen_user_folder(root: Path, key: tuple[str, int]) -> None:
    """A scene folder holding only files of the user's (``--overwrite`` keeps them, with their folder) goes
    to the scene's temporary name, so that the scene is made in it and its files stay where they were."""
    final, tmp = final_dir(root, key), tmp_scene_dir(root, *key)
    _drop_stray_tmp(tmp)
    os.replace(final, tmp)
    log.info("%s: holds no file of datagen's, only other files: the scene is made in it, around them", final)


def pending_shards(root: Path, shards: list[Shard]) -> list[Shard]:
    """Shards not yet done: their scene is not finished and their marker is absent. The disk is read once a
    scene (not once a shard), so a large plan is checked in seconds."""
    todo = []
    scenes: dict[tuple[str, int], set[str] | None] = {}     # None: the scene is finished
    for sh in shards:
        key = scene_key(sh)
        if key not in scenes:
            scenes[key] = None if final_dir(root, key).is_dir() else _done_markers(tmp_scene_dir(root, *key))
        markers = scenes[key]
        if markers is None or done_marker_name(sh.first) in markers:
            continue
        todo.append(sh)
    return todo
