"""Training samples from a BOP dataset (datagen's output or a real BOP split), one object at a time.

A sample is one (image, instance) pair of the selected object; other objects in the image are background.
Each sample is decoded, augmented by one affine (:mod:`innovcnn.data.augment`) straight to the training
resolution, and its targets (visible mask, unit vector field) are computed there, after augmentation.

Decoding: a 640x480 JPEG going to 160x120 is decoded at 1/4 in the DCT domain (``IMREAD_REDUCED_COLOR_4``;
reduced pixel u centred at source 4u + 1.5, folded into the affine). Masks (PNG) are decoded at full size
and warped nearest-neighbour by the same affine: OpenCV's reduced PNG decode is a full decode plus a
resize, so it would save nothing and blur the edge.

Image normalisation: ``img = (rgb / 255 - IMAGENET_MEAN) / IMAGENET_STD`` per channel, RGB order
(torchvision's ImageNet statistics, which the ResNet-18 backbone expects); ``return_raw=True`` adds the
uint8 RGB image as ``img_raw``.

Reproducibility: sample i of epoch e draws its augmentation from ``np.random.default_rng([seed, e, i])``
alone, so batches do not depend on the number of DataLoader workers. Call :meth:`PoseDataset.set_epoch`
before iterating an epoch (with ``persistent_workers=True`` the workers keep the epoch they started with).
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from datagen.bop.format import BopError, iter_split, load_keypoints
from datagen.geometry import project_points
from datagen.targets import vector_field

from ..config import AugmentConfig
from ..errors import InnovcnnError
from .augment import augment as augment_sample
from .augment import sample_zoom_affine

__all__ = ["DatasetError", "PoseDataset", "IMAGENET_MEAN", "IMAGENET_STD", "normalize_image", "jpeg_reduction",
           "read_image", "read_mask", "worker_init_fn"]

log = logging.getLogger(__name__)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
_NORM_SCALE = (1.0 / (255.0 * IMAGENET_STD)).astype(np.float32)
_NORM_BIAS = (-IMAGENET_MEAN / IMAGENET_STD).astype(np.float32)
_REDUCED_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                  8: cv2.IMREAD_REDUCED_COLOR_8}
_JPEG_SUFFIXES = (".jpg", ".jpeg")


class DatasetError(InnovcnnError):
    """The dataset cannot serve the request (missing split, object, file; inconsistent keypoints)."""


def _read_bytes(path: str, what: str) -> np.ndarray:
    try:
        with open(path, "rb") as fh:
            return np.frombuffer(fh.read(), np.uint8)
    except FileNotFoundError:
        raise DatasetError(f"{what} file not found: {path}") from None
    except OSError as exc:
        raise DatasetError(f"{what} file cannot be read: {path} ({exc.strerror})") from None


def _decode(path: str, what: str, flags: int) -> np.ndarray:
    """cv2.imdecode of a file's bytes; an empty, truncated or foreign file raises :class:`DatasetError`
    naming it (cv2 itself raises on an empty buffer and returns None on an undecodable one)."""
    buf = _read_bytes(path, what)
    if buf.size == 0:
        raise DatasetError(f"{what} file is empty (0 bytes): {path}")
    try:
        img = cv2.imdecode(buf, flags)
    except cv2.error:
        img = None
    if img is None:
        raise DatasetError(f"{what} file cannot be decoded: {path}")
    return img


def read_image(path: str, reduction: int = 1) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB (grayscale replicated). ``reduction`` in (1, 2, 4, 8)
    decodes a JPEG at that fraction of its size in the DCT domain (pixel u centred at source
    ``reduction * u + (reduction - 1) / 2``); other formats must use 1."""
    flags = _REDUCED_FLAGS[reduction] | cv2.IMREAD_IGNORE_ORIENTATION
    return cv2.cvtColor(_decode(path, "image", flags), cv2.COLOR_BGR2RGB)


