"""The cut-out source of fusion: the usable instances of a BOP split (``train_fuse.source``) and a
byte-bounded LRU cache of their decoded crops, one pool per process and source folder (:func:`get_pool`).

An instance is usable when it is visible enough (``source_min_visib_fract``) and, for an object of the
pipeline, not truncated in its source image (its model's projection stays inside); instances of other
objects are distractor sources.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..bop import format as bop
from ..config.pipeline import resolve_path
from ..errors import DatagenError
from ..geometry import project_points
from ..scene.backgrounds import image_size

log = logging.getLogger(__name__)

__all__ = ["ComposeError", "SourceInstance", "Cutout", "SourcePool", "get_pool", "source_split_dir", "crop_box"]

_POOL_KEY = "compose.pool"
_SRC_PAD = 2                      # source crop margin (px) around the mask, for linear interpolation
# decoded crops kept per worker: 96 MiB keeps a fusion worker's growth under the 300 MB at which loky restarts a
# worker as leaking (256 MiB did, in the demo's generation, with a warning), and was as fast there (37-39 s
# either way for the demo's 1,500 fused images on one worker: 4,500 sources, little reuse)
_DEFAULT_CACHE_MB = 96.0


class ComposeError(DatagenError, ValueError):
    """Fusion cannot run: bad fusion settings, a missing or unusable source split. One-line message."""



@dataclass(frozen=True)
class SourceInstance:
    """One cut-out candidate: an annotated instance of a source image.

    rgb, mask_visib: files of the source image and of the instance's visible mask; R_m2c (3, 3), t_m2c (3,)
    mm: its pose in the source camera; K (3, 3) px: the source camera; visib_fract: its visible fraction;
    scene_id, im_id, inst: where it comes from.
    """
    obj_id: int
    rgb: Path
    mask_visib: Path
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    K: np.ndarray
    visib_fract: float
    scene_id: int
    im_id: int
    inst: int


@dataclass
class Cutout:
    """A decoded source crop: rgb (h, w, 3) uint8 RGB and mask (h, w) uint8 0/255 of the source pixels
    [x0, x0 + w) x [y0, y0 + h); box = (bx0, by0, bx1, by1), the mask's inclusive pixel bounds (source px)."""
    rgb: np.ndarray
    mask: np.ndarray
    x0: int
    y0: int
    box: tuple

    @property
    def nbytes(self) -> int:
        return self.rgb.nbytes + self.mask.nbytes


def _count_png(path: Path) -> int:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ComposeError(f"{path}: mask file missing or unreadable")
    return int(np.count_nonzero(m > 127))


