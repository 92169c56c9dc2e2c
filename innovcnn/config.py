"""innovcnn's sections of the pipeline file: ``pvnet``, ``innov`` and ``evaluate``.

Parsed with datagen's typed loader, so unknown keys and wrong types are errors naming the key and file.
Defaults follow the paper (Adam 1e-3 x 0.85 every 10 epochs down to 1e-5, batch 64, 50 epochs, a quarter of
640x480; T = 2 updates with alpha = 0.6 and gamma = 10 in training; alpha = 0.01 at test time).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from datagen.config import ConfigError, PipelineConfig, from_dict

from .augment import AugmentConfig

__all__ = ["PVNetTrainConfig", "InnovTrainConfig", "EvaluateConfig", "load_sections",
           "learning_rate"]


@dataclass
class PVNetTrainConfig:
    epochs: int = 50
    batch_size: int = 64
    lr: float = 1e-3
    lr_schedule: str = "paper"         # paper: x lr_gamma every lr_step epochs, floor lr_min; halve: x0.5 every 20
    lr_gamma: float = 0.85
    lr_step: int = 10
    lr_min: float = 1e-5
    height: int = 120                  # training resolution (a quarter of 640x480)
    width: int = 160
    splits: list = field(default_factory=lambda: ["train_render", "train_fuse"])
    objects: list = field(default_factory=list)   # object ids to train; empty: every object of the pipeline
    num_workers: int = 2
    val_every: int = 5                 # epochs; 0: never (validation is logged, never used to pick a model)
    val_images: int = 64
    max_steps: int = 0                 # stop after this many optimiser steps in all (0: epochs decide)
    device: str = "auto"               # auto | cpu | cuda
    amp: bool = True                   # mixed precision on CUDA
    backbone_weights: Optional[str] = None   # a torchvision resnet18 state_dict file (nothing is downloaded)
    seed: int = 0
    net_width: float = 1.0             # channel multiplier (1.0 is the paper's net; small only for CPU tests)
    log_every: int = 20                # steps between metrics.jsonl lines
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class InnovTrainConfig(PVNetTrainConfig):
    init: str = "pvnet"                # pvnet: X(0) from the frozen PVNet; gt_noise: true field of noisy keypoints
    noise: float = 0.01                # gt_noise: keypoint noise as a fraction of the image diagonal
    T: int = 2                         # updates per batch
    alpha: float = 0.6                 # training step size
    gamma: float = 10.0                # weight of L_state
    backprop: str = "each"             # each: one optimiser step per update; end: one per batch
    update: str = "predicted"          # predicted: X <- X - alpha F (detached); true: X <- X - alpha (X - X_gt)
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
    overlays: int = 8                  # overlay PNGs per object
    batch_size: int = 16
    device: str = "auto"
    ransac_hyp: int = 128
    ransac_rounds: int = 20
    inlier_thresh: float = 0.99
    pnp: str = "uncertainty"           # uncertainty | iterative | epnp
    seed: int = 0
    test_targets: Optional[str] = None  # BOP test_targets_bop19.json for real splits


def load_sections(cfg: PipelineConfig, where: str = "<pipeline>") -> tuple:
    """(PVNetTrainConfig, InnovTrainConfig, EvaluateConfig) from the pipeline's raw sections."""
    pv = from_dict(PVNetTrainConfig, cfg.pvnet, where, prefix="pvnet.")
    inn = from_dict(InnovTrainConfig, cfg.innov, where, prefix="innov.")
    ev = from_dict(EvaluateConfig, cfg.evaluate, where, prefix="evaluate.")
    for name, c in (("pvnet", pv), ("innov", inn)):
        if c.lr_schedule not in ("paper", "halve"):
            raise ConfigError(f"{where}: '{name}.lr_schedule' must be 'paper' or 'halve', got {c.lr_schedule!r}")
        if c.height % 8 or c.width % 8 or c.height <= 0 or c.width <= 0:
            raise ConfigError(f"{where}: '{name}.height' and '{name}.width' must be positive multiples of 8")
        if c.batch_size < 1 or c.epochs < 1:
            raise ConfigError(f"{where}: '{name}.batch_size' and '{name}.epochs' must be >= 1")
        if c.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"{where}: '{name}.device' must be auto, cpu or cuda, got {c.device!r}")
    for key, val, ok in (("innov.init", inn.init, ("pvnet", "gt_noise")), ("innov.backprop", inn.backprop, ("each", "end")),
                         ("innov.update", inn.update, ("predicted", "true")),
                         ("evaluate.pnp", ev.pnp, ("uncertainty", "iterative", "epnp"))):
        if val not in ok:
            raise ConfigError(f"{where}: '{key}' must be one of {', '.join(ok)}, got {val!r}")
    if inn.T < 1:
        raise ConfigError(f"{where}: 'innov.T' must be >= 1")
    return pv, inn, ev


def learning_rate(c: PVNetTrainConfig, epoch: int) -> float:
    """Learning rate of an epoch (0-based) under the configured schedule."""
    if c.lr_schedule == "halve":
        return c.lr * 0.5 ** (epoch // 20)
    return max(c.lr * c.lr_gamma ** (epoch // c.lr_step), c.lr_min)
