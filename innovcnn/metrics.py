"""Pose and state metrics: ADD, ADD-S, 2D projection, State Distance, symmetry and unit checks.

Conventions (docs/design.md, "Units and frames"; "Poses and keypoints"): model points ``pts`` (N, 3) in mm in
the model frame; poses map model to camera, x_cam = R @ X + t, R (3, 3), t (3,) or BOP's (3, 1), mm; ``K`` the
3x3 camera matrix, pixels. Argument order follows bop_toolkit's ``pose_error`` (R_est, t_est, R_gt, t_gt, [K,]
pts).
A non-finite estimated pose (a failed PnP) scores ``inf``, which every ``*_correct`` helper counts as wrong.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from datagen.geometry import project_points

from .errors import InnovcnnError

log = logging.getLogger(__name__)

__all__ = [
    "add", "adds", "proj", "add_s_auto", "add_correct", "proj_correct", "state_distance", "is_symmetric",
    "check_units", "UnitsError",
]

# check_units: bounds on (bounding-box diagonal of pts) / diameter, whose true value lies in [1, sqrt(3)],
# and on |t| / diameter, a few diameters to a few hundred in practice; a mm/m slip moves either by 1000x.
EXTENT_RATIO = (0.1, 10.0)
DISTANCE_RATIO = (0.05, 300.0)


class UnitsError(InnovcnnError):
    """Model points, translation and diameter disagree in units (e.g. a metre mesh with mm poses)."""


def _pose(R, t, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.size != 3:
        raise ValueError(f"{name}: R must be (3, 3) and t have 3 elements, got {R.shape} and {t.shape}")
    return R, t.reshape(3)


def _points(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"pts must be (N, 3) with N >= 1, got shape {pts.shape}")
    return pts


def _transform(pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return pts @ R.T + t


def _finite(R: np.ndarray, t: np.ndarray) -> bool:
    return bool(np.isfinite(R).all() and np.isfinite(t).all())


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD: mean distance between the model points under the estimated and the true pose, mm."""
    R_est, t_est = _pose(R_est, t_est, "estimate")
    R_gt, t_gt = _pose(R_gt, t_gt, "ground truth")
    pts = _points(pts)
    if not _finite(R_est, t_est):
        return math.inf
    return float(np.linalg.norm(_transform(pts, R_est, t_est) - _transform(pts, R_gt, t_gt), axis=1).mean())


