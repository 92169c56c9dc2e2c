"""The names datagen writes in a dataset folder, as patterns, and what depends on them: ``--overwrite``
deletes the entries these patterns name and keeps every other one (:func:`remove_datagen_entries`); a run
refuses a dataset whose folders are symbolic links (:func:`linked_folders`), since writing into one would
write outside the dataset.

A :class:`Folder` lists its entries as (pattern, Folder) for a sub-folder or (pattern, None) for a file.
A file's temporary names are datagen's too: ``NAME.tmp`` (an atomic write cut short) and
``NAME.XXXXXXXX.tmp`` (a unique one, :func:`datagen.bop.files.atomic_write_bytes`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from .format import SCENE_JSON, SCENE_RECORD
from .runlock import GenerationError

__all__ = ["Folder", "SCENE", "SPLIT", "MODELS", "COLLISION", "IMAGE_FOLDERS", "remove_datagen_entries",
           "has_datagen_files", "remove_temporary_files", "linked_folders", "linked_folder_error", "refuse_linked_folder"]

_ID = r"\d{6}"
_UNIQUE = re.compile(r"(.+)\.[A-Za-z0-9_]{8}")        # NAME.XXXXXXXX (tempfile.mkstemp), less its ".tmp"


def _temporary_bases(name: str) -> tuple[str, ...]:
    """The file names ``name`` is a temporary name of: NAME of ``NAME.tmp`` and of ``NAME.XXXXXXXX.tmp``."""
    if not name.endswith(".tmp") or len(name) <= 4:
        return ()
    base = name[:-4]
    unique = _UNIQUE.fullmatch(base)
    return (base, unique.group(1)) if unique else (base,)


@dataclass(frozen=True)
class Folder:
    """A folder of a datagen dataset: ``entries`` is ((regex, Folder or None for a file), ...)."""
    entries: tuple

    @classmethod
    def of(cls, entries: dict) -> Folder:
        """A Folder from {regex: Folder or None}."""
        return cls(tuple((re.compile(k), v) for k, v in entries.items()))

    def lookup(self, name: str) -> tuple[bool, Folder | None]:
        """(is ``name`` datagen's here, its Folder or None for a file); a temporary name of a file counts."""
        for rx, sub in self.entries:
            if rx.fullmatch(name):
                return True, sub
        return self.is_temporary(name), None

    def is_temporary(self, name: str) -> bool:
        """Is ``name`` a temporary name of one of this folder's files (and not a name of its own)?"""
        if any(rx.fullmatch(name) for rx, _ in self.entries):
            return False
        return any(sub is None and rx.fullmatch(base) for base in _temporary_bases(name) for rx, sub in self.entries)


IMAGE_FOLDERS = ("rgb", "depth", "mask", "mask_visib")
SCENE = Folder.of({
    "rgb": Folder.of({rf"{_ID}\.jpg": None}),
    "depth": Folder.of({rf"{_ID}\.png": None}),
    "mask": Folder.of({rf"{_ID}_{_ID}\.png": None}),
    "mask_visib": Folder.of({rf"{_ID}_{_ID}\.png": None}),
    **{re.escape(name): None for name in SCENE_JSON},
    re.escape(SCENE_RECORD): None,
    rf"\.done_{_ID}\.json": None,
})
SPLIT = Folder.of({_ID: SCENE, rf"\.{_ID}\.tmp": SCENE})          # finished and temporary scenes
#: convex decompositions of the physics scenes' meshes (datagen.scene.physics.convex_decomposition):
#: NAME_<12 hex digits>.obj, and the files of a decomposition cut short (.NAME_<digest>.<pid>.{in.obj,out.obj,log})
COLLISION = Folder.of({r"[A-Za-z0-9_\-]+_[0-9a-f]{12}\.obj": None,
                       r"\.[A-Za-z0-9_\-]+_[0-9a-f]{12}\.\d+\.(in\.obj|out\.obj|log)": None})
MODELS = Folder.of({rf"obj_{_ID}\.ply": None, r"models_info\.json": None, "collision": COLLISION})


def _kind(entry: os.DirEntry) -> str:
    if entry.is_symlink():
        return "link"
    return "folder" if entry.is_dir(follow_symlinks=False) else "file" if entry.is_file(follow_symlinks=False) \
        else "other"


def _is_empty(path: str) -> bool:
    with os.scandir(path) as it:
        return next(it, None) is None


def remove_datagen_entries(folder: Path, layout: Folder, rel: str = "", skip: tuple = ()) -> list[str]:
    """Delete what ``layout`` names in ``folder``, at every depth, never following a symbolic link (a link at
    one of datagen's names is removed itself); a datagen folder left empty goes too, one still holding other
    entries stays. Returns the entries kept, relative to ``folder`` with ``rel`` before them (folders end in
    ``/``): everything datagen does not write, and a folder or special file where datagen writes a file (or a
    file where it makes a folder). ``skip``: names in ``folder`` left alone and not reported."""
    kept = []
    with os.scandir(folder) as it:
        entries = sorted((e for e in it if e.name not in skip), key=lambda e: e.name)
    for e in entries:
        ours, sub = layout.lookup(e.name)
        kind = _kind(e)
        if not ours:
            kept.append(rel + e.name + ("/" if kind == "folder" else ""))
        elif kind == "link" or (kind == "file" and sub is None):
            os.unlink(e.path)
        elif kind == "folder" and sub is not None:
            kept += remove_datagen_entries(Path(e.path), sub, f"{rel}{e.name}/")
            if _is_empty(e.path):
                os.rmdir(e.path)
        else:
            kept.append(rel + e.name + ("/" if kind == "folder" else ""))
    return kept


def has_datagen_files(folder: Path, layout: Folder) -> bool:
    """Does ``folder`` hold any file ``layout`` names, at any depth (links not followed)?"""
    try:
        with os.scandir(folder) as it:
            entries = list(it)
    except (FileNotFoundError, NotADirectoryError):
        return False
    for e in entries:
        ours, sub = layout.lookup(e.name)
        if not ours:
            continue
        kind = _kind(e)
        if kind != "folder" and sub is None:
            return True
        if kind == "folder" and sub is not None and has_datagen_files(Path(e.path), sub):
            return True
    return False


def remove_temporary_files(folder: Path, layout: Folder) -> None:
    """Delete the temporary files of datagen's files (``NAME.tmp``, ``NAME.XXXXXXXX.tmp``: atomic writes cut
    short by a kill) in ``folder`` and its datagen sub-folders; links are not followed, other files stay."""
    with os.scandir(folder) as it:
        entries = list(it)
    for e in entries:
        kind = _kind(e)
        if kind in ("file", "link") and layout.is_temporary(e.name):
            os.unlink(e.path)
            continue
        ours, sub = layout.lookup(e.name)
        if ours and sub is not None and kind == "folder":
            remove_temporary_files(Path(e.path), sub)


def linked_folders(folder: Path, layout: Folder) -> list[Path]:
    """The entries at the names of ``layout``'s folders, at any depth under ``folder``, that are symbolic
    links (files are not looked at: datagen replaces a linked file, it never writes through it). One directory
    listing per datagen folder: a scene costs one."""
    found: list[Path] = []
    try:
        with os.scandir(folder) as it:
            entries = sorted(it, key=lambda e: e.name)
    except (FileNotFoundError, NotADirectoryError):
        return found
    for e in entries:
        ours, sub = layout.lookup(e.name)
        if not ours or sub is None:
            continue
        if e.is_symlink():
            found.append(Path(e.path))
        elif e.is_dir(follow_symlinks=False):
            found += linked_folders(Path(e.path), sub)
    return found


def linked_folder_error(path: Path, more: int = 0) -> GenerationError:
    """The one-line refusal of a dataset folder that is a symbolic link."""
    others = f" (and {more} other linked folder{'s' if more > 1 else ''})" if more else ""
    return GenerationError(f"{path}: a folder of the dataset is a symbolic link{others}; datagen never writes "
                           f"through links (it would write outside the dataset): replace it with a folder of its "
                           f"own (move the files in) or delete it, and run again")


def refuse_linked_folder(path: Path) -> None:
    """GenerationError when ``path`` (a folder datagen writes into) is a symbolic link."""
    if os.path.islink(path):
        raise linked_folder_error(Path(path))
