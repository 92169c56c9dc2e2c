"""Dataset generation: shards, workers, resume, and the dataset-level files.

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

Seeds: image ``i`` of object ``o`` in split ``s`` draws all its randomness from
``numpy.random.default_rng([seed, o, SPLIT_CODES[s], i])`` (``o = 0`` for multi-object splits), so the
output is the same for any number of workers, any backend and any interruption. Every split has its own
code (train_render 1, train_fuse 2, test 3, val 4), so no two splits share an image seed: ``val`` is made
exactly like ``test`` (several objects rendered together over held-out backgrounds) from other seeds.

Scene numbering: per-object splits (train_render) put object ``o``'s image ``i`` in scene
``o * 1000 + i // scene_size``; multi-object splits (train_fuse, test, val) in scene ``i // scene_size``.

Phases: the rendered, test and val splits first; the fused split cuts out of the finished rendered split, so
it runs second. With ``objects`` a subset, the fused split is skipped (with a warning) while the rendered
split of some pipeline object is unfinished; a later run with ``--resume`` makes it.

Resume: the config (less its run-only keys) and the content digests of the inputs (datagen.inputs: meshes,
materials, textures, the background photo list) must equal those in ``dataset.yaml``, else the run is refused
naming what differs. Every finished scene is checked (datagen.integrity: each image's files exist, are not
empty and end as their format ends); a scene with damaged images is reopened: the markers of its intact shards
are rebuilt from its JSON files, it goes back to its temporary name, and the shards holding the damaged
images are made again (the same bytes: an image depends on its seed alone).

Overwrite: only a folder holding a ``dataset.yaml`` written by datagen is cleared, and only of what datagen
writes (the dataset files, the split folders, ``inspect.png``); anything else is kept and named in a warning.
A non-empty folder without it is refused. ``--overwrite`` with ``--resume`` is an error.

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
import errno
import json
import logging
import os
import shutil
import socket
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from . import bop
from . import mesh as meshmod
from .config import ConfigError, DatagenError, PipelineConfig, check_fuse_config, resolve_path, to_dict
from .context import get_context, load_objects
from .inputs import input_differences, input_digests
from .integrity import NO_DEPTH_SPLITS, check_scene
from .writer import make_scene_dirs, write_frame, write_scene_json

log = logging.getLogger(__name__)

__all__ = ["Shard", "ShardResult", "plan_shards", "generate", "GenerationError", "SPLIT_CODES", "image_rng",
           "frame_makers", "prepare_output", "write_dataset_files", "run_shard", "finalize_scene",
           "pending_shards", "tmp_scene_dir", "config_differences", "RUN_FILE", "RUN_ONLY_KEYS",
           "DATASET_ENTRIES", "read_dataset_yaml", "reopen_damaged_scenes"]

SPLIT_CODES = {"train_render": 1, "train_fuse": 2, "test": 3, "val": 4}   # never renumber: they seed images
PER_OBJECT_SPLITS = ("train_render",)
# keys that do not change a byte of the dataset: how it is run, and innovcnn's sections
RUN_ONLY_KEYS = ("generate.workers", "generate.backend", "generate.scheduler", "output", "render.recreate_every",
                 "pvnet", "innov", "evaluate", "ablation")
RUN_FILE = ".datagen_run.json"
# temporary names of the dataset-level files (atomic writes cut short by a kill)
_OWN_TMP = ("dataset.yaml.tmp", "camera.json.tmp", "keypoints.json.tmp", RUN_FILE + ".tmp")
# what a datagen run (and `datagen inspect`) writes at a dataset's root: all that --overwrite deletes
DATASET_ENTRIES = ("camera.json", "keypoints.json", "models", *SPLIT_CODES, "inspect.png", "inspect.png.tmp",
                   RUN_FILE, *_OWN_TMP, "dataset.yaml")
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
_DISK_MARGIN = 1.05                  # the estimate of the space still needed, times this


class GenerationError(DatagenError, RuntimeError):
    """Generation cannot go on (disk full, output folder in use, incompatible resume); one-line message."""


def _io_error(exc: OSError, what: str = "write") -> GenerationError:
    """A GenerationError naming the file of an OSError that is not a full disk (read-only, permissions, a
    file where a folder must be, ...)."""
    where = exc.filename or "the output folder"
    return GenerationError(f"cannot {what} {where}: {exc.strerror or exc}")


def image_rng(seed: int, obj_id: int, split: str, index: int) -> np.random.Generator:
    """The generator of one image; depends on (seed, object, split, index) alone."""
    return np.random.default_rng([int(seed), int(obj_id), SPLIT_CODES[split], int(index)])


def frame_makers() -> dict:
    """{split: function making one frame}; imported on first use (they pull in the renderer)."""
    from . import compose, scenes
    return {"train_render": scenes.rendered_frame, "test": scenes.test_frame, "val": scenes.val_frame,
            "train_fuse": compose.fused_frame}


def _human(nbytes: float) -> str:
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
    """Every shard of the configured splits, in a fixed order (``objects`` restricts the per-object
    splits)."""
    g = cfg.generate
    oids = objects or [o.id for o in cfg.objects]
    shards = []

    def add(split, oid, n, scene_base):
        for s0 in range(0, n, g.scene_size):
            scene_id = scene_base + s0 // g.scene_size
            for f in range(s0, min(s0 + g.scene_size, n), g.shard_size):
                shards.append(Shard(split, oid, scene_id, f, min(g.shard_size, n - f, s0 + g.scene_size - f), s0))

    for oid in oids:
        add("train_render", oid, cfg.train_render.count, oid * 1000)
    add("train_fuse", 0, cfg.train_fuse.count, 0)
    add("test", 0, cfg.test.count, 0)
    add("val", 0, cfg.val.count, 0)
    return shards


# ------------------------------------------------------------------------------------- run ownership


def _read_run(root: Path) -> dict | None:
    try:
        return json.loads((Path(root) / RUN_FILE).read_text())
    except (OSError, ValueError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:                                   # a killed process not yet reaped by its parent is a zombie
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _refuse_if_in_use(root: Path) -> None:
    """GenerationError while the run that owns ``root`` is alive on this host."""
    old = _read_run(root)
    if old and old.get("host") == socket.gethostname() and isinstance(old.get("pid"), int) \
            and old["pid"] != os.getpid() and _pid_alive(old["pid"]):
        raise GenerationError(f"{root}: output folder in use by another datagen run (pid {old['pid']}); "
                              f"wait for it, or delete {Path(root) / RUN_FILE} if that run is gone")


def _claim_run(root: Path) -> str:
    """Take the folder over for this run (a run of another host is taken over with a warning)."""
    _refuse_if_in_use(root)
    old = _read_run(root)
    host = socket.gethostname()
    if old and old.get("host") != host:
        log.warning("%s: taking over from a run on host %s (pid %s); make sure it has stopped", root,
                    old.get("host"), old.get("pid"))
    run_id = uuid.uuid4().hex
    bop.write_json_atomic(Path(root) / RUN_FILE, {"run_id": run_id, "pid": os.getpid(), "host": host,
                                                  "started": time.time()})
    return run_id


def _release_run(root: Path, run_id: str) -> None:
    old = _read_run(root)
    if old and old.get("run_id") == run_id:
        with contextlib.suppress(FileNotFoundError):
            (Path(root) / RUN_FILE).unlink()


def _check_owner(root: Path, run_id: str | None) -> None:
    """Stop a shard whose run no longer owns the folder; end a worker process whose run's main process, on
    this host, is gone (killed with -9: nothing would ever collect the worker's results)."""
    if run_id is None:
        return
    cur = _read_run(root)
    if cur and cur.get("run_id") == run_id and cur.get("host") == socket.gethostname() \
            and isinstance(cur.get("pid"), int) and cur["pid"] != os.getpid() and not _pid_alive(cur["pid"]):
        log.warning("%s: the run's main process (pid %d) is gone; worker %d stops", root, cur["pid"], os.getpid())
        os._exit(1)
    if not cur or cur.get("run_id") != run_id:
        raise GenerationError(f"{root}: the output folder was taken over by another run "
                              f"(pid {cur.get('pid') if cur else '?'}); this run's shard stops")


# --------------------------------------------------------------------------------------- shard worker


_OWNER_CHECK_S = 0.25     # a shard re-reads the run file at most this often (and before its done marker)


def _done_marker(tmp_scene: Path, first: int) -> Path:
    return tmp_scene / f".done_{first:06d}.json"


def tmp_scene_dir(root: Path, split: str, scene_id: int) -> Path:
    return Path(root) / split / f".{scene_id:06d}.tmp"


def _frame_files(scene: Path, im_id: int, frame) -> list[Path]:
    files = [bop.rgb_path(scene, im_id)]
    if frame.depth is not None:
        files.append(bop.depth_path(scene, im_id))
    for j in range(len(frame.instances)):
        files += [bop.mask_path(scene, im_id, j), bop.mask_visib_path(scene, im_id, j)]
    return files


def _disk_full_error(where: Path, exc: BaseException | None = None) -> GenerationError:
    try:
        free = f"; {_human(shutil.disk_usage(where if where.exists() else where.parent).free)} free"
    except OSError:
        free = ""
    what = f" ({exc.strerror})" if isinstance(exc, OSError) and exc.strerror else ""
    return GenerationError(f"disk full while writing {where}{what}{free}: finished scenes are kept; free "
                           f"space and run again with --resume")


def run_shard(cfg: PipelineConfig, root: str, shard: Shard, threads: int = 0,
              run_id: str | None = None, slot: int | None = None) -> ShardResult:
    """Generate and write one shard (in a worker process).

    ``threads`` > 0 sets LP_NUM_THREADS before this process's GL context starts. ``run_id``: the run that
    owns ``root``; the shard stops (GenerationError) once the folder belongs to another run. ``slot``: the
    worker's place among the workers, for a process whose GL context has not started yet: on a machine with
    several NVIDIA GPUs it renders on GPU ``slot mod n`` (:mod:`datagen.egl_devices`)."""
    if threads:
        os.environ["LP_NUM_THREADS"] = str(threads)
    if slot is not None:
        os.environ.setdefault("DATAGEN_RENDER_SLOT", str(slot))
    t0 = time.perf_counter()
    root = Path(root)
    ctx = get_context(cfg)
    try:
        from .compose import DATASET_ROOT_KEY
        ctx.cache[DATASET_ROOT_KEY] = str(root)   # the context is shared by configs differing in output only
    except ImportError:
        pass
    maker = frame_makers()[shard.split]
    tmp = tmp_scene_dir(root, shard.split, shard.scene_id)
    entries = {}
    nbytes = 0
    try:
        _check_owner(root, run_id)
        checked = time.monotonic()
        make_scene_dirs(tmp, depth=shard.split not in NO_DEPTH_SPLITS)
        for k, im_id in enumerate(shard.im_ids):
            index = shard.first + k
            rng = image_rng(cfg.seed, shard.obj_id, shard.split, index)
            frame = maker(ctx, rng, shard.obj_id) if shard.split in PER_OBJECT_SPLITS else maker(ctx, rng)
            if time.monotonic() - checked > _OWNER_CHECK_S:
                _check_owner(root, run_id)
                checked = time.monotonic()
            entries[im_id] = write_frame(tmp, im_id, frame, cfg.generate.jpeg_quality)
            for p in _frame_files(tmp, im_id, frame):
                try:
                    nbytes += p.stat().st_size
                except FileNotFoundError:
                    raise _disk_full_error(p) from None
        _check_owner(root, run_id)
        bop.write_json_atomic(_done_marker(tmp, shard.first), entries)
    except OSError as exc:
        if exc.errno in _DISK_FULL:
            raise _disk_full_error(Path(exc.filename) if exc.filename else tmp, exc) from None
        raise
    rend = ctx._renderer
    return ShardResult(shard, nbytes, time.perf_counter() - t0, os.getpid(), os.environ.get("LP_NUM_THREADS"),
                       id(rend) if rend is not None else None)


def finalize_scene(root: Path, split: str, scene_id: int, shards: list[Shard]) -> Path:
    """Merge the shard markers of a scene into its JSON files and rename it into place."""
    tmp = tmp_scene_dir(root, split, scene_id)
    entries = {}
    for sh in shards:
        entries.update(bop.load_json(_done_marker(tmp, sh.first), keys_to_int=True))
    for p in tmp.rglob("*.tmp"):               # an atomic write cut short by a kill
        if p.is_file():
            p.unlink()
    try:
        write_scene_json(tmp, dict(sorted(entries.items())))
    except OSError as exc:
        if exc.errno in _DISK_FULL:
            raise _disk_full_error(tmp, exc) from None
        raise
    final = Path(root) / split / f"{scene_id:06d}"
    os.replace(tmp, final)
    _sweep_markers(final)
    return final


def _sweep_markers(scene: Path) -> None:
    for p in scene.glob(".done_*.json"):
        p.unlink()


# ------------------------------------------------------------------------------------- dataset files


def _versions() -> dict:
    import importlib.metadata as md
    out = {}
    for name in ("innovcnn", "numpy", "trimesh", "pyrender", "opencv-python-headless", "PyOpenGL", "scipy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(old: dict, new: dict) -> list[str]:
    """Dotted keys whose values differ between two resolved configs (run-only keys ignored)."""
    a, b = _flatten(old), _flatten(new)
    keys = sorted(set(a) | set(b))
    return [k for k in keys if not any(k == r or k.startswith(r + ".") for r in RUN_ONLY_KEYS)
            and a.get(k) != b.get(k)]


def resolved_config(cfg: PipelineConfig) -> dict:
    d = to_dict(cfg)
    d["base_dir"] = cfg.base_dir
    return d


def read_dataset_yaml(out: Path) -> dict:
    """The ``dataset.yaml`` of a folder as a mapping; GenerationError (one line, naming the file) when it is
    missing, unreadable, not YAML (or YAML with tags) or not one written by datagen."""
    meta = Path(out) / "dataset.yaml"
    try:
        text = meta.read_text()
    except FileNotFoundError:
        raise GenerationError(f"{out}: no dataset.yaml, so this is not a dataset written by datagen") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GenerationError(f"{meta}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        why = " ".join(str(getattr(exc, "problem", None) or exc).split())
        raise GenerationError(f"{meta}: not a dataset.yaml written by datagen (invalid YAML{line}: {why})") from None
    if not (isinstance(data, dict) and isinstance(data.get("config"), dict) and "seed" in data
            and "versions" in data):
        raise GenerationError(f"{meta}: not a dataset.yaml written by datagen (no config, seed and versions)")
    return data


def _is_datagen_dataset(out: Path) -> bool:
    try:
        read_dataset_yaml(out)
        return True
    except GenerationError:
        return False


def _clear_dataset(out: Path) -> None:
    """Delete what datagen writes at ``out`` (DATASET_ENTRIES; ``dataset.yaml`` last, so that a clear cut
    short by a kill can be done again); other entries are kept and named in a warning."""
    kept = sorted(p.name for p in out.iterdir() if p.name not in DATASET_ENTRIES)
    for name in DATASET_ENTRIES:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
    if kept:
        log.warning("%s: --overwrite kept %d entr%s datagen did not write: %s", out, len(kept),
                    "y" if len(kept) == 1 else "ies", ", ".join(kept[:10]) + (" ..." if len(kept) > 10 else ""))


def _make_folder(out: Path) -> None:
    """mkdir -p ``out``; GenerationError naming the obstacle (a file on the way, a read-only or special file
    system, no permission)."""
    for parent in [out, *out.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise GenerationError(f"{out}: cannot create the output folder: {parent} is a file, not a folder")
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GenerationError(f"{out}: cannot create the output folder ({exc.strerror or exc}"
                              f"{'' if not exc.filename or str(exc.filename) == str(out) else ': ' + str(exc.filename)})"
                              ) from None


def prepare_output(cfg: PipelineConfig, out: Path, resume: bool, overwrite: bool,
                   inputs: dict | None = None) -> None:
    """Check the output folder: empty, or ``overwrite`` (a datagen dataset: cleared of what datagen wrote),
    or ``resume`` with the same config and inputs (a dataset made before the val split existed resumes with
    any ``val`` section: its val split is made; one made before input digests were stored resumes with a
    warning). ``inputs``: :func:`datagen.inputs.input_digests` of ``cfg`` (computed when None)."""
    out = Path(out)
    if resume and overwrite:
        raise GenerationError("--resume and --overwrite exclude each other: --resume continues the dataset in "
                              "the folder, --overwrite replaces it")
    if out.exists() and not out.is_dir():
        raise GenerationError(f"{out}: output path exists and is not a folder")
    # a run killed right after it claimed the folder leaves only its run file (and maybe a temporary file)
    if out.is_dir() and any(p.name not in (RUN_FILE, *_OWN_TMP) for p in out.iterdir()):
        if overwrite:
            if not _is_datagen_dataset(out):
                raise GenerationError(f"{out}: --overwrite refused: the folder is not empty and holds no "
                                      f"dataset.yaml written by datagen, so it is not a dataset of ours; "
                                      f"delete it yourself or choose another --out")
            _clear_dataset(out)
        elif resume:
            old = read_dataset_yaml(out)
            new = resolved_config(cfg)
            old_cfg = dict(old.get("config") or {})
            if "val" not in old_cfg and not (out / "val").exists():
                old_cfg["val"] = new["val"]     # made before the val split existed: val is made fresh
            diff = config_differences(old_cfg, new)
            if diff:
                raise GenerationError(f"{out}: --resume refused, the dataset was made with a different config; "
                                      f"keys that differ: {', '.join(diff)}")
            old_inputs = old.get("inputs")
            if not isinstance(old_inputs, dict):
                log.warning("%s: dataset.yaml holds no input digests (made by an older datagen): cannot check "
                            "that the meshes, textures and backgrounds are those it was made from", out)
            else:
                changed = input_differences(old_inputs, input_digests(cfg) if inputs is None else inputs)
                if changed:
                    raise GenerationError(f"{out}: --resume refused, input files changed since the dataset was "
                                          f"made: {'; '.join(changed)}; restore them, or make the dataset "
                                          f"again with --overwrite")
        else:
            raise GenerationError(f"{out}: output folder is not empty; pass --resume to continue it or "
                                  f"--overwrite to replace it")
    _make_folder(out)


def write_dataset_files(cfg: PipelineConfig, out: Path, inputs: dict | None = None) -> None:
    """dataset.yaml (first, so that a run killed at once can be resumed; with the input digests
    ``inputs``, computed when None), camera.json, models/ (PLY + models_info.json) and keypoints.json. Stray
    temporary files of a killed run are removed."""
    from . import keypoints as kpmod
    out = Path(out)
    stray = [*(out / n for n in _OWN_TMP), out / "models" / "models_info.json.tmp",
             *out.glob("models/obj_*.ply.*.tmp")]
    for p in stray:
        if p.is_file():
            p.unlink()
    meta = {"config": resolved_config(cfg), "seed": cfg.seed, "versions": _versions(),
            "objects": {o.id: o.name or Path(o.mesh).stem for o in cfg.objects},
            "inputs": input_digests(cfg) if inputs is None else inputs}
    tmp = out / "dataset.yaml.tmp"
    tmp.write_text(yaml.safe_dump(meta, sort_keys=True))
    os.replace(tmp, out / "dataset.yaml")
    meshes = load_objects(cfg)
    info, kps = {}, {}
    for o in cfg.objects:
        m = meshes[o.id]
        meshmod.write_bop_ply(m, out / "models" / f"obj_{o.id:06d}.ply")
        info[o.id] = meshmod.models_info_entry(m, o.symmetries_discrete, o.symmetries_continuous)
        kps[o.id] = kpmod.keypoints_json(m.vertices, cfg.keypoints.num_fps, cfg.keypoints.include_center)
    bop.write_json_atomic(out / "models" / "models_info.json", info)
    bop.write_json_atomic(out / "keypoints.json", kps)
    K = np.asarray(cfg.camera.K, np.float64)
    bop.write_json_atomic(out / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
                                                "depth_scale": 0.1, "width": cfg.camera.width,
                                                "height": cfg.camera.height})


# ------------------------------------------------------------------------------------------ driving


def _scene_key(sh: Shard) -> tuple[str, int]:
    return sh.split, sh.scene_id


def _final_dir(root: Path, key: tuple[str, int]) -> Path:
    return Path(root) / key[0] / f"{key[1]:06d}"


def _scene_entries(scene: Path) -> dict[int, dict]:
    """{im_id: {"gt", "camera", "info", "kpts"}} read back from a finished scene's JSON files (the shard
    marker format)."""
    parts = {"scene_gt.json": "gt", "scene_camera.json": "camera", "scene_gt_info.json": "info",
             "scene_kpts.json": "kpts"}
    data = {key: bop.load_json(scene / name, keys_to_int=True) for name, key in parts.items()}
    return {im_id: {key: data[key][im_id] for key in parts.values()} for im_id in data["gt"]}


def reopen_damaged_scenes(root: Path, by_scene: dict) -> dict[str, list[str]]:
    """Check every finished scene of ``by_scene`` ({(split, scene_id): [Shard, ...]}) with
    :func:`datagen.integrity.check_scene`; a scene with damaged or missing files goes back to its temporary
    name with the done markers of its intact shards (rebuilt from its JSON files), so that the shards holding
    the damaged images are made again and the scene is finalised anew. Returns {"split/scene": [problem, ...]}
    of the scenes reopened.

    Kill-safe: the markers are written inside the finished scene before it is renamed; a kill before the
    rename leaves a finished scene that is still damaged (found again next time), one after it a temporary
    scene with markers for its intact shards only."""
    reopened = {}
    for key, shards in by_scene.items():
        final = _final_dir(root, key)
        if not final.is_dir():
            continue
        chk = check_scene(final, depth=key[0] not in NO_DEPTH_SPLITS, root=Path(root))
        if chk.ok:
            continue
        problems = chk.problems()
        entries = {}
        if not chk.scene_problems:
            try:
                entries = _scene_entries(final)
            except bop.BopError:
                entries = {}
        redo = 0
        for sh in shards:
            ids = set(sh.im_ids)
            if ids <= set(entries) and not ids & set(chk.images):
                bop.write_json_atomic(_done_marker(final, sh.first), {i: entries[i] for i in sh.im_ids})
            else:
                redo += sh.count
        tmp = tmp_scene_dir(root, *key)
        if tmp.exists():                    # a stray temporary copy (an orphaned worker's): the scene wins
            shutil.rmtree(tmp)
        os.replace(final, tmp)
        log.warning("%s: %d damaged or missing file(s) (%s%s); making its %d image(s) in the affected shards "
                    "again", final, len(problems), problems[0], ", ..." if len(problems) > 1 else "", redo)
        reopened[f"{key[0]}/{key[1]:06d}"] = problems
    return reopened


def pending_shards(root: Path, shards: list[Shard]) -> list[Shard]:
    """Shards not yet done: their scene is not finished and their marker is absent."""
    todo = []
    for sh in shards:
        if _final_dir(root, _scene_key(sh)).is_dir():
            continue
        if _done_marker(tmp_scene_dir(root, sh.split, sh.scene_id), sh.first).is_file():
            continue
        todo.append(sh)
    return todo


def _check_disk(root: Path, bytes_per_image: float, images_left: int) -> None:
    """GenerationError when the images still to write (at ``bytes_per_image``, plus 5 %) exceed the free
    space of ``root``'s file system."""
    need = bytes_per_image * images_left * _DISK_MARGIN
    free = shutil.disk_usage(root).free
    if need > free:
        raise GenerationError(f"{root}: not enough disk space: about {_human(need)} still needed for "
                              f"{images_left} images ({_human(bytes_per_image)} each, from the shards written), "
                              f"{_human(free)} free; finished scenes are kept: free space and use --resume")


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


class _Job:
    """One generate() call on a claimed folder: the shard plan, what is left, scene finalisation."""

    def __init__(self, cfg: PipelineConfig, root: Path, objects: list[int] | None, run_id: str,
                 inputs: dict | None = None):
        self.cfg, self.root, self.objects, self.run_id, self.inputs = cfg, root, objects, run_id, inputs
        self.shards = plan_shards(cfg, objects)
        self.by_scene: dict[tuple[str, int], list[Shard]] = {}
        for sh in self.shards:
            self.by_scene.setdefault(_scene_key(sh), []).append(sh)
        self.repaired = reopen_damaged_scenes(root, self.by_scene)
        self.todo = pending_shards(root, self.shards)
        self.total = sum(sh.count for sh in self.shards)
        self.pending = sum(sh.count for sh in self.todo)
        self.skipped: dict[str, str] = {}
        self._done: set = set()

    def maybe_finalize(self, key: tuple[str, int]) -> None:
        if key in self._done:
            return
        final = _final_dir(self.root, key)
        if final.is_dir():
            _sweep_markers(final)            # a kill between the rename and the marker clean-up
            self._done.add(key)
            return
        tmp = tmp_scene_dir(self.root, *key)
        if all(_done_marker(tmp, s.first).is_file() for s in self.by_scene[key]):
            finalize_scene(self.root, key[0], key[1], self.by_scene[key])
            self._done.add(key)

    def defer_fusion_if_waiting(self) -> None:
        """With ``objects`` a subset, fusion waits for the rendered split of every object."""
        cfg = self.cfg
        if not (self.objects and cfg.train_fuse.source == "train_render"
                and any(sh.split == "train_fuse" for sh in self.todo)):
            return
        others = [o for o in _unfinished_render_objects(self.root, cfg) if o not in self.objects]
        if others:
            self.skipped["train_fuse"] = (f"the rendered split of object(s) {others} is not finished; run "
                                          f"again with --resume once it is")
            log.warning("train_fuse skipped: %s", self.skipped["train_fuse"])
            self.todo = [sh for sh in self.todo if sh.split != "train_fuse"]

    def execute(self, par_ctx, progress: bool) -> dict:
        import joblib
        from tqdm import tqdm

        cfg, root = self.cfg, self.root
        write_dataset_files(cfg, root, self.inputs)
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
        phases = {"render": [sh for sh in self.todo if sh.split != "train_fuse"],
                  "fuse": [sh for sh in self.todo if sh.split == "train_fuse"]}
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
                        self.maybe_finalize(_scene_key(res.shard))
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


def _unfinished_render_objects(root: Path, cfg: PipelineConfig) -> list[int]:
    all_render = [sh for sh in plan_shards(cfg) if sh.split == "train_render"]
    return sorted({sh.obj_id for sh in all_render if not _final_dir(root, _scene_key(sh)).is_dir()})


def _preflight(cfg: PipelineConfig, ctx) -> None:
    """Settings that cannot work, caught in the parent before anything is written: the fusion settings, a
    missing fusion source, and a pose sampler that finds no acceptable pose (e.g. a mesh 1000 times too large
    for its ``units``)."""
    from .poses import PoseSamplingError
    if cfg.train_fuse.count:
        check_fuse_config(cfg.train_fuse)
        if cfg.train_fuse.source != "train_render" and not resolve_path(cfg, cfg.train_fuse.source).is_dir():
            raise ConfigError(f"'train_fuse.source': {resolve_path(cfg, cfg.train_fuse.source)}: BOP split "
                              f"folder not found")
    if not (cfg.train_render.count or cfg.test.count or cfg.val.count):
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
            _refuse_if_in_use(root)
        prepare_output(cfg, root, resume, overwrite, inputs)
        run_id = _claim_run(root)
    except OSError as exc:
        if created:                          # the folder this call made: leave nothing behind
            with contextlib.suppress(OSError):
                (root / (RUN_FILE + ".tmp")).unlink(missing_ok=True)
                root.rmdir()
        if exc.errno in _DISK_FULL:
            raise _disk_full_error(Path(exc.filename) if exc.filename else root, exc) from None
        raise _io_error(exc) from None
    client = None
    try:
        job = _Job(cfg, root, objects, run_id, inputs)
        # connect (or start the LocalCluster) before writing anything: an unreachable scheduler fails at once
        client, par_ctx = (_parallel(cfg, max(1, cfg.generate.workers), dask_timeout_s) if job.todo
                           else (None, contextlib.nullcontext()))
        return job.execute(par_ctx, progress)
    except OSError as exc:
        if exc.errno in _DISK_FULL:
            raise _disk_full_error(Path(exc.filename) if exc.filename else root, exc) from None
        raise _io_error(exc) from None
    finally:
        if client is not None:
            _close_client(client, own_cluster=cfg.generate.scheduler is None)
        with contextlib.suppress(OSError):
            _release_run(root, run_id)
