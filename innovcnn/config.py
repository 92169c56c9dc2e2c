"""innovcnn's sections of the pipeline file: ``pvnet``, ``innov`` and ``evaluate``.

Parsed with datagen's typed loader, so unknown keys and wrong types are errors naming the key and file; every
check of their values is made here, once per command (:func:`load_sections`, whose typed :class:`Sections` the
stages take).
Defaults: PVNet follows clean-pvnet (Adam 1e-3 halved every 20 epochs, batch 32, 240 epochs); the Innovation CNN
follows the paper (Adam 1e-3 x 0.85 every 10 epochs down to 1e-5, batch 64, 50 epochs; T = 2 updates with
alpha = 0.6 and gamma = 10); both at a quarter of 640x480; alpha = 0.01 at test time. With ``max_steps`` the
schedule is compressed into the step budget so that the learning rate reaches ``lr_min`` at the last step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

from datagen.config.pipeline import ConfigError, PipelineConfig, from_dict, resolve_path

__all__ = ["AugmentConfig", "PVNetTrainConfig", "InnovTrainConfig", "EvaluateConfig", "ZoomConfig", "Sections",
           "load_sections", "check_training", "min_visib", "learning_rate", "setting_path", "parse_train_sources"]


@dataclass
class AugmentConfig:
    """Augmentation settings (clean-pvnet's defaults, blur restated at the training resolution).

    enable: off means resize only (through the same affine).
    scale: [min, max] zoom factor about the object's centre.
    rotation_deg: in-plane rotation about the object's centre, uniform in [-rotation_deg, rotation_deg].
    crop: random crop offset (the object's centre lands anywhere in the output window, subject to
        ``min_visible``); off: the object stays where rotation and scale leave it.
    min_visible: fraction of the visible-mask pixels that must stay inside the output (crop only).
    brightness, contrast, saturation: factors drawn from [1 - v, 1 + v] (torchvision ``ColorJitter``).
    hue: shift drawn from [-hue, hue] in turns (0.5 = 180 degrees).
    blur_prob: chance of a Gaussian blur; blur_sigma: [min, max] sigma in output pixels.
    """
    enable: bool = True
    scale: list = field(default_factory=lambda: [0.8, 1.2])
    rotation_deg: float = 30.0
    crop: bool = True
    min_visible: float = 0.8
    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.05
    hue: float = 0.05
    blur_prob: float = 0.5
    blur_sigma: list = field(default_factory=lambda: [0.5, 1.0])

    def __post_init__(self):
        if len(self.scale) != 2 or not 0 < self.scale[0] <= self.scale[1]:
            raise ValueError(f"augment.scale must be [min, max] with 0 < min <= max, got {self.scale!r}")
        if not 0 <= self.rotation_deg <= 180:
            raise ValueError(f"augment.rotation_deg must be in [0, 180], got {self.rotation_deg!r}")
        if not 0 <= self.min_visible <= 1:
            raise ValueError(f"augment.min_visible must be in [0, 1], got {self.min_visible!r}")
        for key in ("brightness", "contrast", "saturation"):
            if getattr(self, key) < 0:
                raise ValueError(f"augment.{key} must be >= 0, got {getattr(self, key)!r}")
        if not 0 <= self.hue <= 0.5:
            raise ValueError(f"augment.hue must be in [0, 0.5], got {self.hue!r}")
        if not 0 <= self.blur_prob <= 1:
            raise ValueError(f"augment.blur_prob must be in [0, 1], got {self.blur_prob!r}")
        if len(self.blur_sigma) != 2 or not 0 < self.blur_sigma[0] <= self.blur_sigma[1]:
            raise ValueError(f"augment.blur_sigma must be [min, max] with 0 < min <= max, got {self.blur_sigma!r}")


@dataclass
class ZoomConfig:
    """The zoomed-in second pass: a crop around the object, scaled so that the object's box fills ``fill`` of
    the training size, then the same network again (trained on such crops with probability ``prob``).

    prob: fraction of training samples that are zoomed crops (0: off, one full-frame pass at test time).
    fill: the larger side of the object's visible box as a fraction of the output side it is matched to.
    fill_jitter: [min, max] factor on ``fill`` in training (the test-time box comes from a predicted mask).
    shift: crop-centre jitter in training, uniform in +- shift x the box size.
    """
    prob: float = 0.0
    fill: float = 0.7
    fill_jitter: list = field(default_factory=lambda: [0.8, 1.2])
    shift: float = 0.1


@dataclass
class PVNetTrainConfig:
    epochs: int = 240
    batch_size: int = 32
    lr: float = 1e-3
    # paper / step: x lr_gamma every lr_step epochs, floor lr_min; halve: x0.5 every lr_step epochs;
    # cosine: to lr_min over the run. With max_steps every schedule ends at lr_min at the last step.
    lr_schedule: Literal["paper", "step", "halve", "cosine"] = "halve"
    lr_gamma: float = 0.85
    lr_step: int = 20
    lr_min: float = 1e-5
    warmup_steps: int = 0              # linear warm-up from lr / 10 over this many steps
    height: int = 120                  # training resolution (a quarter of 640x480)
    width: int = 160
    splits: list = field(default_factory=lambda: ["train_render", "train_fuse"])
    # BOP splits to train on instead of `splits`: [{root, split, weight}]; root left out: the generated data
    train_sources: list = field(default_factory=list)
    objects: list = field(default_factory=list)   # object ids to train; empty: every object of the pipeline
    num_workers: int = 2               # loader processes per rank; -1: the cores per rank less one (at least 1)
    num_threads: int = 0               # intra-op threads of the run; 0: the cores per rank less num_workers (>= 1)
    prefetch: int = 1                  # num_workers 0: batches a loader thread prepares ahead (0: in the step)
    compile: bool = False              # torch.compile the net for the training steps (eager: false)
    val_every: int = 5                 # epochs; 0: never. Validation reads the `val` split (never `test`)
    val_every_steps: int = 0           # also validate every this many steps (0: off)
    val_images: int = 64
    val_pose: bool = True              # validation also votes, solves PnP and scores ADD(-S) (PVNet)
    max_steps: int = 0                 # stop after this many optimiser steps in all (0: epochs decide)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"   # autocast; losses and voting stay fp32
    channels_last: bool | None = None   # None: auto (on for CPU and CUDA)
    backbone_weights: str | None = None   # a torchvision resnet18 state_dict file, or imagenet (torch hub cache)
    seed: int = 0
    net_width: float = 1.0             # channel multiplier (1.0 is the paper's net; small only for CPU tests)
    log_every: int = 20                # steps between metrics.jsonl lines
    # under DDP (torchrun): global: batch_size is the global batch, each of the W ranks takes batch_size / W
    # (the single-device recipe); per_rank: each rank takes batch_size (global batch x W, 1/W of the steps per
    # epoch) and the learning rate is scaled by ddp_lr_scale: none, linear (x W) or sqrt (x sqrt W)
    ddp_batch: Literal["global", "per_rank"] = "global"
    ddp_lr_scale: Literal["none", "linear", "sqrt"] = "none"
    loss_beta: float = 1.0             # smooth-L1 transition of the field loss (0: L1)
    loss_norm: Literal["image", "batch"] = "image"   # image: per-image mask normalisation; batch: clean-pvnet
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    zoom: ZoomConfig = field(default_factory=ZoomConfig)


@dataclass
class InnovTrainConfig(PVNetTrainConfig):
    epochs: int = 50
    batch_size: int = 64
    lr_schedule: Literal["paper", "step", "halve", "cosine"] = "paper"
    lr_step: int = 10
    init: Literal["pvnet", "gt_noise"] = "pvnet"   # X(0) from the frozen PVNet, or the true field of noisy kpts
    noise: float = 0.01                # gt_noise: keypoint noise as a fraction of the image diagonal
    T: int = 2                         # updates per batch
    alpha: float = 0.6                 # training step size
    gamma: float = 10.0                # weight of L_state
    backprop: Literal["each", "end"] = "each"       # each: one optimiser step per update; end: one per batch
    update: Literal["predicted", "true"] = "predicted"   # X <- X - alpha F (detached), or X - alpha (X - X_gt)
    autoencoder: bool = True           # the estimate autoencoder (ablation: false)
    coord_channels: bool = False


@dataclass
class EvaluateConfig:
    split: str = "test"
    objects: list = field(default_factory=list)
    alpha: float = 0.01                # test-time step size (the paper's)
    t_max: int = 120
    tol: float = 1e-3                  # stop when the mean |F| over the mask falls below this
    record_every: int = 1              # per-iteration SD and ADD(-S) every this many iterations
    max_images: int = 0                # 0: all
    overlays: int = 8                  # overlay PNGs per object, of images drawn at random (seed)
    batch_size: int = 16
    device: Literal["auto", "cpu", "cuda"] = "auto"
    ransac_hyp: int = 128
    ransac_rounds: int = 20
    inlier_thresh: float = 0.99
    pnp: Literal["uncertainty", "iterative", "epnp"] = "uncertainty"
    seed: int = 0
    test_targets: str | None = None  # BOP test_targets_bop19.json for real splits
    data: dict | None = None        # {root, split}: the dataset scored (default: the generated one, `split`)
    min_visib_fract: float | None = None   # instances scored: visib_fract >= this (None: 0.1 with `data`, else 0)
    image_lists: dict = field(default_factory=dict)   # obj_id -> text file of the image ids scored (LINEMOD splits)
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"   # of the networks at test time
    zoom: bool = True                  # the zoomed second pass when the PVNet was trained with zoom.prob > 0


_SOURCE_KEYS = ("root", "split", "weight", "image_lists")


def setting_path(base_dir: str | Path, p: str) -> str:
    """A path from a pipeline file (``~`` expanded, relative to the file's folder ``base_dir``), resolved."""
    q = Path(p).expanduser()
    return str((q if q.is_absolute() else Path(base_dir) / q).resolve())


def parse_train_sources(raw, base_dir: str | Path, where: str, key: str) -> list[dict]:
    """Check a ``train_sources`` list from a pipeline file and resolve its roots against ``base_dir``.

    Returns plain dicts ``{root (absolute str or None), split, weight}`` (what the config holds).
    Raises ConfigError naming ``where`` and ``key[i].field``."""
    if raw in (None, []):
        return []
    if not isinstance(raw, list):
        raise ConfigError(f"{where}: '{key}' must be a list of {{root, split, weight}}, got {type(raw).__name__}")
    out = []
    for i, item in enumerate(raw):
        k = f"{key}[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(f"{where}: '{k}' must be a mapping {{root, split, weight}}, got {item!r}")
        extra = sorted(set(item) - set(_SOURCE_KEYS))
        if extra:
            raise ConfigError(f"{where}: '{k}': unknown key(s) {', '.join(map(str, extra))} "
                              f"(allowed: {', '.join(_SOURCE_KEYS)})")
        split = item.get("split")
        if not isinstance(split, str) or not split or "/" in split or split in (".", ".."):
            raise ConfigError(f"{where}: '{k}.split' must be the name of a split folder, got {split!r}")
        weight = item.get("weight", 1.0)
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight > 0 \
                or weight == float("inf"):
            raise ConfigError(f"{where}: '{k}.weight' must be a positive number, got {weight!r}")
        root = item.get("root")
        if root is not None:
            if not isinstance(root, str) or not root:
                raise ConfigError(f"{where}: '{k}.root' must be a folder path, got {root!r}")
            root = setting_path(base_dir, root)
        lists = item.get("image_lists") or {}
        if not isinstance(lists, dict) or any(isinstance(o, bool) or not str(o).isdigit() or not isinstance(f, str)
                                              for o, f in lists.items()):
            raise ConfigError(f"{where}: '{k}.image_lists' must map object ids to files, got {lists!r}")
        lists = {int(o): setting_path(base_dir, f) for o, f in lists.items()}
        out.append({"root": root, "split": split, "weight": float(weight),
                    **({"image_lists": lists} if lists else {})})
    return out


def _check_evaluate_data(ev: EvaluateConfig, base_dir: str, where: str) -> None:
    """Check ``evaluate.data``, ``min_visib_fract`` and ``image_lists``; resolve their paths against the
    pipeline file's folder (``data`` becomes {root: absolute path, split})."""
    if ev.data is not None:
        if not isinstance(ev.data, dict) or not isinstance(ev.data.get("root"), str) or \
                set(ev.data) - {"root", "split"}:
            raise ConfigError(f"{where}: 'evaluate.data' must be a mapping {{root, split}} with root a folder, "
                              f"got {ev.data!r}")
        split = ev.data.get("split", ev.split)
        if not isinstance(split, str) or not split or "/" in split:
            raise ConfigError(f"{where}: 'evaluate.data.split' must be a split folder name, got {split!r}")
        ev.data = {"root": setting_path(base_dir, ev.data["root"]), "split": split}
        ev.split = split
    if ev.min_visib_fract is not None and (isinstance(ev.min_visib_fract, bool) or
                                           not 0.0 <= float(ev.min_visib_fract) <= 1.0):
        raise ConfigError(f"{where}: 'evaluate.min_visib_fract' must be in [0, 1], got {ev.min_visib_fract!r}")
    if not isinstance(ev.image_lists, dict):
        raise ConfigError(f"{where}: 'evaluate.image_lists' must map object ids to files, got {ev.image_lists!r}")
    lists = {}
    for k, v in ev.image_lists.items():
        if isinstance(k, bool) or not str(k).isdigit() or not isinstance(v, str):
            raise ConfigError(f"{where}: 'evaluate.image_lists.{k}' must map an object id to a file, got {v!r}")
        lists[int(k)] = setting_path(base_dir, v)
    ev.image_lists = lists


def min_visib(ev: EvaluateConfig) -> float:
    """The visibility filter in force: ``min_visib_fract``, or 0.1 on a configured real set (``data``), as the
    BOP evaluation does, and 0 on the generated test split."""
    if ev.min_visib_fract is not None:
        return float(ev.min_visib_fract)
    return 0.1 if ev.data is not None else 0.0


class Sections(NamedTuple):
    """The pipeline's ``pvnet``, ``innov`` and ``evaluate`` sections, typed and checked (:func:`load_sections`)."""
    pvnet: PVNetTrainConfig
    innov: InnovTrainConfig
    evaluate: EvaluateConfig


def load_sections(cfg: PipelineConfig, where: str = "<pipeline>") -> Sections:
    """The pipeline's raw sections as typed configs, every value checked (naming the file ``where`` and the
    key) and every path resolved against the pipeline file's folder."""
    pv = from_dict(PVNetTrainConfig, cfg.pvnet, where, prefix="pvnet.")
    inn = from_dict(InnovTrainConfig, cfg.innov, where, prefix="innov.")
    ev = from_dict(EvaluateConfig, cfg.evaluate, where, prefix="evaluate.")
    _check_evaluate_data(ev, cfg.base_dir, where)
    if ev.test_targets:
        ev.test_targets = str(resolve_path(cfg, ev.test_targets))
    check_training(pv, "pvnet", cfg.base_dir, where)
    check_training(inn, "innov", cfg.base_dir, where)
    return Sections(pv, inn, ev)


def check_training(c: PVNetTrainConfig, name: str, base_dir: str, where: str) -> None:
    """Check the values of a training section ``name`` (``pvnet``, ``innov`` or an ablation variant of it) and
    resolve its ``train_sources``; a bad value is a :class:`ConfigError` naming ``where`` and the key."""
    c.train_sources = parse_train_sources(c.train_sources, base_dir, where, f"{name}.train_sources")
    if not 0 <= c.zoom.prob <= 1 or not 0 < c.zoom.fill <= 1 or c.zoom.shift < 0 or \
            len(c.zoom.fill_jitter) != 2 or not 0 < c.zoom.fill_jitter[0] <= c.zoom.fill_jitter[1]:
        raise ConfigError(f"{where}: '{name}.zoom' needs prob in [0, 1], fill in (0, 1], shift >= 0 and "
                          f"fill_jitter [min, max] with 0 < min <= max")
    if c.prefetch < 0:
        raise ConfigError(f"{where}: '{name}.prefetch' must be >= 0 (batches loaded ahead by a thread)")
    if c.num_threads < 0:
        raise ConfigError(f"{where}: '{name}.num_threads' must be >= 0 (0: the cores less the loader's workers)")
    if c.num_workers < -1:
        raise ConfigError(f"{where}: '{name}.num_workers' must be >= 0, or -1 for the cores per rank less one")
    if not c.loss_beta >= 0:
        raise ConfigError(f"{where}: '{name}.loss_beta' must be >= 0, got {c.loss_beta!r}")
    if c.lr_min <= 0 or c.lr_min > c.lr or c.warmup_steps < 0:
        raise ConfigError(f"{where}: '{name}.lr_min' must be in (0, lr] and '{name}.warmup_steps' >= 0")
    if c.height % 8 or c.width % 8 or c.height <= 0 or c.width <= 0:
        raise ConfigError(f"{where}: '{name}.height' and '{name}.width' must be positive multiples of 8")
    if c.batch_size < 1 or c.epochs < 1:
        raise ConfigError(f"{where}: '{name}.batch_size' and '{name}.epochs' must be >= 1")
    if isinstance(c, InnovTrainConfig) and c.T < 1:
        raise ConfigError(f"{where}: '{name}.T' must be >= 1")


def learning_rate(c: PVNetTrainConfig, epoch: int, step: int = 0, steps_per_epoch: int = 1) -> float:
    """Learning rate of optimiser step ``step`` (0-based, in epoch ``epoch``) under the configured schedule.

    Without ``max_steps``: paper / step multiply by ``lr_gamma`` every ``lr_step`` epochs down to ``lr_min``;
    halve by 0.5 every ``lr_step`` epochs (floor ``lr_min``); cosine anneals from ``lr`` to ``lr_min`` over
    ``epochs * steps_per_epoch`` steps. With ``max_steps``, the run is the budget: the step schedules drop
    ``n`` times at evenly spaced steps, ``n`` the number of drops from ``lr`` to ``lr_min``, so that the last
    segment runs at ``lr_min``; cosine reaches ``lr_min`` at the last step. ``warmup_steps`` ramp linearly
    from ``lr / 10`` first."""
    gamma = 0.5 if c.lr_schedule == "halve" else c.lr_gamma
    total = c.max_steps or max(c.epochs * steps_per_epoch, 1)
    p = min(max(step, 0) / max(total - 1, 1), 1.0)           # progress through the run, 0 .. 1
    if c.lr_schedule == "cosine":
        lr = c.lr_min + (c.lr - c.lr_min) * 0.5 * (1.0 + math.cos(math.pi * p))
    elif c.max_steps:
        drops = max(1, math.ceil(math.log(c.lr_min / c.lr) / math.log(gamma))) if gamma < 1 else 0
        k = min(int(p * (drops + 1)), drops)
        lr = max(c.lr * gamma ** k, c.lr_min)
    else:
        lr = max(c.lr * gamma ** (epoch // c.lr_step), c.lr_min)
    if c.warmup_steps and step < c.warmup_steps:
        lr = max(lr * (0.1 + 0.9 * step / c.warmup_steps), min(c.lr_min, c.lr / 10))
    return lr
