"""Are a finished scene's files all there and whole? Used by ``generate --resume`` (which redoes the images
that are not) and ``datagen inspect`` (which reports them; with ``--verify`` it also decodes every file).

Cheap check, per file: it exists, is not empty and ends as its format ends (JPEG: the EOI marker FF D9; PNG:
the IEND chunk), so a file cut short by a kill, a full disk or a copy is found without decoding it.
Decoding check: the file decodes to an image of the camera's size (RGB, 16-bit depth, 8-bit masks).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import format as bop

__all__ = ["image_files", "file_problem", "check_scene", "SceneCheck"]

_JPEG_END = b"\xff\xd9"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def image_files(scene: Path, im_id: int, n_instances: int, depth: bool) -> list[Path]:
    """The files of one image of a scene written by datagen: rgb, depth (when ``depth``), then the full and
    visible mask of every instance."""
    files = [bop.rgb_path(scene, im_id)]
    if depth:
        files.append(bop.depth_path(scene, im_id))
    for j in range(n_instances):
        files += [bop.mask_path(scene, im_id, j), bop.mask_visib_path(scene, im_id, j)]
    return files


def _tail(path: Path, n: int) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - n))
        return fh.read()


def file_problem(path: Path, decode: bool = False, size: tuple[int, int] | None = None) -> str | None:
    """None when ``path`` looks whole, else what is wrong ("missing", "empty", "truncated ...", "does not
    decode", "is WxH, expected ..."). ``decode``: decode it too; ``size``: (width, height) it must have."""
    try:
        n = path.stat().st_size
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if n == 0:
        return "empty (0 bytes)"
    ext = path.suffix.lower()
    try:
        if ext in (".jpg", ".jpeg") and _tail(path, 2) != _JPEG_END:
            return f"truncated ({n} bytes, no JPEG end marker)"
        if ext == ".png" and _tail(path, len(_PNG_END)) != _PNG_END:
            return f"truncated ({n} bytes, no PNG end chunk)"
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if not decode:
        return None
    import cv2
    data = np.fromfile(str(path), np.uint8)
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)     # the problem is reported, once
    try:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if img is None:
        return "does not decode"
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        return f"is {img.shape[1]}x{img.shape[0]}, expected {size[0]}x{size[1]}"
    kind = path.parent.name
    if kind == "rgb" and (img.ndim != 3 or img.shape[2] != 3):
        return f"is not a colour image (shape {img.shape})"
    if kind == "depth" and (img.ndim != 2 or img.dtype != np.uint16):
        return f"is not a 16-bit one-channel depth image ({img.dtype}, shape {img.shape})"
    if kind in ("mask", "mask_visib") and img.ndim != 2:
        return f"is not a one-channel mask (shape {img.shape})"
    return None


class SceneCheck:
    """What :func:`check_scene` found: ``scene_problems`` (the scene's JSON files), ``images`` {im_id: [problem
    text, ...]} for damaged images, ``n_images`` (images listed in scene_gt.json, None when unreadable)."""

    def __init__(self) -> None:
        self.scene_problems: list[str] = []
        self.images: dict[int, list[str]] = {}
        self.n_images: int | None = None
        self.instances: dict[int, int] = {}        # im_id -> number of instances, from scene_gt.json

    @property
    def ok(self) -> bool:
        return not self.scene_problems and not self.images

    def problems(self) -> list[str]:
        out = list(self.scene_problems)
        for im_id in sorted(self.images):
            out += self.images[im_id]
        return out


def _rel(p: Path, root: Path | None) -> str:
    try:
        return p.relative_to(root).as_posix() if root is not None else str(p)
    except ValueError:
        return str(p)


def _json_problems(path: Path, root: Path | None) -> list[str]:
    """[] when ``path`` holds a JSON mapping, else the one problem ("missing", "unreadable (...)")."""
    try:
        if not isinstance(json.loads(path.read_text()), dict):
            raise ValueError("not a mapping")
    except FileNotFoundError:
        return [f"{_rel(path, root)}: missing"]
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        return [f"{_rel(path, root)}: unreadable ({' '.join(str(exc).split())[:120]})"]
    return []


def check_scene(scene: Path, depth: bool, decode: bool = False, size: tuple[int, int] | None = None,
                root: Path | None = None, record: bool = False) -> SceneCheck:
    """Check a finished scene folder: its four JSON files parse and list the same images, and every image's
    files (from scene_gt.json) pass :func:`file_problem`. ``depth``: images have depth files. ``record``: the
    scene is a physics scene, whose ``scene_physics.json`` must be a JSON mapping (a scene that is not may
    hold one too; it is checked where present). Problem texts name the file relative to ``root`` (when
    given)."""
    scene = Path(scene)
    res = SceneCheck()
    if record or (scene / bop.SCENE_RECORD).exists():
        res.scene_problems += _json_problems(scene / bop.SCENE_RECORD, root)
    data = {}
    for name in bop.SCENE_JSON:
        p = scene / name
        try:
            d = json.loads(p.read_text())
            if not isinstance(d, dict):
                raise ValueError("not a mapping")
            data[name] = {int(k): v for k, v in d.items()}
        except FileNotFoundError:
            res.scene_problems.append(f"{_rel(p, root)}: missing")
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            res.scene_problems.append(f"{_rel(p, root)}: unreadable ({' '.join(str(exc).split())[:120]})")
    gt = data.get("scene_gt.json")
    if gt is None:
        return res
    ids = set(gt)
    for name, d in data.items():
        if set(d) != ids:
            res.scene_problems.append(f"{_rel(scene / name, root)}: lists other images than scene_gt.json")
    res.n_images = len(gt)
    for im_id in sorted(gt):
        insts = gt[im_id] if isinstance(gt[im_id], list) else []
        res.instances[im_id] = len(insts)
        bad = []
        for f in image_files(scene, im_id, len(insts), depth):
            why = file_problem(f, decode=decode, size=size)
            if why:
                bad.append(f"{_rel(f, root)}: {why}")
        if bad:
            res.images[im_id] = bad
    return res