def adds(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S: mean over the true-pose points of the distance to the nearest estimated-pose point, mm.

    As bop_toolkit: a cKDTree over the estimated-pose points, queried with the ground-truth-pose points.
    """
    R_est, t_est = _pose(R_est, t_est, "estimate")
    R_gt, t_gt = _pose(R_gt, t_gt, "ground truth")
    pts = _points(pts)
    if not _finite(R_est, t_est):
        return math.inf
    dist, _ = cKDTree(_transform(pts, R_est, t_est)).query(_transform(pts, R_gt, t_gt), k=1)
    return float(dist.mean())


def proj(R_est, t_est, R_gt, t_gt, K, pts) -> float:
    """2D projection error: mean pixel distance between the model points projected with both poses."""
    R_est, t_est = _pose(R_est, t_est, "estimate")
    R_gt, t_gt = _pose(R_gt, t_gt, "ground truth")
    pts = _points(pts)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    if not _finite(R_est, t_est):
        return math.inf

    return float(np.linalg.norm(project_points(pts, R_est, t_est, K) - project_points(pts, R_gt, t_gt, K),
                                axis=1).mean())


def add_s_auto(R_est, t_est, R_gt, t_gt, pts, symmetric: bool) -> float:
    """ADD-S for a symmetric object, ADD otherwise (``symmetric`` from :func:`is_symmetric`), mm."""
    return (adds if symmetric else add)(R_est, t_est, R_gt, t_gt, pts)


def add_correct(err, diameter: float, frac: float = 0.1):
    """ADD(-S) < frac * diameter (same units as err). Scalar in, bool out; array in, bool array out."""
    if not (np.isfinite(diameter) and diameter > 0):
        raise ValueError(f"diameter must be a positive number, got {diameter}")
    out = np.asarray(err, dtype=np.float64) < frac * diameter
    return bool(out) if out.ndim == 0 else out


def proj_correct(err, px: float = 5.0):
    """2D projection error < px pixels. Scalar in, bool out; array in, bool array out."""
    out = np.asarray(err, dtype=np.float64) < px
    return bool(out) if out.ndim == 0 else out


def state_distance(X_est, X_gt, mask):
    """State Distance: SD = (1/s) sum over the s mask pixels of ||X_est - X_gt||^2 over all 2K channels.

    Args:
        X_est, X_gt: (2K, H, W) or (B, 2K, H, W) vector-field states, numpy or torch.
        mask: (H, W) or (B, H, W), nonzero inside (the mask the state lives on).
    Returns:
        float (or (B,) ndarray) for numpy inputs; a torch tensor (0-d or (B,)) if any input is a tensor,
        on that tensor's device. NaN for an empty mask.
    """
    torch = _torch_if_any(X_est, X_gt, mask)
    if torch is not None:
        ref = next(a for a in (X_est, X_gt, mask) if isinstance(a, torch.Tensor))
        X_est, X_gt = (torch.as_tensor(a, device=ref.device) for a in (X_est, X_gt))
        dtype = torch.promote_types(torch.promote_types(X_est.dtype, X_gt.dtype), torch.float32)
        X_est, X_gt = X_est.to(dtype), X_gt.to(dtype)
        mask = torch.as_tensor(mask, device=ref.device) != 0
    else:
        X_est, X_gt = np.asarray(X_est, dtype=np.float64), np.asarray(X_gt, dtype=np.float64)
        mask = np.asarray(mask) != 0
    expected_mask = (*X_est.shape[:-3], *X_est.shape[-2:])
    if X_est.shape != X_gt.shape or X_est.ndim not in (3, 4) or tuple(mask.shape) != expected_mask:
        raise ValueError(f"state_distance: X (B?, 2K, H, W) and mask (B?, H, W) must agree, got "
                         f"{tuple(X_est.shape)}, {tuple(X_gt.shape)}, {tuple(mask.shape)}")
    sq = ((X_est - X_gt) ** 2).sum(-3)  # (B?, H, W)
    if torch is not None:
        sq = torch.where(mask, sq, torch.zeros_like(sq))
        return sq.sum((-2, -1)) / mask.sum((-2, -1)).to(sq.dtype)
    s = mask.sum((-2, -1)).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(mask, sq, 0.0).sum((-2, -1)) / s
    return float(out) if np.ndim(out) == 0 else out


def _torch_if_any(*arrays):
    import sys

    torch = sys.modules.get("torch")  # only a tensor's presence makes this path; never imports torch
    if torch is not None and any(isinstance(a, torch.Tensor) for a in arrays):
        return torch
    return None


def is_symmetric(models_info_entry: Mapping[str, Any]) -> bool:
    """True if a BOP ``models_info.json`` entry lists any discrete or continuous symmetry.

    ``symmetries_discrete``: list of 4x4 model-frame transforms, row-major, 16 numbers (mm);
    ``symmetries_continuous``: list of {"axis": [3], "offset": [3]}. Missing keys mean none.
    """
    if not isinstance(models_info_entry, Mapping):
        raise ValueError(f"models_info entry must be a mapping, got {type(models_info_entry).__name__}")
    disc = models_info_entry.get("symmetries_discrete", [])
    cont = models_info_entry.get("symmetries_continuous", [])
    if not isinstance(disc, (list, tuple)):
        raise ValueError(f"models_info key 'symmetries_discrete' must be a list, got {disc!r}")
    if not isinstance(cont, (list, tuple)):
        raise ValueError(f"models_info key 'symmetries_continuous' must be a list, got {cont!r}")
    for s in disc:
        if np.asarray(s, dtype=np.float64).size != 16:
            raise ValueError(f"models_info 'symmetries_discrete' entries must have 16 numbers (4x4), got {s!r}")
    for s in cont:
        if not isinstance(s, Mapping) or np.asarray(s.get("axis", []), dtype=np.float64).size != 3:
            raise ValueError(f"models_info 'symmetries_continuous' entries need a 3-vector 'axis', got {s!r}")
    return len(disc) > 0 or len(cont) > 0


def check_units(pts, t: np.ndarray | list | None, diameter: float) -> None:
    """Raise :class:`UnitsError` when model points, translation(s) and diameter obviously disagree in units.

    Catches the classic ADD = 0 bug (a metre mesh scored against mm poses, or a mm diameter against a metre
    mesh). Checks the bounding-box diagonal of ``pts`` against ``diameter`` (ratio within EXTENT_RATIO) and
    each |t| against ``diameter`` (ratio within DISTANCE_RATIO).

    Args:
        pts: (N, 3) model points. t: (3,), (3, 1) or (M, 3) translations, or None. diameter: model diameter.
    """
    pts = _points(pts)
    if not (np.isfinite(diameter) and diameter > 0):
        raise UnitsError(f"diameter must be a positive number, got {diameter}")
    if not np.isfinite(pts).all():
        raise UnitsError("model points contain non-finite values")
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    ratio = extent / diameter
    if not EXTENT_RATIO[0] <= ratio <= EXTENT_RATIO[1]:
        raise UnitsError(f"model points span {extent:.4g} but the diameter is {diameter:.4g} (ratio {ratio:.3g}): "
                         f"units disagree (BOP models and models_info are in mm)")
    if t is None:
        return
    t = np.asarray(t, dtype=np.float64)
    t = t.reshape(1, 3) if t.size == 3 else t.reshape(-1, 3)
    dist = np.linalg.norm(t, axis=1)
    bad = ~np.isfinite(dist) | (dist < DISTANCE_RATIO[0] * diameter) | (dist > DISTANCE_RATIO[1] * diameter)
    if bad.any():
        d = float(dist[np.argmax(bad)])
        raise UnitsError(f"translation |t| = {d:.4g} is {d / diameter:.3g} diameters (diameter {diameter:.4g}): "
                         f"units of t and the model disagree (BOP poses are in mm)")
