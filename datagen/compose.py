"""Cut-and-paste fusion: several objects cut out of source images and pasted onto a background, with
exact poses (DESIGN.md, "Fusion is exact").

A cut-out is moved by rotating the camera about its centre, never by shifting or scaling it: for a camera
rotation R (x_cam' = R x_cam) the object's image changes exactly by the homography H = K_out R K_src^-1
(K_src: the source image's camera, K_out: the output camera) and its pose becomes R_new = R @ R_m2c,
t_new = R @ t_m2c. R moves the projection of the model origin from its source pixel to a target pixel drawn
uniformly in the image, times an in-plane rotation about the ray through that pixel
(:func:`datagen.poses.camera_rotation_to_pixel`).

Conventions: pixel (u, v) = (column, row), pixel centres at integer coordinates, as ``cv2.projectPoints``
and ``cv2.warpPerspective``; so H is used with OpenCV as it is (only composed with integer ROI offsets).
Units: millimetres for poses, pixels for images.

Per image (:func:`fused_frame`): a background; every object of the set at most once (by default all of them,
as in PVNet), plus optional unannotated distractor cut-outs (objects of the source split that the pipeline
does not have). Instances are pasted far to near (by t_new z, largest first). The full mask of an instance is
its warped cut-out mask (within the image); its visible mask is the full mask minus the union of the full
masks of every instance pasted over it, exactly. Placements are drawn first (only masks are warped), every
annotated instance is checked (truncation, visible fraction) and a failing one is redrawn alone while all
are rechecked, then the images are warped, photometrically varied and blended in. Fused frames have no depth.

Blending (``train_fuse.blending``, one mode drawn per image, :data:`BLEND_MODES`):

- ``none``: hard paste of the mask.
- ``gaussian``: alpha ramps from 0 at the mask edge to 1 inside (alpha = 2 * blur(mask) - 1, sigma drawn in
  [0.5, 1.5] px), never outside the mask, so no pixel of the source background leaks in.
- ``box``: the same with a box filter (size 3..7 px).
- ``motion``: the cut-out and its alpha are blurred with a random linear kernel (length 3..9 px, any
  direction), premultiplied, so the object smears over its surroundings as under camera motion.
- ``poisson``: Poisson image editing (:func:`poisson_blend`: the guided interpolation of
  ``cv2.seamlessClone`` NORMAL_CLONE, solved with a sine transform; seamlessClone itself takes 45 ms for a
  150 px cut-out here, 2 to 3 ms this way), the result kept only inside the mask. Like seamlessClone it pins
  the solution to the destination on a rectangle around the mask, which must lie inside the image: an
  instance whose mask comes within :data:`POISSON_MARGIN` px of the image border (a truncated one) is blended
  with ``gaussian`` instead (:attr:`FusedImage.modes` tells which mode each instance got).

The masks stay the hard warped masks whatever the blending; only the rgb changes.

Warps: the image with linear interpolation; the mask (0/255) with linear interpolation thresholded at one
half, which places the warped boundary to sub-pixel accuracy (nearest-neighbour warping moves it by up to half
a pixel: against fresh renders at the new pose, mean IoU 0.981 nearest, 0.984 linear on 50-80 px objects).
Only the region the cut-out covers is warped.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from . import bop
from .backgrounds import image_size_from_header
from .config import DatagenError, FuseConfig, resolve_path
from .poses import axis_angle_rotation, camera_rotation_to_pixel
from .scenes import bbox_obj
from .writer import Frame, Instance, project_points

log = logging.getLogger(__name__)

__all__ = ["ComposeError", "BLEND_MODES", "check_fuse_config", "SourceInstance", "SourcePool", "Placement",
           "place_cutout", "poisson_blend", "FusedImage", "fuse", "fused_frame", "get_pool", "source_split_dir",
           "dataset_root", "DATASET_ROOT_KEY", "MAX_TRIES", "POISSON_MARGIN"]

BLEND_MODES = ("none", "gaussian", "box", "motion", "poisson")
#: ``ctx.cache`` key of the dataset folder being generated (set by the shard runner); else ``cfg.output``
DATASET_ROOT_KEY = "dataset_root"
_POOL_KEY = "compose.pool"
#: placements drawn for one instance (truncation and visibility redraws together) before it is dropped
MAX_TRIES = 20
#: free pixels needed between a Poisson-blended mask and the image border
POISSON_MARGIN = 3
_SRC_PAD = 2                      # source crop margin (px) around the mask, for linear interpolation
_DEFAULT_CACHE_MB = 256.0


class ComposeError(DatagenError, ValueError):
    """Fusion cannot run: bad fusion settings, a missing or unusable source split. One-line message."""


# ------------------------------------------------------------------------------------------------ config


def _int_pair(value, key: str) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in value)):
        raise ComposeError(f"'{key}' must be a list of two integers [min, max], got {value!r}")
    if value[0] > value[1]:
        raise ComposeError(f"'{key}' must be [min, max] with min <= max, got {value!r}")
    return int(value[0]), int(value[1])


def check_fuse_config(cfg: FuseConfig) -> None:
    """Validate the fusion settings (``train_fuse`` section); raises :class:`ComposeError` naming the key."""
    modes = cfg.blending
    if not isinstance(modes, (list, tuple)) or not modes:
        raise ComposeError(f"'train_fuse.blending' must be a non-empty list of modes from {list(BLEND_MODES)}, "
                           f"got {modes!r}")
    bad = [m for m in modes if m not in BLEND_MODES]
    if bad:
        raise ComposeError(f"'train_fuse.blending': unknown blending mode(s) {bad}; valid modes: "
                           f"{', '.join(BLEND_MODES)}")
    if cfg.on_low_visibility not in ("redraw", "drop"):
        raise ComposeError(f"'train_fuse.on_low_visibility' must be 'redraw' or 'drop', "
                           f"got {cfg.on_low_visibility!r}")
    for key, v, lo, hi in (("source_min_visib_fract", cfg.source_min_visib_fract, 0.0, 1.0),
                           ("min_visible_fraction", cfg.min_visible_fraction, 0.0, 1.0),
                           ("max_truncation", cfg.max_truncation, 0.0, 0.999),
                           ("brightness", cfg.brightness, 0.0, 0.999), ("contrast", cfg.contrast, 0.0, 0.999),
                           ("hue_deg", cfg.hue_deg, 0.0, 180.0), ("noise_std", cfg.noise_std, 0.0, 255.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise ComposeError(f"'train_fuse.{key}' must be a number in [{lo}, {hi}], got {v!r}")
    if isinstance(cfg.distractors, bool) or not isinstance(cfg.distractors, int) or cfg.distractors < 0:
        raise ComposeError(f"'train_fuse.distractors' must be an integer >= 0, got {cfg.distractors!r}")
    lo, hi = _int_pair(cfg.instances_per_image, "train_fuse.instances_per_image")
    if (lo, hi) != (0, 0) and lo < 1:
        raise ComposeError(f"'train_fuse.instances_per_image' must be [0, 0] (all objects once) or "
                           f"[min, max] with 1 <= min <= max, got {cfg.instances_per_image!r}")
    if not isinstance(cfg.source, str) or not cfg.source.strip():
        raise ComposeError(f"'train_fuse.source' must be 'train_render' or a BOP split folder, got {cfg.source!r}")
    if not isinstance(cfg.source_objects, list) or any(
            isinstance(o, bool) or not isinstance(o, int) for o in cfg.source_objects):
        raise ComposeError(f"'train_fuse.source_objects' must be a list of object ids, got {cfg.source_objects!r}")


# --------------------------------------------------------------------------------------------- source pool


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
class _Cutout:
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


def _image_size(path: Path) -> tuple[int, int] | None:
    try:
        with open(path, "rb") as f:
            return image_size_from_header(f.read(1 << 16))
    except OSError:
        return None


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
            sizes[rec.scene_id] = _image_size(ins.mask_visib)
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

    def cutout(self, src: SourceInstance) -> _Cutout:
        """The decoded crop of a source instance (from the LRU cache when there)."""
        key = (src.scene_id, src.im_id, src.inst, src.obj_id)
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
    def _decode(src: SourceInstance) -> _Cutout:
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
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        if ys.size == 0:
            raise ComposeError(f"{src.mask_visib}: empty mask for an instance with visib_fract {src.visib_fract:g}")
        H, W = m.shape
        by0, by1, bx0, bx1 = int(ys[0]), int(ys[-1]), int(xs[0]), int(xs[-1])
        x0, y0 = max(bx0 - _SRC_PAD, 0), max(by0 - _SRC_PAD, 0)
        x1, y1 = min(bx1 + _SRC_PAD + 1, W), min(by1 + _SRC_PAD + 1, H)
        rgb = cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_BGR2RGB)
        return _Cutout(rgb=rgb, mask=np.where(m[y0:y1, x0:x1], np.uint8(255), np.uint8(0)), x0=x0, y0=y0,
                       box=(bx0, by0, bx1, by1))


def dataset_root(ctx) -> Path:
    """The dataset folder being generated: ``ctx.cache[DATASET_ROOT_KEY]`` when the shard runner set it,
    else ``ctx.cfg.output``."""
    return Path(ctx.cache.get(DATASET_ROOT_KEY) or ctx.cfg.output)


def source_split_dir(ctx) -> Path:
    """The folder of the fusion source split: ``<dataset root>/train_render`` for ``source: train_render``,
    else the configured path (relative to the pipeline file's folder)."""
    src = ctx.cfg.train_fuse.source
    if src == "train_render":
        return dataset_root(ctx) / "train_render"
    return resolve_path(ctx.cfg, src)


def get_pool(ctx) -> SourcePool:
    """The process's :class:`SourcePool` for ``ctx`` (built at the first call for a given source folder; a
    snapshot of the split at that time). Validates the fusion settings first."""
    fc = ctx.cfg.train_fuse
    split = source_split_dir(ctx)
    key = (_POOL_KEY, str(Path(split).resolve()))
    pool = ctx.cache.get(key)
    if pool is None:
        check_fuse_config(fc)
        pipeline = sorted(ctx.meshes)
        objects = pipeline
        if fc.source_objects:
            unknown = [o for o in fc.source_objects if o not in pipeline]
            if unknown:
                raise ComposeError(f"'train_fuse.source_objects': object id(s) {unknown} are not in the "
                                   f"pipeline (objects: {pipeline})")
            objects = sorted(set(fc.source_objects))
        expected = ({o: ctx.cfg.train_render.count for o in objects} if fc.source == "train_render" else None)
        pool = SourcePool(split, objects, fc.source_min_visib_fract, known_objects=pipeline,
                          hulls={o: ctx.hull[o] for o in objects}, expected_counts=expected)
        if fc.distractors > 0 and not pool.distractors:
            raise ComposeError(f"'train_fuse.distractors' is {fc.distractors} but the source split {split} has "
                               f"no whole instance of an object outside the pipeline {pipeline}")
        ctx.cache[key] = pool
    return pool


# -------------------------------------------------------------------------------------------- placement


def _translate(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


@dataclass
class Placement:
    """One instance placed in the output image.

    R (3, 3): camera rotation; H (3, 3): homography source px -> output px; R_m2c, t_m2c (mm): the new pose;
    x0, y0: output pixel of ``mask[0, 0]``; mask (h, w) bool: the warped cut-out mask, clipped to the image;
    n_total: pixels of the unclipped warped mask; truncation: share of them outside the image.
    """
    src: SourceInstance
    annotated: bool
    R: np.ndarray
    H: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    x0: int
    y0: int
    mask: np.ndarray
    n_total: int
    truncation: float

    @property
    def z(self) -> float:
        return float(self.t_m2c[2])

    @property
    def n_in(self) -> int:
        return int(np.count_nonzero(self.mask))


def place_cutout(src: SourceInstance, cut: _Cutout, K_out: np.ndarray, width: int, height: int,
                 uv_to: Sequence[float], inplane_rad: float, annotated: bool = True) -> Placement | None:
    """Move a cut-out so that its model origin projects at ``uv_to`` (px), turned by ``inplane_rad`` about
    the viewing ray there; warp its mask into the output ROI (see the module docstring).

    Args: src, cut: the source instance and its decoded crop; K_out (3, 3) px and width, height: the output
    camera; uv_to (2,) px; inplane_rad: radians; annotated: carried into the placement.
    Returns: a :class:`Placement`, or None when the move would bring part of the crop behind the camera or no
    pixel of it lands in the image."""
    K_out = np.asarray(K_out, np.float64)
    uv_from = (K_out @ src.t_m2c)[:2] / src.t_m2c[2]          # origin's ray, in output-camera pixels
    R = camera_rotation_to_pixel(K_out, uv_from, uv_to, inplane_rad)
    H = K_out @ R @ np.linalg.inv(src.K)
    bx0, by0, bx1, by1 = cut.box
    corners = np.array([[bx0 - 0.5, by0 - 0.5, 1.0], [bx1 + 0.5, by0 - 0.5, 1.0],
                        [bx1 + 0.5, by1 + 0.5, 1.0], [bx0 - 0.5, by1 + 0.5, 1.0]]) @ H.T
    if np.any(corners[:, 2] <= 1e-9):
        return None
    uv = corners[:, :2] / corners[:, 2:3]
    ux0, uy0 = np.floor(uv.min(0)).astype(int)
    ux1, uy1 = np.ceil(uv.max(0)).astype(int)
    # the unclipped ROI gives the truncation; it is as large as the object's image
    w, h = ux1 - ux0 + 1, uy1 - uy0 + 1
    if w <= 0 or h <= 0 or w * h > 64 * width * height:
        return None
    H_roi = _translate(-ux0, -uy0) @ H @ _translate(cut.x0, cut.y0)
    m = cv2.warpPerspective(cut.mask, H_roi, (int(w), int(h)), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0) >= 128
    n_total = int(np.count_nonzero(m))
    cx0, cy0 = max(ux0, 0), max(uy0, 0)
    cx1, cy1 = min(ux1 + 1, width), min(uy1 + 1, height)
    if n_total == 0 or cx1 <= cx0 or cy1 <= cy0:
        return None
    mask = np.ascontiguousarray(m[cy0 - uy0:cy1 - uy0, cx0 - ux0:cx1 - ux0])
    n_in = int(np.count_nonzero(mask))
    if n_in == 0:
        return None
    return Placement(src=src, annotated=annotated, R=R, H=H, R_m2c=R @ src.R_m2c, t_m2c=R @ src.t_m2c,
                     x0=int(cx0), y0=int(cy0), mask=mask, n_total=n_total, truncation=1.0 - n_in / n_total)


def _warp_rgb(p: Placement, cut: _Cutout, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """The cut-out image warped into the output rect [x0, x0 + w) x [y0, y0 + h): (h, w, 3) uint8, linear
    interpolation (the source crop has a margin around the mask, so edge pixels interpolate real source
    pixels, not a border)."""
    H_roi = _translate(-x0, -y0) @ p.H @ _translate(cut.x0, cut.y0)
    return cv2.warpPerspective(cut.rgb, H_roi, (int(w), int(h)), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def _paste_order(placements: list) -> list:
    """Indices far to near (largest t_z first; ties: the lower index first)."""
    return sorted(range(len(placements)), key=lambda i: (-placements[i].z, i))


def _overlap(a: Placement, b: Placement):
    """Slices of a's and b's masks over the intersection of their ROIs, or None."""
    x0, y0 = max(a.x0, b.x0), max(a.y0, b.y0)
    x1 = min(a.x0 + a.mask.shape[1], b.x0 + b.mask.shape[1])
    y1 = min(a.y0 + a.mask.shape[0], b.y0 + b.mask.shape[0])
    if x1 <= x0 or y1 <= y0:
        return None
    return ((slice(y0 - a.y0, y1 - a.y0), slice(x0 - a.x0, x1 - a.x0)),
            (slice(y0 - b.y0, y1 - b.y0), slice(x0 - b.x0, x1 - b.x0)))


def _visible_fractions(placements: list) -> dict:
    """{index: visible pixels / full pixels} of the annotated placements (full = within the image)."""
    order = _paste_order(placements)
    rank = {i: r for r, i in enumerate(order)}
    out = {}
    for i, p in enumerate(placements):
        if not p.annotated:
            continue
        vis = p.mask.copy()
        for j, q in enumerate(placements):
            if rank[j] > rank[i]:
                ov = _overlap(p, q)
                if ov is not None:
                    vis[ov[0]] &= ~q.mask[ov[1]]
        out[i] = int(np.count_nonzero(vis)) / p.n_in
    return out


# ----------------------------------------------------------------------------------------- photometrics


def _photometric(rgb: np.ndarray, mask: np.ndarray, rng: np.random.Generator, fc: FuseConfig) -> np.ndarray:
    """Photometric variety of one cut-out crop (h, w, 3) uint8 RGB; ``mask`` (h, w) bool marks its pixels.

    Brightness x [1 - b, 1 + b]; contrast x [1 - c, 1 + c] about the cut-out's mean grey; hue: a rotation of
    the colour about the grey axis by an angle in [-hue_deg, hue_deg]; gaussian noise of a std drawn in
    [0, noise_std] (0..255 units), drawn by OpenCV's per-thread generator seeded from ``rng``. Returns a new
    uint8 crop (saturated, rounded)."""
    fb = 1.0 + rng.uniform(-fc.brightness, fc.brightness)
    fcn = 1.0 + rng.uniform(-fc.contrast, fc.contrast)
    hue = np.deg2rad(rng.uniform(-fc.hue_deg, fc.hue_deg))
    sigma = rng.uniform(0.0, fc.noise_std)
    seed = int(rng.integers(2 ** 31))
    mean = float(np.mean(cv2.mean(rgb, mask.view(np.uint8))[:3]))
    A = fb * fcn * axis_angle_rotation([1.0, 1.0, 1.0], hue)
    b = np.full((3, 1), fb * (1.0 - fcn) * mean)
    out = cv2.transform(rgb, np.hstack([A, b]))
    if sigma > 0:
        h, w = out.shape[:2]
        noise = np.empty((h, w * 3), np.float32)
        cv2.setRNGSeed(seed)
        cv2.randn(noise, 0.0, float(sigma))
        out = cv2.add(out.reshape(h, w * 3), noise, dtype=cv2.CV_8U).reshape(h, w, 3)
    return out


# ---------------------------------------------------------------------------------------------- blending


def _blend_alpha(view: np.ndarray, fg: np.ndarray, alpha: np.ndarray) -> None:
    """view = alpha * fg + (1 - alpha) * view, in place; alpha (h, w) float32 in [0, 1]."""
    a = alpha[..., None]
    res = fg.astype(np.float32) * a + view.astype(np.float32) * (1.0 - a) + 0.5
    view[...] = res.astype(np.uint8)


def _inward_alpha(mask: np.ndarray, blurred: np.ndarray) -> np.ndarray:
    """Alpha 0 at and outside the mask edge, ramping to 1 inside: clip(2 * blurred - 1, 0, 1) * mask."""
    return np.clip(2.0 * blurred - 1.0, 0.0, 1.0) * mask


def _motion_kernel(rng: np.random.Generator) -> np.ndarray:
    """A normalised linear motion-blur kernel (L, L) float32: a line of length L in 3..9 px at a random angle."""
    length = int(rng.integers(3, 10))
    angle = rng.uniform(0.0, np.pi)
    ker = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    dx, dy = np.cos(angle) * c, np.sin(angle) * c
    cv2.line(ker, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    return ker / ker.sum()


def poisson_blend(src: np.ndarray, dst: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Poisson image editing (Perez et al. 2003, the guided interpolation of ``cv2.seamlessClone`` with
    NORMAL_CLONE, solved exactly and fast with a sine transform).

    Over the rectangle of the arrays, find f with f = dst on the rectangle's outer ring and, at every inner
    pixel p, sum over its 4 neighbours q of (f_p - f_q) = sum of v_pq, where v_pq = src_p - src_q when p or q
    is in ``mask`` and dst_p - dst_q otherwise. So the cut-out keeps its gradients and its colours adapt to
    the destination. f = dst + g with g = 0 on the ring, -laplacian(g) = div of the (src - dst) gradients on
    mask edges: diagonal in the DST-I basis.

    Args: src, dst (h, w, 3) (any real dtype), mask (h, w) bool not touching the outer ring; h, w >= 3.
    The transform is fastest when h - 1 and w - 1 have only small prime factors.
    Returns: f (h, w, 3) float32 (not clipped).
    """
    from scipy import fft

    e = src.astype(np.float32) - dst.astype(np.float32)
    mx = (mask[:, :-1] | mask[:, 1:])[..., None]
    my = (mask[:-1] | mask[1:])[..., None]
    dx = np.where(mx, e[:, :-1] - e[:, 1:], np.float32(0))
    dy = np.where(my, e[:-1] - e[1:], np.float32(0))
    rho = np.zeros_like(e)
    rho[:, :-1] += dx
    rho[:, 1:] -= dx
    rho[:-1] += dy
    rho[1:] -= dy
    inner = rho[1:-1, 1:-1]
    n, k = inner.shape[:2]
    lam = ((4.0 - 2.0 * np.cos(np.pi * np.arange(1, n + 1) / (n + 1)))[:, None]
           - 2.0 * np.cos(np.pi * np.arange(1, k + 1) / (k + 1))[None, :]).astype(np.float32)
    g = fft.idstn(fft.dstn(inner, type=1, axes=(0, 1), norm="ortho") / lam[..., None], type=1, axes=(0, 1),
                  norm="ortho")
    f = dst.astype(np.float32)
    f[1:-1, 1:-1] += g
    return f


def _mask_over(p: Placement, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """p's mask over the output rect [x0, x0 + w) x [y0, y0 + h): (h, w) bool, False outside p's ROI."""
    out = np.zeros((h, w), bool)
    ax0, ay0 = max(x0, p.x0), max(y0, p.y0)
    ax1, ay1 = min(x0 + w, p.x0 + p.mask.shape[1]), min(y0 + h, p.y0 + p.mask.shape[0])
    if ax1 > ax0 and ay1 > ay0:
        out[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = p.mask[ay0 - p.y0:ay1 - p.y0, ax0 - p.x0:ax1 - p.x0]
    return out


def _fast_span(lo: int, hi: int, limit: int) -> tuple[int, int] | None:
    """A span [a, b) within [0, limit) holding [lo - 1, hi + 1) whose inner length b - a - 2 plus one is a
    fast transform size; None when none fits."""
    from scipy import fft

    n = fft.next_fast_len(hi - lo + 1, real=True) - 1       # inner length
    total = n + 2
    a = lo - 1 - (total - (hi - lo + 2)) // 2
    a = min(max(a, 0), limit - total)
    if a < 0 or a > lo - 1 or a + total < hi + 1:
        return None
    return a, a + total


def _paste(out: np.ndarray, p: Placement, cut: _Cutout, mode: str, rng: np.random.Generator,
           fc: FuseConfig) -> str:
    """Warp, vary and blend one cut-out into ``out`` (H, W, 3) uint8 in place; returns the mode used
    (``poisson`` falls back to ``gaussian`` within :data:`POISSON_MARGIN` px of the image border)."""
    H, W = out.shape[:2]
    h, w = p.mask.shape
    m = p.mask
    if mode == "poisson":
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        by0, by1 = p.y0 + int(ys[0]), p.y0 + int(ys[-1]) + 1
        bx0, bx1 = p.x0 + int(xs[0]), p.x0 + int(xs[-1]) + 1
        near_border = (bx0 < POISSON_MARGIN or by0 < POISSON_MARGIN or bx1 > W - POISSON_MARGIN
                       or by1 > H - POISSON_MARGIN)
        sy = None if near_border else _fast_span(by0, by1, H)
        sx = None if near_border else _fast_span(bx0, bx1, W)
        if sy is None or sx is None or min(by1 - by0, bx1 - bx0) < 2:
            mode = "gaussian"
        else:
            (y0, y1), (x0, x1) = sy, sx
            mc = _mask_over(p, x0, y0, x1 - x0, y1 - y0)
            fg = _photometric(_warp_rgb(p, cut, x0, y0, x1 - x0, y1 - y0), mc, rng, fc)
            view = out[y0:y1, x0:x1]
            f = poisson_blend(fg, view, mc)
            np.clip(f, 0.0, 255.0, out=f)
            f += 0.5
            view[mc] = f.astype(np.uint8)[mc]
            return "poisson"
    fg = _photometric(_warp_rgb(p, cut, p.x0, p.y0, w, h), m, rng, fc)
    view = out[p.y0:p.y0 + h, p.x0:p.x0 + w]
    if mode == "none":
        view[m] = fg[m]
        return mode
    mf = m.astype(np.float32)
    if mode == "gaussian":
        sigma = rng.uniform(0.5, 1.5)
        _blend_alpha(view, fg, _inward_alpha(mf, cv2.GaussianBlur(mf, (0, 0), sigma)))
        return mode
    if mode == "box":
        k = int(rng.integers(1, 4)) * 2 + 1
        _blend_alpha(view, fg, _inward_alpha(mf, cv2.blur(mf, (k, k))))
        return mode
    if mode == "motion":
        ker = _motion_kernel(rng)
        r = ker.shape[0] // 2 + 1
        x0, y0 = max(p.x0 - r, 0), max(p.y0 - r, 0)
        x1, y1 = min(p.x0 + w + r, W), min(p.y0 + h + r, H)
        pad = ((p.y0 - y0, y1 - p.y0 - h), (p.x0 - x0, x1 - p.x0 - w))
        a = np.pad(mf, pad)
        pre = np.pad(fg.astype(np.float32) * mf[..., None], pad + ((0, 0),))
        pre = cv2.filter2D(pre, -1, ker, borderType=cv2.BORDER_CONSTANT)
        a = cv2.filter2D(a, -1, ker, borderType=cv2.BORDER_CONSTANT)
        big = out[y0:y1, x0:x1]
        res = pre + big.astype(np.float32) * (1.0 - a)[..., None] + 0.5
        big[...] = np.clip(res, 0.0, 255.0).astype(np.uint8)
        return mode
    raise ComposeError(f"unknown blending mode {mode!r}; valid modes: {', '.join(BLEND_MODES)}")


# ----------------------------------------------------------------------------------------------- frames


class _Placer:
    """Draws placements (target pixel, in-plane angle) for cut-outs, counting tries per instance."""

    def __init__(self, ctx, pool: SourcePool, rng: np.random.Generator):
        self.K = ctx.K
        self.W, self.H = ctx.cfg.camera.width, ctx.cfg.camera.height
        lo, hi = ctx.cfg.poses.inplane_deg
        self.inplane = (np.deg2rad(float(lo)), np.deg2rad(float(hi)))
        self.max_trunc = ctx.cfg.train_fuse.max_truncation
        self.pool, self.rng = pool, rng

    def draw(self, src: SourceInstance, annotated: bool, tries_left: int) -> tuple[Placement | None, int]:
        """Up to ``tries_left`` draws until the truncation is acceptable; (placement or None, draws used)."""
        cut = self.pool.cutout(src)
        for k in range(tries_left):
            uv = (self.rng.uniform(-0.5, self.W - 0.5), self.rng.uniform(-0.5, self.H - 0.5))
            ang = self.rng.uniform(*self.inplane)
            p = place_cutout(src, cut, self.K, self.W, self.H, uv, ang, annotated)
            if p is not None and p.truncation <= self.max_trunc:
                return p, k + 1
        return None, tries_left


def _choose_objects(objects: list, fc: FuseConfig, rng: np.random.Generator) -> list:
    lo, hi = (int(v) for v in fc.instances_per_image)
    if (lo, hi) == (0, 0):
        return list(objects)
    n = min(int(rng.integers(lo, hi + 1)), len(objects))
    return sorted(int(o) for o in rng.choice(np.asarray(objects), size=n, replace=False))


def _place_all(placer: _Placer, sources: list, annotated: list, fc: FuseConfig) -> list:
    """Placements of every instance (None: dropped) after the truncation and visibility checks."""
    redraw = fc.on_low_visibility == "redraw"
    tries = [0] * len(sources)
    placed: list = []
    for i, (src, ann) in enumerate(zip(sources, annotated)):
        budget = MAX_TRIES if (redraw or not ann) else 1
        p, used = placer.draw(src, ann, budget)
        tries[i] = used
        if p is None:
            log.debug("fused frame: %s cut-out of object %d dropped (truncation above %g in %d draws)",
                      "annotated" if ann else "distractor", src.obj_id, fc.max_truncation, used)
        placed.append(p)
    while True:
        live = [i for i, p in enumerate(placed) if p is not None]
        vf = _visible_fractions([placed[i] for i in live])
        failing = sorted((v, live[k]) for k, v in vf.items() if v < fc.min_visible_fraction)
        if not failing:
            return placed
        if not redraw:
            for _, i in failing:
                log.debug("fused frame: object %d dropped (visible fraction below %g)", sources[i].obj_id,
                          fc.min_visible_fraction)
                placed[i] = None
            continue                                 # dropping only uncovers others; recheck once more
        _, i = failing[0]
        left = MAX_TRIES - tries[i]
        p, used = placer.draw(sources[i], True, left) if left > 0 else (None, 0)
        tries[i] += used
        if p is None:
            log.debug("fused frame: object %d dropped after %d draws (visible fraction below %g or "
                      "truncation above %g)", sources[i].obj_id, tries[i], fc.min_visible_fraction,
                      fc.max_truncation)
        placed[i] = p


@dataclass
class FusedImage:
    """What :func:`fuse` made: the frame, every placement in paste order (far to near; annotated and
    distractors, so an occlusion can be traced) and the blending mode each placement got."""
    frame: Frame
    placements: list
    modes: list
    mode: str


def fuse(ctx, rng: np.random.Generator) -> FusedImage:
    """One fused image with its placements; see :func:`fused_frame`."""
    fc = ctx.cfg.train_fuse
    pool = get_pool(ctx)
    W, H = ctx.cfg.camera.width, ctx.cfg.camera.height
    out = ctx.backgrounds.sample(rng)
    if out.shape != (H, W, 3) or out.dtype != np.uint8:
        raise ComposeError(f"background source gave an image of shape {out.shape} {out.dtype}, expected "
                           f"({H}, {W}, 3) uint8")
    if not out.flags.writeable or not out.flags.c_contiguous or out.base is not None:
        out = np.array(out, order="C")
    mode = str(fc.blending[int(rng.integers(len(fc.blending)))])
    objs = _choose_objects(pool.objects, fc, rng)
    sources = [pool.sources[o][int(rng.integers(len(pool.sources[o])))] for o in objs]
    annotated = [True] * len(sources)
    for _ in range(fc.distractors):
        sources.append(pool.distractors[int(rng.integers(len(pool.distractors)))])
        annotated.append(False)
    placer = _Placer(ctx, pool, rng)
    placed = [p for p in _place_all(placer, sources, annotated, fc) if p is not None]
    placed = [placed[i] for i in _paste_order(placed)]
    modes = [_paste(out, p, pool.cutout(p.src), mode, rng, fc) for p in placed]

    # visible masks: walk near to far, removing what the nearer instances cover
    occ = np.zeros((H, W), bool)
    result = {}
    for p in reversed(placed):
        h, w = p.mask.shape
        full = np.zeros((H, W), bool)
        full[p.y0:p.y0 + h, p.x0:p.x0 + w] = p.mask
        if p.annotated:
            oid = p.src.obj_id
            result[oid] = Instance(obj_id=oid, R_m2c=p.R_m2c, t_m2c=p.t_m2c, mask=full, mask_visib=full & ~occ,
                                   kpts_2d=project_points(ctx.kpts_3d[oid], p.R_m2c, p.t_m2c, ctx.K),
                                   bbox_obj=bbox_obj(ctx.hull[oid], p.R_m2c, p.t_m2c, ctx.K))
        occ |= full
    frame = Frame(rgb=out, K=np.asarray(ctx.K, np.float64).copy(),
                  instances=[result[o] for o in sorted(result)], depth=None)
    return FusedImage(frame=frame, placements=placed, modes=modes, mode=mode)


def fused_frame(ctx, rng: np.random.Generator) -> Frame:
    """One fused image: cut-outs of the objects of the set (each at most once; all of them unless
    ``instances_per_image`` says otherwise) and ``distractors`` unannotated cut-outs, moved by exact camera
    rotations and pasted far to near over a random training background.

    Args: ctx: the process's :class:`datagen.context.GenContext`; rng: the image's generator (every draw
    comes from it, so the frame depends on the seed and the source split alone).
    Returns: a :class:`datagen.writer.Frame`: rgb (H, W, 3) uint8 RGB, K = ctx.K (3, 3) px, depth None, and
    the annotated instances sorted by object id, each with its new pose (R_m2c (3, 3), t_m2c (3,) mm), full
    mask (H, W) bool (its warped cut-out within the image), visible mask (the full mask minus the full masks
    of every instance, distractors included, pasted over it), kpts_2d (K, 2) px and bbox_obj [x, y, w, h].
    Raises: :class:`ComposeError` for bad fusion settings or an unusable source split.
    """
    return fuse(ctx, rng).frame
