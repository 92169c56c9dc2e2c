"""Training data from several BOP splits, mixed by weight, and the object's keypoints when a dataset has none.

A source is one split of one BOP dataset, ``{root, split, weight}`` (``pvnet.train_sources``,
``innov.train_sources``); ``root`` left out is the pipeline's generated dataset. Any BOP dataset is read as it
comes: JPG or PNG rgb, per-image K from ``scene_camera.json``, ``mask_visib/``, models in ``models/`` or
``models_eval/``, several instances of one object per image. Without ``scene_kpts.json`` the 2D keypoints are
the projections of the 3D keypoints with each instance's pose and K.

One set of 3D keypoints serves every source (the network votes for one set): the first of the generated
dataset's ``keypoints.json`` and the sources' own that has the object; otherwise the project's FPS on the first
source's model, exactly as ``datagen keypoints`` computes it. A source whose own ``keypoints.json`` differs from
that set (or has none) gets its 2D keypoints by projection, never from its ``scene_kpts.json``.

Sampling: an epoch is as many samples as the sources hold together, drawn with replacement so that source s
supplies w_s / sum(w) of them on average (uniformly within a source).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.bop import format as bop

from ..errors import InnovcnnError
from .dataset import DatasetError, PoseDataset
from .selection import read_image_list

log = logging.getLogger(__name__)

__all__ = ["TrainSource", "MixedDataset", "models_dir", "check_source", "resolve_keypoints", "write_keypoints_json",
           "training_sources"]


@dataclass(frozen=True)
class TrainSource:
    """One training split: ``root`` the dataset folder (None: the pipeline's generated dataset), ``split`` the
    split folder's name, ``weight`` (> 0) its share of the samples, ``image_lists`` per object a file of the
    image ids to use (:func:`innovcnn.data.selection.read_image_list`)."""
    root: str | None
    split: str
    weight: float = 1.0
    image_lists: dict | None = None     # obj_id -> text file of the image ids to use (LINEMOD train.txt)

    def folder(self, default_root: str | Path) -> Path:
        return Path(self.root) if self.root is not None else Path(default_root)


def models_dir(root: str | Path, prefer: tuple[str, ...] = ("models", "models_eval")) -> Path | None:
    """The first folder of ``prefer`` under ``root`` that holds ``models_info.json``, or None."""
    for name in prefer:
        d = Path(root) / name
        if (d / "models_info.json").is_file():
            return d
    return None


def check_source(root: Path, split: str, what: str) -> None:
    """One-line DatasetError unless ``root`` is a BOP dataset (a models folder with ``models_info.json``) that
    has the split folder ``split``; ``what`` names the source in the message."""
    if not root.is_dir():
        raise DatasetError(f"{what}: {root}: dataset folder not found")
    if models_dir(root) is None:
        raise DatasetError(f"{what}: {root}: not a BOP dataset (no models/ or models_eval/ with models_info.json)")
    if not (root / split).is_dir():
        present = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise DatasetError(f"{what}: {root}: no split '{split}' (folders there: {present})")


def _own_keypoints(root: Path, obj_id: int) -> np.ndarray | None:
    f = root / "keypoints.json"
    if not f.is_file():
        return None
    try:
        kp = bop.load_keypoints(f)
    except (bop.BopError, KeyError, ValueError, TypeError) as exc:
        raise DatasetError(f"{f}: malformed ({exc})") from None
    return None if obj_id not in kp else np.asarray(kp[obj_id], np.float64)


def resolve_keypoints(roots: list[Path], obj_id: int, num_fps: int = 8, include_center: bool = True
                      ) -> tuple[np.ndarray, str]:
    """The (K, 3) keypoints (mm, model frame) of ``obj_id`` for training on ``roots`` (in order), and where they
    come from: the first ``keypoints.json`` with the object, else FPS on the first root's model
    (``models/obj_XXXXXX.ply``, else ``models_eval/``)."""
    for r in roots:
        kp = _own_keypoints(r, obj_id)
        if kp is not None:
            return kp, str(r / "keypoints.json")
    from datagen.keypoints import object_keypoints
    from datagen.models.mesh import MeshError, load_mesh
    root = roots[0]
    for name in ("models", "models_eval"):
        ply = root / name / f"obj_{obj_id:06d}.ply"
        if ply.is_file():
            try:
                mesh = load_mesh(ply, units="mm")
            except (MeshError, OSError, ValueError) as exc:
                raise DatasetError(f"{ply}: cannot read the model ({exc})") from None
            return object_keypoints(mesh.vertices, num_fps, include_center), f"FPS of {ply}"
    md = models_dir(root)
    have = sorted(int(p.stem[4:]) for p in md.glob("obj_*.ply") if p.stem[4:].isdigit()) if md else []
    raise DatasetError(f"{root}: no model of object {obj_id} (obj_{obj_id:06d}.ply in models/ or models_eval/; "
                       f"objects there: {have})")


def write_keypoints_json(path: Path, obj_id: int, kpts: np.ndarray, include_center: bool) -> None:
    """``keypoints.json`` (the format ``datagen keypoints`` writes) of one object, written atomically."""
    k = np.asarray(kpts, np.float64)
    fps, center = (k[:-1], k[-1]) if include_center else (k, None)
    bop.write_json_atomic(path, {int(obj_id): {"fps": [[float(v) for v in r] for r in fps],
                                               "center": None if center is None else [float(v) for v in center],
                                               "units": "mm"}})


class MixedDataset:
    """Samples of one object from several :class:`PoseDataset` parts, with per-sample sampling weights.

    ``parts[p][(epoch, j)]`` is served as ``self[(epoch, offset_p + j)]``; :attr:`probabilities` (n,) sums to 1
    and gives part p the share ``weights[p] / sum(weights)``. Every part must have the same keypoints."""

    def __init__(self, parts: list[PoseDataset], weights: list[float], names: list[str] | None = None):
        if not parts or len(parts) != len(weights):
            raise DatasetError("MixedDataset: one weight per part, at least one part")
        self.parts = list(parts)
        self.names = list(names or [p.root for p in parts])
        self.kpts_3d = parts[0].kpts_3d
        self.num_keypoints = parts[0].num_keypoints
        for p, name in zip(parts[1:], self.names[1:]):
            if p.kpts_3d.shape != self.kpts_3d.shape or not np.allclose(p.kpts_3d, self.kpts_3d):
                raise DatasetError(f"{name}: other keypoints than {self.names[0]}")
        sizes = np.array([len(p) for p in parts], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        w = np.asarray(weights, np.float64) / float(np.sum(weights))
        self.probabilities = np.repeat(w / sizes, sizes)
        self.probabilities /= self.probabilities.sum()
        self.epoch = 0

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def set_epoch(self, epoch: int) -> None:
        for p in self.parts:
            p.set_epoch(epoch)
        self.epoch = int(epoch)

    def locate(self, index: int) -> tuple[int, int]:
        """(part, index within the part) of a global index."""
        p = int(np.searchsorted(self.offsets, index, side="right") - 1)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        return p, int(index - self.offsets[p])

    def __getitem__(self, key):
        epoch, index = key if isinstance(key, tuple) else (self.epoch, key)
        p, j = self.locate(int(index))
        return self.parts[p][(epoch, j)]

    def info(self, index: int) -> dict:
        p, j = self.locate(int(index))
        return {**self.parts[p].info(j), "source": self.names[p]}


def training_sources(data_root: str | Path, obj_id: int, tc, run_folder: Path, fps: tuple[int, bool] = (8, True),
                     write: bool = True) -> tuple[MixedDataset, dict]:
    """The training samples of ``tc.train_sources`` for ``obj_id``: one :class:`PoseDataset` per source (the
    augmentation of ``tc``, seed ``tc.seed + i`` for source i), mixed by weight, all with one set of
    keypoints (:func:`resolve_keypoints` over the generated data and the sources, in order). With ``write``,
    the keypoints go to ``run_folder/keypoints.json``, never into a source dataset.

    Returns (dataset, note) with note ``{"sources": [{root, split, weight, samples}], "keypoints": origin}``.
    Raises DatasetError (one line naming the source) for a missing or non-BOP root, a missing split, or an
    object a source does not have."""
    srcs = [TrainSource(**d) for d in tc.train_sources]
    roots = []
    for i, s in enumerate(srcs):
        r = s.folder(data_root)
        check_source(r, s.split, f"train_sources[{i}]")
        roots.append(r)
    order = [Path(data_root)] + [r for r in roots if r != Path(data_root)]
    order = [r for r in order if r.is_dir()]
    kpts, origin = resolve_keypoints(order, obj_id, *fps)
    aug = tc.augment if tc.augment.enable else None
    parts = []
    for i, (s, r) in enumerate(zip(srcs, roots)):
        lst = (s.image_lists or {}).get(obj_id)
        try:
            ids = None
            if lst is not None:
                ids = read_image_list(lst)
            parts.append(PoseDataset(r, splits=(s.split,), obj_id=obj_id, out_hw=(tc.height, tc.width),
                                     augment=aug, seed=tc.seed + i, with_vertex=False, zoom=tc.zoom,
                                     keypoints=kpts, image_ids=ids))
        except (DatasetError, InnovcnnError) as exc:
            listed = f", image list {lst}" if lst is not None else ""
            raise DatasetError(f"train_sources[{i}] ({r}, {s.split}{listed}): {exc}") from None
    names = [f"{r}/{s.split}" for s, r in zip(srcs, roots)]
    ds = MixedDataset(parts, [s.weight for s in srcs], names)
    if write:
        run_folder.mkdir(parents=True, exist_ok=True)
        write_keypoints_json(run_folder / "keypoints.json", obj_id, kpts, bool(fps[1]))
    note = {"sources": [{"root": str(r), "split": s.split, "weight": s.weight, "samples": len(p)}
                        for s, r, p in zip(srcs, roots, parts)], "keypoints": origin}
    log.info("object %d: %d samples from %s; keypoints: %s", obj_id, len(ds),
             ", ".join(f"{n} (weight {s.weight:g}, {len(p)})" for n, s, p in zip(names, srcs, parts)), origin)
    return ds, note