class SourcePool:
    """The cut-out source: the instances of a BOP split usable as cut-outs, and a bounded cache of their
    decoded crops.

    Args:
        split_dir: the BOP split folder (scene folders ``000000/`` ... with rgb/, mask_visib/, scene_gt.json,
            scene_camera.json, and scene_gt_info.json when available).
        objects: object ids to annotate (cut-outs of these are kept as annotated sources).
        min_visib_fract: keep instances whose visible fraction (``visib_fract`` of scene_gt_info, else
            mask_visib / mask pixel counts) is at least this.
        known_objects: every object id of the pipeline (default: ``objects``); instances of other objects are
            the distractor sources.
        hulls: {obj_id: (M, 3) mm} model points whose projection bounds the object's silhouette; an annotated
            source instance whose projection leaves its image (truncated) is not kept. Without a hull, the
            ``bbox_obj`` of scene_gt_info decides when present.
        expected_counts: {obj_id: n}: images each object must have in the split (the split is the dataset's
            own rendered split and must be complete); fewer raises :class:`ComposeError`.
        cache_mb: bound of the decoded-crop LRU cache, MiB.

    Attributes: ``sources`` {obj_id: [SourceInstance, ...]} (annotated objects, split order), ``distractors``
    [SourceInstance, ...] (split order), ``objects`` (sorted ids).
    """

    def __init__(self, split_dir: str | Path, objects: Sequence[int], min_visib_fract: float = 0.98,
                 known_objects: Sequence[int] | None = None, hulls: dict | None = None,
                 expected_counts: dict | None = None, cache_mb: float = _DEFAULT_CACHE_MB):
        self.split_dir = Path(split_dir)
        self.objects = sorted(int(o) for o in objects)
        if not self.objects:
            raise ComposeError(f"{self.split_dir}: no objects to fuse (objects list is empty)")
        known = set(self.objects if known_objects is None else (int(o) for o in known_objects)) | set(self.objects)
        self.min_visib_fract = float(min_visib_fract)
        hulls = hulls or {}
        if not self.split_dir.is_dir():
            raise ComposeError(f"fusion source split not found: {self.split_dir}")
        try:
            scenes = bop.list_scenes(self.split_dir)
        except bop.BopError as exc:
            raise ComposeError(f"fusion source split unusable: {exc}") from None
        if not scenes:
            raise ComposeError(f"fusion source split {self.split_dir} has no finished scene folders")
        self.sources: dict[int, list[SourceInstance]] = {o: [] for o in self.objects}
        self.distractors: list[SourceInstance] = []
        seen: dict[int, int] = {}
        sizes: dict[int, tuple[int, int] | None] = {}
        try:
            records = list(bop.iter_split(self.split_dir))
        except bop.BopError as exc:
            raise ComposeError(f"fusion source split unusable: {exc}") from None
        for rec in records:
            for ins in rec.instances:
                oid = ins.obj_id
                if oid in self.sources:
                    seen[oid] = seen.get(oid, 0) + 1
                elif oid in known:
                    continue
                vf = self._whole(rec, ins, hulls.get(oid) if oid in self.sources else None, sizes)
                if vf is None:
                    continue
                src = SourceInstance(obj_id=oid, rgb=rec.rgb, mask_visib=ins.mask_visib,
                                     R_m2c=np.asarray(ins.R_m2c, np.float64), t_m2c=np.asarray(ins.t_m2c, np.float64),
                                     K=np.asarray(rec.K, np.float64), visib_fract=vf,
                                     scene_id=rec.scene_id, im_id=rec.im_id, inst=ins.inst)
                (self.sources[oid] if oid in self.sources else self.distractors).append(src)
        if expected_counts:
            short = {o: (seen.get(o, 0), n) for o, n in expected_counts.items() if seen.get(o, 0) < n}
            if short:
                raise ComposeError(f"fusion source split {self.split_dir} is incomplete: object(s) "
                                   + ", ".join(f"{o} has {a} of {n} images" for o, (a, n) in sorted(short.items()))
                                   + "; the rendered split must be finished before fused images are made")
        empty = [o for o in self.objects if not self.sources[o]]
        if empty:
            raise ComposeError(f"fusion source split {self.split_dir}: no whole, untruncated instance with "
                               f"visib_fract >= {self.min_visib_fract:g} of object(s) {empty}")
        self._cache: OrderedDict = OrderedDict()
        self._pinned: dict = {}
        self._cache_bytes = 0
        self._cache_limit = int(cache_mb * 2 ** 20)
        log.debug("fusion pool %s: %s annotated sources, %d distractor sources", self.split_dir,
                  {o: len(v) for o, v in self.sources.items()}, len(self.distractors))

    def _whole(self, rec, ins, hull, sizes) -> float | None:
        """The visible fraction of an instance that is (nearly) whole: visible enough and inside its image;
        None for any other."""
        if float(ins.t_m2c[2]) <= 0:
            return None
        vf = ins.info.get("visib_fract") if ins.info else None
        if vf is None:
            n_all = _count_png(ins.mask)
            vf = _count_png(ins.mask_visib) / n_all if n_all else 0.0
        vf = float(vf)
        if vf < self.min_visib_fract:
            return None
        if not ins.mask_visib.is_file():
            raise ComposeError(f"{ins.mask_visib}: mask_visib file of a source instance is missing")
        if rec.scene_id not in sizes:
            sizes[rec.scene_id] = image_size(ins.mask_visib)
        size = sizes[rec.scene_id]
        if size is None:
            raise ComposeError(f"{ins.mask_visib}: not a PNG or JPEG image")
        W, H = size
        if hull is not None:
            uv = project_points(hull, ins.R_m2c, ins.t_m2c, rec.K)
            lo, hi = uv.min(0), uv.max(0)
            inside = lo[0] >= -0.5 and lo[1] >= -0.5 and hi[0] <= W - 0.5 and hi[1] <= H - 0.5
        else:
            box = ins.info.get("bbox_obj") if ins.info else None
            inside = (box is None or len(box) != 4 or box[2] <= 0
                      or (box[0] >= 0 and box[1] >= 0 and box[0] + box[2] <= W and box[1] + box[3] <= H))
        return vf if inside else None

    def __len__(self) -> int:
        return sum(len(v) for v in self.sources.values()) + len(self.distractors)

    def cutout(self, src: SourceInstance) -> Cutout:
        """The decoded crop of a source instance (from the LRU cache when there)."""
        key = (src.scene_id, src.im_id, src.inst, src.obj_id)
        if key in self._pinned:
            return self._pinned[key]
        c = self._cache.get(key)
        if c is not None:
            self._cache.move_to_end(key)
            return c
        c = self._decode(src)
        self._cache[key] = c
        self._cache_bytes += c.nbytes
        while self._cache_bytes > self._cache_limit and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_bytes -= old.nbytes
        return c

    @staticmethod
    def _decode(src: SourceInstance) -> Cutout:
        mask = cv2.imread(str(src.mask_visib), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ComposeError(f"{src.mask_visib}: mask file missing or unreadable")
        img = cv2.imread(str(src.rgb), cv2.IMREAD_COLOR)
        if img is None:
            raise ComposeError(f"{src.rgb}: source image missing or unreadable")
        if img.shape[:2] != mask.shape:
            raise ComposeError(f"{src.mask_visib}: mask size {mask.shape[::-1]} differs from its image "
                               f"{src.rgb} {img.shape[1::-1]}")
        m = mask > 127
        crop = crop_box(m)
        if crop is None:
            raise ComposeError(f"{src.mask_visib}: empty mask for an instance with visib_fract {src.visib_fract:g}")
        x0, y0, x1, y1, box = crop
        rgb = cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_BGR2RGB)
        return Cutout(rgb=rgb, mask=np.where(m[y0:y1, x0:x1], np.uint8(255), np.uint8(0)), x0=x0, y0=y0, box=box)

    def pin(self, src: SourceInstance, cut: Cutout) -> None:
        """Make ``cut`` the crop of ``src`` for good (a cut-out that has no file: a rendered mesh distractor)."""
        self._pinned[(src.scene_id, src.im_id, src.inst, src.obj_id)] = cut


