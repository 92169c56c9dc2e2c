"""Content digests of the files a dataset is made from, so that ``--resume`` can tell stale work.

The config (``dataset.yaml``) says which files were used; this says what was in them: every object's mesh,
its material file and textures (``texture:`` or the ones its ``.mtl`` names), the lists of background photos
(relative path and size of each file of ``backgrounds.source`` and ``test_source``, sorted as used), the scene_gt file of ``poses.sampler: scene_gt`` and
the files of a BOP fusion source split (relative path and size), and the meshes of a physics split's
distractor folder. ``dataset.yaml`` stores them under
``inputs``: ``{name: "sha256:<hex>"}``, the name saying what the file is for and where it is.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..config.pipeline import PipelineConfig, distractor_folder, distractor_source_key, is_procedural, resolve_path
from ..config.splits import makes_physics_scenes
from ..models.mesh import mesh_input_files
from ..scene import backgrounds as bgmod
from ..scene.distractors import mesh_files

__all__ = ["input_digests", "input_differences"]

_CHUNK = 1 << 20


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def _listing_digest(folder: Path, files: list[Path]) -> str:
    """Digest of a file list: each file's path relative to ``folder`` and its size, in the given order."""
    h = hashlib.sha256()
    for p in files:
        try:
            size = p.stat().st_size
        except OSError:
            size = -1
        h.update(f"{p.relative_to(folder).as_posix()}\t{size}\n".encode())
    return f"sha256:{h.hexdigest()} ({len(files)} files)"


def input_digests(cfg: PipelineConfig) -> dict[str, str]:
    """{what: digest} of every input file of ``cfg``, read now (photo folders are listed again)."""
    out: dict[str, str] = {}
    for o in cfg.objects:
        mesh = resolve_path(cfg, o.mesh)
        tex = resolve_path(cfg, o.texture) if o.texture else None
        for f in mesh_input_files(mesh, tex):
            kind = "mesh" if f == mesh else "texture" if f == tex or f.suffix.lower() != ".mtl" else "material"
            out[f"object {o.id} {kind} {f}"] = _file_digest(f)
    b = cfg.backgrounds
    for what, spec in (("backgrounds.source", b.source), ("backgrounds.test_source", b.test_source)):
        if spec and not is_procedural(spec):
            photos = bgmod.FolderBackgrounds(resolve_path(cfg, spec), cfg.camera.width, cfg.camera.height)
            out[f"{what} {photos.folder}"] = _listing_digest(photos.folder, list(photos.files))
    if cfg.poses.sampler == "scene_gt" and cfg.poses.scene_gt:
        p = resolve_path(cfg, cfg.poses.scene_gt)
        if p.is_file():
            out[f"poses.scene_gt {p}"] = _file_digest(p)
    for split, used in (("train_physics", makes_physics_scenes(cfg)),
                        ("train_fuse", cfg.train_fuse.pastes_mesh_distractors)):
        folder = distractor_folder(cfg, split)
        if folder is not None and used:
            for f in (mesh_files(folder) if folder.is_dir() else []):
                out[f"{distractor_source_key(split)} {f}"] = _file_digest(f)
    if cfg.train_fuse.count and not cfg.train_fuse.reads_dataset:
        fuse_src = resolve_path(cfg, cfg.train_fuse.source)
        if fuse_src.is_dir():
            files = sorted((p for p in fuse_src.rglob("*") if p.is_file()),
                           key=lambda p: p.relative_to(fuse_src).as_posix())
            out[f"train_fuse.source {fuse_src}"] = _listing_digest(fuse_src, files)
    return out


def input_differences(old: dict, new: dict) -> list[str]:
    """What changed between two :func:`input_digests`: "NAME (changed)", "NAME (gone)", "NAME (new)"."""
    diff = [f"{k} (changed)" for k in old if k in new and old[k] != new[k]]
    diff += [f"{k} (gone)" for k in old if k not in new]
    diff += [f"{k} (new)" for k in new if k not in old]
    return diff
