"""The dataset-level files and the output folder: ``dataset.yaml`` (the resolved config, the input digests,
the package versions), ``camera.json``, ``keypoints.json``, ``models/``; preparing the folder for a new run,
a resume (the same config less its output-neutral keys, and the same input digests) or an overwrite (only a
datagen dataset, only the files a datagen dataset has, by name at every depth: :mod:`datagen.bop.layout`).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
import yaml

from ..bop import format as bop
from ..bop.files import atomic_write_text
from ..bop.layout import (
    MODELS,
    SPLIT,
    Folder,
    linked_folder_error,
    linked_folders,
    refuse_linked_folder,
    remove_datagen_entries,
)
from ..bop.runlock import RUN_FILE, GenerationError
from ..config.content import ADDED_KEYS, unread_sections
from ..config.pipeline import PipelineConfig, content_settings, to_dict
from ..config.splits import SPLITS
from ..models.model_files import models_info_entry, write_bop_ply
from ..render.context import load_objects
from .inputs import input_differences, input_digests

__all__ = ["DATASET_ENTRIES", "DATASET", "config_differences", "resolved_config",
           "read_dataset_yaml", "prepare_output", "refuse_linked_folders", "write_dataset_files"]

log = logging.getLogger(__name__)

# temporary names of the dataset-level files (atomic writes cut short by a kill)
_OWN_TMP = ("dataset.yaml.tmp", "camera.json.tmp", "keypoints.json.tmp", RUN_FILE + ".tmp")
# what a datagen run (and `datagen inspect`) writes at a dataset's root: all that --overwrite deletes
DATASET_ENTRIES = ("camera.json", "keypoints.json", "models", *SPLITS, "inspect.png", "inspect.png.tmp",
                   RUN_FILE, *_OWN_TMP, "dataset.yaml")
_FOLDERS = {"models": MODELS, **{split: SPLIT for split in SPLITS}}
#: the whole layout of a dataset folder, down to its image files (:mod:`datagen.bop.layout`)
DATASET = Folder.of({re.escape(name): _FOLDERS.get(name) for name in DATASET_ENTRIES})


def _versions() -> dict:
    import importlib.metadata as md
    out = {}
    for name in ("innovcnn", "numpy", "trimesh", "pyrender", "opencv-python-headless", "PyOpenGL", "scipy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def config_differences(old: dict, new: dict) -> list[str]:
    """Dotted keys whose values differ between two resolved configs (output-neutral keys ignored:
    :func:`datagen.config.pipeline.content_settings`)."""
    a, b = content_settings(old), content_settings(new)
    return [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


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
    """Delete the files a datagen dataset has at ``out``, at every depth, by name (:data:`DATASET`; links
    removed, never followed; ``dataset.yaml`` last, so that a clear cut short by a kill can be done again);
    every other entry is kept, with the folders that hold it, and named in a warning."""
    kept = remove_datagen_entries(out, DATASET, skip=("dataset.yaml",))
    meta = out / "dataset.yaml"
    if meta.is_symlink() or meta.is_file():
        meta.unlink()
    if kept:
        log.warning("%s: --overwrite kept %d entr%s datagen did not write: %s", out, len(kept),
                    "y" if len(kept) == 1 else "ies", ", ".join(kept[:10]) + (" ..." if len(kept) > 10 else ""))


def refuse_linked_folders(out: Path) -> None:
    """GenerationError naming the first folder of the dataset at ``out`` (``models/``, a split, a scene or
    one of its image folders) that is a symbolic link: a run writes into these folders, and through a link it
    would write outside the dataset. Checked before a run writes anything; one listing per scene."""
    links = linked_folders(out, DATASET)
    if links:
        raise linked_folder_error(links[0], len(links) - 1)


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


def _fill_added_keys(old_cfg: dict, new: dict) -> None:
    """Give ``old_cfg`` (a dataset.yaml's config) each of :data:`ADDED_KEYS` it lacks, at its default, where the
    new config has the default too (so that only a setting that changes the content is a difference)."""
    defaults = to_dict(PipelineConfig(objects=[]))
    for key in ADDED_KEYS:
        section, name = key.split(".")
        default = defaults[section][name]
        if new.get(section, {}).get(name) != default:
            continue
        old_section = old_cfg.get(section)
        if old_section is None:
            old_cfg[section] = {name: default}
        elif isinstance(old_section, dict) and name not in old_section:
            old_cfg[section] = {**old_section, name: default}


def prepare_output(cfg: PipelineConfig, out: Path, resume: bool, overwrite: bool,
                   inputs: dict | None = None) -> None:
    """Check the output folder: empty, or ``overwrite`` (a datagen dataset: cleared of what datagen wrote),
    or ``resume`` with the same config and inputs (a dataset made before a split existed, such as the val
    split, or with none of its images (count 0, its section read by no other split's images), resumes with any
    section of that split: the split is made; one made before a key of
    :data:`ADDED_KEYS` existed, such as ``test.kind``, resumes with it at its default; one made before input
    digests were stored resumes with a warning). ``inputs``: :func:`datagen.run.inputs.input_digests` of
    ``cfg`` (computed when None)."""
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
            unread = unread_sections(content_settings(old_cfg))
            for split in SPLITS:                # made before the split existed, or with none of its images
                if (split not in old_cfg or split in unread) and not (out / split).exists():
                    old_cfg[split] = new[split]  # (count 0, its section read by no image): made fresh
            _fill_added_keys(old_cfg, new)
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
    from .. import keypoints as kpmod
    out = Path(out)
    stray = [*(out / n for n in _OWN_TMP), out / "models" / "models_info.json.tmp",
             *out.glob("models/obj_*.ply.*.tmp")]
    for p in stray:
        if p.is_file():
            p.unlink()
    meta = {"config": resolved_config(cfg), "seed": cfg.seed, "versions": _versions(),
            "objects": {o.id: o.name or Path(o.mesh).stem for o in cfg.objects},
            "inputs": input_digests(cfg) if inputs is None else inputs}
    atomic_write_text(out / "dataset.yaml", yaml.safe_dump(meta, sort_keys=True))
    meshes = load_objects(cfg)
    info, kps = {}, {}
    refuse_linked_folder(out / "models")
    for o in cfg.objects:
        m = meshes[o.id]
        write_bop_ply(m, out / "models" / f"obj_{o.id:06d}.ply")
        info[o.id] = models_info_entry(m, o.symmetries_discrete, o.symmetries_continuous)
        kps[o.id] = kpmod.keypoints_json(m.vertices, cfg.keypoints.num_fps, cfg.keypoints.include_center,
                                         source=str(m.path))
    bop.write_json_atomic(out / "models" / "models_info.json", info)
    bop.write_json_atomic(out / "keypoints.json", kps)
    K = np.asarray(cfg.camera.K, np.float64)
    bop.write_json_atomic(out / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
                                                "depth_scale": 0.1, "width": cfg.camera.width,
                                                "height": cfg.camera.height})