def crop_box(m: np.ndarray) -> tuple | None:
    """The crop of a cut-out around mask ``m`` (H, W) bool: (x0, y0, x1, y1, box), the crop [x0, x1) x [y0, y1)
    (the mask's box plus a margin for interpolation, within the image) and box = (bx0, by0, bx1, by1) the
    mask's inclusive pixel bounds; None for an empty mask."""
    ys = np.flatnonzero(m.any(axis=1))
    xs = np.flatnonzero(m.any(axis=0))
    if ys.size == 0:
        return None
    H, W = m.shape
    by0, by1, bx0, bx1 = int(ys[0]), int(ys[-1]), int(xs[0]), int(xs[-1])
    x0, y0 = max(bx0 - _SRC_PAD, 0), max(by0 - _SRC_PAD, 0)
    x1, y1 = min(bx1 + _SRC_PAD + 1, W), min(by1 + _SRC_PAD + 1, H)
    return x0, y0, x1, y1, (bx0, by0, bx1, by1)


def source_split_dir(ctx, root: str | Path | None = None) -> Path:
    """The folder of the fusion source split: ``<root>/train_render`` for ``source: train_render`` (``root``
    the dataset being generated, default ``ctx.cfg.output``), else the configured path (relative to the
    pipeline file's folder)."""
    fc = ctx.cfg.train_fuse
    if fc.reads_dataset:
        return Path(root if root is not None else ctx.cfg.output) / fc.source
    path = resolve_path(ctx.cfg, fc.source)
    assert path is not None            # source is a str; resolve_path returns None only for None
    return path


def get_pool(ctx, root: str | Path | None = None) -> SourcePool:
    """The process's :class:`SourcePool` for ``ctx`` and the dataset ``root`` being generated (built at the
    first call for a given source folder; a snapshot of the split at that time). The fusion settings are
    those :func:`datagen.config.validation.check_fuse_config` checked at load."""
    fc = ctx.cfg.train_fuse
    split = source_split_dir(ctx, root)
    key = (_POOL_KEY, str(Path(split).resolve()))
    pool = ctx.cache.get(key)
    if pool is None:
        pipeline = sorted(ctx.meshes)
        objects = pipeline
        if fc.source_objects:
            unknown = [o for o in fc.source_objects if o not in pipeline]
            if unknown:
                raise ComposeError(f"'train_fuse.source_objects': object id(s) {unknown} are not in the "
                                   f"pipeline (objects: {pipeline})")
            objects = sorted(set(fc.source_objects))
        expected = {o: ctx.cfg.train_render.count for o in objects} if fc.reads_dataset else None
        pool = SourcePool(split, objects, fc.source_min_visib_fract, known_objects=pipeline,
                          hulls={o: ctx.hull[o] for o in objects}, expected_counts=expected)
        if fc.distractors > 0 and not pool.distractors:
            raise ComposeError(f"'train_fuse.distractors' is {fc.distractors} but the source split {split} has "
                               f"no whole instance of an object outside the pipeline {pipeline}")
        ctx.cache[key] = pool
    return pool