def jpeg_reduction(path: str, src_hw: tuple[int, int], out_hw: tuple[int, int], ratio: float | None = None) -> int:
    """The factor (1, 2, 4, 8) a JPEG of source size ``src_hw`` going to ``out_hw`` is decoded at: the largest
    power of two dividing both sides and at most the source/output ratio (or ``ratio``); 1 for other files."""
    if not path.lower().endswith(_JPEG_SUFFIXES):
        return 1
    if ratio is None:
        ratio = min(src_hw[0] / out_hw[0], src_hw[1] / out_hw[1])
    f = 1
    while 2 * f <= min(ratio, 8) and src_hw[0] % (2 * f) == 0 and src_hw[1] % (2 * f) == 0:
        f *= 2
    return f


def read_mask(path: str) -> np.ndarray:
    """Decode a mask PNG to (H, W) uint8 (nonzero = object)."""
    return _decode(path, "mask", cv2.IMREAD_GRAYSCALE)


def _check_finite(split_dir: Path, rec, inst) -> None:
    """Refuse a non-finite pose or camera of a sample, naming the file, scene, image and instance (a NaN
    there would train to NaN weights or score as a silent miss)."""
    scene = split_dir / f"{rec.scene_id:06d}"
    if not np.all(np.isfinite(rec.K)):
        raise DatasetError(f"{scene / 'scene_camera.json'}: non-finite cam_K for image {rec.im_id}")
    for name, v in (("cam_R_m2c", inst.R_m2c), ("cam_t_m2c", inst.t_m2c)):
        if not np.all(np.isfinite(v)):
            raise DatasetError(f"{scene / 'scene_gt.json'}: non-finite {name} for image {rec.im_id} "
                               f"instance {inst.inst}")


def _check_listed(root: Path, splits: tuple, wanted: frozenset, have: set) -> None:
    """Refuse an image list that is empty or names an image the splits do not have."""
    if not wanted:
        raise DatasetError(f"{root}: the image list is empty (no image of {', '.join(splits)} selected)")
    missing = sorted(wanted - have)
    if missing:
        raise DatasetError(f"{root}: the image list names image {missing[0]}, which {', '.join(splits)} does "
                           f"not have ({len(missing)} such)")


class _Scan:
    """What indexing the splits collects: per sample kept, its files, pose, camera, 2D keypoints (None where
    the split has no ``scene_kpts.json``) and (split index, scene_id, im_id, inst); and over the splits, the
    object ids seen, every (split index, scene_id, im_id) and the number of instances below min_visib_fract."""

    def __init__(self) -> None:
        self.rgb: list[str] = []
        self.msk: list[str] = []
        self.Rs: list[np.ndarray] = []
        self.ts: list[np.ndarray] = []
        self.Ks: list[np.ndarray] = []
        self.kps: list[np.ndarray | None] = []
        self.where: list[tuple[int, int, int, int]] = []
        self.ids_seen: set[int] = set()
        self.images: set[tuple[int, int, int]] = set()   # every image of the splits, whatever it shows
        self.n_low = 0

    def add(self, si: int, rec, inst) -> None:
        self.rgb.append(str(rec.rgb))
        self.msk.append(str(inst.mask_visib))
        self.Rs.append(inst.R_m2c)
        self.ts.append(inst.t_m2c)
        self.Ks.append(rec.K)
        self.kps.append(None if inst.kpts_2d is None else np.asarray(inst.kpts_2d, np.float64))
        self.where.append((si, rec.scene_id, rec.im_id, inst.inst))


def _below_visib(split_dir: Path, rec, inst, min_visib: float) -> bool:
    """Whether an instance is less visible than ``min_visib``; refuse one without ``visib_fract``."""
    vf = inst.info.get("visib_fract")
    if vf is None:
        raise DatasetError(
            f"{split_dir / f'{rec.scene_id:06d}' / 'scene_gt_info.json'}: no visib_fract "
            f"for image {rec.im_id} instance {inst.inst} (needed by min_visib_fract)")
    return vf < min_visib


def _check_sample_files(rgb: list[str], msk: list[str]) -> None:
    """Refuse a missing image file, then a missing mask file (the first of each, in sample order)."""
    for p in rgb:
        if not os.path.isfile(p):
            raise DatasetError(f"image file not found: {p}")
    for p in msk:
        if not os.path.isfile(p):
            raise DatasetError(f"mask file not found: {p}")


def normalize_image(img: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 RGB -> (3, h, w) float32 ``(rgb / 255 - IMAGENET_MEAN) / IMAGENET_STD``."""
    out = np.empty((3,) + img.shape[:2], np.float32)
    for c, plane in enumerate(cv2.split(img)):  # contiguous planes: much faster than a strided transpose
        out[c] = plane
        out[c] *= _NORM_SCALE[c]
        out[c] += _NORM_BIAS[c]
    return out


def worker_init_fn(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: one OpenCV and one torch thread per worker (no oversubscription).
    Randomness does not depend on it: it comes from (seed, epoch, index)."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


class PoseDataset(Dataset):
    """Samples of one object from BOP splits, augmented, at the training resolution.

    Args:
        root: dataset folder (``keypoints.json``, ``<split>/<scene>/...``).
        splits: split folder names to index, in order (e.g. ``("train_render", "train_fuse")``, or a real
            BOP split such as LINEMOD's ``train``; without ``scene_kpts.json`` the 2D keypoints are the
            projections of ``keypoints.json`` with each instance's pose and K).
        obj_id: the BOP object id served.
        out_hw: (h, w) output size in pixels.
        augment: None for no augmentation (resize only).
        num_keypoints: expected K; a different count in the dataset is an error. None: the dataset's.
        seed: non-negative base seed of the augmentation.
        min_visib_fract: keep instances whose ``scene_gt_info.json`` ``visib_fract`` is at least this.
        return_raw: add ``img_raw`` (3, h, w) uint8 RGB to each sample.
        with_vertex: compute ``vertex`` here. False leaves it out, for a trainer that computes it per batch
            on its device with :func:`innovcnn.fields.vector_field_torch` (the 2K-channel float32 field is most of what
            DataLoader workers ship through shared memory: 1.4 MB a sample at 120x160, K = 9).
        reduced_decode: decode JPEGs at 1/2, 1/4 or 1/8 size where the output is that much smaller.
        check_files: verify at construction that every image and mask file exists.
        zoom: an :class:`innovcnn.config.ZoomConfig`; with ``prob`` > 0 (and augmentation on) that fraction
            of samples is a zoomed crop around the instance's visible box (the evaluation's second pass),
            decided and drawn from ``np.random.default_rng([seed, epoch, index, 1])``.
        keypoints: (K, 3) mm 3D keypoints to serve instead of ``keypoints.json``'s (which may then be absent):
            for a dataset trained or scored with another dataset's keypoints. Where the dataset's own
            ``keypoints.json`` differs from them, ``scene_kpts.json`` is ignored and every 2D keypoint is
            projected.
        image_ids: serve only the images with these ids (any scene), e.g. a LINEMOD ``train.txt`` split.

    A sample (dict of tensors):

    * ``img`` (3, h, w) float32 normalised RGB; ``img_raw`` (3, h, w) uint8 RGB with ``return_raw``;
    * ``mask`` (h, w) uint8 visible mask of the instance (0/1);
    * ``vertex`` (2K, h, w) float32 unit vectors to the keypoints inside the mask
      (:func:`datagen.targets.vector_field`; absent with ``with_vertex=False``);
    * ``kpts_2d`` (K, 2) float32 output pixels; ``kpts_3d`` (K, 3) float32 mm, model frame;
    * ``K`` (3, 3) float32: ``A @ K_source`` with A the 3x3 form of ``affine``;
    * ``affine`` (2, 3) float64, source -> output pixels (``kpts_2d = affine @ [x, y, 1]``), the affine the image
      was warped with (float64, so that ``affine @ K_source`` is the output camera to float64 precision);
    * ``R_m2c`` (3, 3), ``t_m2c`` (3,) mm float32, the unaugmented pose; ``obj_id``, ``index`` int64 scalars.

    ``K @ (R_m2c @ X + t_m2c)`` (divided by depth) equals ``kpts_2d`` exactly for every augmentation, because
    an affine of the image composes into K. Without rotation K stays a pinhole matrix (scale + principal
    point shift) and the pose is exact for the output image; with rotation K gets off-diagonal terms
    (PnP that reads only fx, fy, cx, cy does not accept it).
    """

    def __init__(self, root, splits=("train_render", "train_fuse"), obj_id: int = 1,
                 out_hw: tuple[int, int] = (120, 160), augment: AugmentConfig | None = None,
                 num_keypoints: int | None = None, seed: int = 0, min_visib_fract: float = 0.0,
                 return_raw: bool = False, reduced_decode: bool = True, check_files: bool = True,
                 with_vertex: bool = True, zoom=None, keypoints: np.ndarray | None = None,
                 image_ids=None):
        self.root = str(root)
        self._image_ids = None if image_ids is None else frozenset(int(i) for i in image_ids)
        self._keypoints = None if keypoints is None else np.asarray(keypoints, np.float64)
        self.splits = (splits,) if isinstance(splits, str) else tuple(splits)
        self.obj_id = int(obj_id)
        self.out_hw = (int(out_hw[0]), int(out_hw[1]))
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self.return_raw = bool(return_raw)
        self.with_vertex = bool(with_vertex)
        self.reduced_decode = bool(reduced_decode)
        self.zoom = zoom if zoom is not None and zoom.prob > 0 else None
        if self.seed < 0:
            raise DatasetError(f"seed must be >= 0, got {seed}")
        if min(self.out_hw) < 1:
            raise DatasetError(f"out_hw must be positive, got {out_hw}")
        root_p = Path(self.root)
        if not root_p.is_dir():
            raise DatasetError(f"{root_p}: dataset folder not found")
        if not self.splits:
            raise DatasetError(f"{root_p}: no split requested")

        self._index(root_p, float(min_visib_fract), bool(check_files), num_keypoints)
        log.info("%s: %d samples of object %d from %s", self.root, len(self), self.obj_id, ", ".join(self.splits))

    # ------------------------------------------------------------------------------------------- index

    def _index(self, root: Path, min_visib: float, check_files: bool, num_keypoints: int | None) -> None:
        present = sorted(p.name for p in root.iterdir() if p.is_dir())
        scan = _Scan()
        for si, split in enumerate(self.splits):
            self._scan_split(root, si, split, present, min_visib, scan)
        if self._image_ids is not None:
            _check_listed(root, self.splits, self._image_ids, {im for _, _, im in scan.images})
        if not scan.rgb:
            if self.obj_id in scan.ids_seen:
                raise DatasetError(f"{root}: no instance of object {self.obj_id} with visib_fract >= {min_visib} "
                                   f"in {', '.join(self.splits)} ({scan.n_low} below)")
            raise DatasetError(f"{root}: object {self.obj_id} not in {', '.join(self.splits)} "
                               f"(objects there: {sorted(scan.ids_seen)})")

        kp_file = root / "keypoints.json"
        own = self._set_keypoints(kp_file)     # False: scene_kpts.json holds other keypoints, project these
        self.num_keypoints = int(self.kpts_3d.shape[0])
        if num_keypoints is not None and int(num_keypoints) != self.num_keypoints:
            raise DatasetError(f"{kp_file}: object {self.obj_id} has {self.num_keypoints} keypoints, "
                               f"the config asks for {num_keypoints}")
        kps = self._keypoints_2d(root, scan, project_all=not own)
        if check_files:
            _check_sample_files(scan.rgb, scan.msk)
        # numpy arrays, not lists of objects: cheap to pickle into workers, no refcount copy-on-write
        self._rgb = np.array(scan.rgb)
        self._mask = np.array(scan.msk)
        self._R = np.stack(scan.Rs).astype(np.float64)
        self._t = np.stack(scan.ts).astype(np.float64)
        self._K = np.stack(scan.Ks).astype(np.float64)
        self._kpts = np.stack(kps).astype(np.float64)
        self._where = np.array(scan.where, np.int64)
        self.images = frozenset(scan.images)

    def _scan_split(self, root: Path, si: int, split: str, present: list[str], min_visib: float,
                    scan: _Scan) -> None:
        """Add the instances of the served object in split ``si`` (named ``split``) to ``scan``."""
        split_dir = root / split
        if not split_dir.is_dir():
            raise DatasetError(f"{root}: no split '{split}' (folders there: {present})")
        try:
            for rec in iter_split(split_dir):
                scan.images.add((si, rec.scene_id, rec.im_id))
                if self._image_ids is not None and rec.im_id not in self._image_ids:
                    continue
                for inst in rec.instances:
                    scan.ids_seen.add(inst.obj_id)
                    if inst.obj_id != self.obj_id:
                        continue
                    _check_finite(split_dir, rec, inst)
                    if min_visib > 0 and _below_visib(split_dir, rec, inst, min_visib):
                        scan.n_low += 1
                        continue
                    scan.add(si, rec, inst)
        except BopError as exc:
            raise DatasetError(str(exc)) from None

    def _set_keypoints(self, kp_file: Path) -> bool:
        """Set ``kpts_3d``: the given keypoints, else those of ``keypoints.json``. False where the given ones
        differ from the dataset's own (its ``scene_kpts.json`` then holds other keypoints' projections)."""
        own = None
        if kp_file.is_file() or self._keypoints is None:
            if not kp_file.is_file():
                raise DatasetError(f"{kp_file}: file not found (write it with `datagen keypoints`)")
            try:
                kpts_all = load_keypoints(kp_file)
            except (BopError, KeyError, ValueError, TypeError) as exc:
                raise DatasetError(f"{kp_file}: malformed ({exc})") from None
            if self._keypoints is None and self.obj_id not in kpts_all:
                raise DatasetError(f"{kp_file}: no keypoints for object {self.obj_id} "
                                   f"(objects there: {sorted(kpts_all)})")
            own = kpts_all.get(self.obj_id)
        if self._keypoints is None:
            self.kpts_3d = np.asarray(own, np.float64)
            return True
        self.kpts_3d = self._keypoints
        return not (own is None or np.shape(own) != self.kpts_3d.shape or not np.array_equal(own, self.kpts_3d))

    def _keypoints_2d(self, root: Path, scan: _Scan, project_all: bool) -> list[np.ndarray]:
        """The samples' 2D keypoints: those of ``scene_kpts.json``, else (or with ``project_all``) the projections
        of ``kpts_3d``; refuse a sample whose ``scene_kpts.json`` holds another number of keypoints."""
        out = []
        for j, k2 in enumerate(scan.kps):
            if project_all or k2 is None:  # a real BOP split, or other keypoints: project with the pose and K
                out.append(project_points(self.kpts_3d, scan.Rs[j], scan.ts[j], scan.Ks[j]))
            elif k2.shape != (self.num_keypoints, 2):
                si, scene, im, inst = scan.where[j]
                raise DatasetError(
                    f"{root / self.splits[si] / f'{scene:06d}' / 'scene_kpts.json'}: image {im} instance {inst} "
                    f"has {k2.shape[0]} keypoints, keypoints.json has {self.num_keypoints} for object {self.obj_id}")
            else:
                out.append(k2)
        return out

    # ------------------------------------------------------------------------------------------ access

    def __len__(self) -> int:
        return int(self._rgb.shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch`` (>= 0)."""
        if epoch < 0:
            raise DatasetError(f"epoch must be >= 0, got {epoch}")
        self.epoch = int(epoch)

    def info(self, index: int) -> dict:
        """Where sample ``index`` comes from: split, scene_id, im_id, inst (scene_gt order), file paths,
        and its unaugmented annotation: kpts_2d (K, 2) source px, K (3, 3), R_m2c (3, 3), t_m2c (3,) mm."""
        si, scene, im, inst = (int(v) for v in self._where[index])
        return {"split": self.splits[si], "scene_id": scene, "im_id": im, "inst": inst,
                "rgb": str(self._rgb[index]), "mask_visib": str(self._mask[index]),
                "kpts_2d": self._kpts[index].copy(), "K": self._K[index].copy(), "R_m2c": self._R[index].copy(),
                "t_m2c": self._t[index].copy()}

    def decode_reduction(self, path: str, src_hw: tuple[int, int], ratio: float | None = None) -> int:
        """The factor (1, 2, 4, 8) an image file of source size ``src_hw`` is decoded at: the largest power
        of two dividing both sides and at most the source/output ratio (or ``ratio``, the shrink of a
        zoomed crop); 1 for non-JPEG files."""
        if not self.reduced_decode:
            return 1
        return jpeg_reduction(path, src_hw, self.out_hw, ratio)

    def load(self, index: int, rng: np.random.Generator | None = None, epoch: int | None = None):
        """Decode and augment sample ``index`` (numpy): img (h, w, 3) uint8 RGB, mask (h, w) uint8,
        kpts_2d (K, 2) px, M (2, 3) source -> output. ``rng`` defaults to the (seed, epoch, index) stream,
        ``epoch`` to the one :meth:`set_epoch` chose."""
        epoch = self.epoch if epoch is None else int(epoch)
        if rng is None:
            rng = np.random.default_rng([self.seed, epoch, int(index)])
        rgb_file = str(self._rgb[index])
        mask = read_mask(str(self._mask[index]))
        M = None
        if self.zoom is not None and self.augment is not None and self.augment.enable:
            zr = np.random.default_rng([self.seed, epoch, int(index), 1])
            if zr.random() < self.zoom.prob:
                z = self.zoom
                M = sample_zoom_affine(mask, self.out_hw, zr, z.fill, z.fill_jitter, z.shift,
                                       self.augment.rotation_deg)
        if M is None:
            f = self.decode_reduction(rgb_file, mask.shape)
        else:
            f = self.decode_reduction(rgb_file, mask.shape, 1.0 / math.sqrt(abs(np.linalg.det(M[:2, :2]))))
        img = read_image(rgb_file, f)
        exp = (-(-mask.shape[0] // f), -(-mask.shape[1] // f))
        if img.shape[:2] != exp:
            raise DatasetError(f"image {rgb_file} is {img.shape[1] * f}x{img.shape[0] * f} px, its mask "
                               f"{self._mask[index]} is {mask.shape[1]}x{mask.shape[0]} px")
        return augment_sample(img, mask, self._kpts[index], rng, self.out_hw, self.augment, reduction=f, M=M)

    def __getitem__(self, index) -> dict:
        """Sample ``index`` of the current epoch, or of epoch e for a key ``(e, index)`` (what a persistent
        DataLoader's workers are given, see :class:`innovcnn.train.loader.BatchLoader`)."""
        epoch = self.epoch
        if isinstance(index, tuple):
            epoch, index = index
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range (dataset has {len(self)})")
        img, mask, kpts, M = self.load(index, epoch=epoch)
        A = np.vstack([M, [0.0, 0.0, 1.0]])
        out = {
            "img": torch.from_numpy(normalize_image(img)),
            "mask": torch.from_numpy(mask.astype(np.uint8)),
            "kpts_2d": torch.from_numpy(kpts.astype(np.float32)),
            "kpts_3d": torch.from_numpy(self.kpts_3d.astype(np.float32)),
            "K": torch.from_numpy((A @ self._K[index]).astype(np.float32)),
            "affine": torch.from_numpy(np.ascontiguousarray(M, np.float64)),
            "R_m2c": torch.from_numpy(self._R[index].astype(np.float32)),
            "t_m2c": torch.from_numpy(self._t[index].astype(np.float32)),
            "obj_id": torch.tensor(self.obj_id, dtype=torch.int64),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        if self.with_vertex:
            out["vertex"] = torch.from_numpy(vector_field(mask.astype(bool), kpts))
        if self.return_raw:
            out["img_raw"] = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
        return out

    def __repr__(self) -> str:
        return (f"PoseDataset(root={self.root!r}, splits={self.splits}, obj_id={self.obj_id}, "
                f"out_hw={self.out_hw}, samples={len(self)}, K={self.num_keypoints}, "
                f"augment={'on' if self.augment is not None and self.augment.enable else 'off'})")
