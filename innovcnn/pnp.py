"""Pose from 2D-3D keypoint correspondences: EPnP, then uncertainty-weighted Levenberg-Marquardt (PVNet).

Convention: ``kpts_3d`` in the model frame, mm; ``kpts_2d`` in pixels (x = column, y = row, pixel centres
at integer coordinates, as cv2.projectPoints); ``K`` the 3x3 camera matrix. The pose maps model to camera:
x_cam = R_m2c @ X + t_m2c, projected as K @ x_cam / z. No lens distortion.

``method``:
- ``"uncertainty"`` (default): EPnP start, then LM (scipy.optimize.least_squares, method="lm") on the
  reprojection residuals, each keypoint's residual whitened by its inverse covariance (r^T cov^-1 r);
  with ``cov=None`` plain LM on the pixel residuals;
- ``"iterative"``: EPnP start, then OpenCV's SOLVEPNP_ITERATIVE (LM on pixel residuals; cov ignored);
- ``"epnp"``: EPnP alone.
The LM rotation is a Rodrigues vector w relative to the EPnP rotation, R = exp([w]x) @ R_epnp, so it stays far
from the |w| = pi wrap. Keypoints with a non-finite coordinate (or, when ``cov`` is given, a non-finite or
not positive-definite covariance) are left out; fewer than 4 left raises :class:`PnPError`.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from datagen.geometry import project_points

from .errors import InnovcnnError

log = logging.getLogger(__name__)

__all__ = ["PnPError", "solve_pnp", "METHODS"]

METHODS = ("uncertainty", "iterative", "epnp")
MIN_POINTS = 4


class PnPError(InnovcnnError):
    """No pose can be computed (too few usable keypoints, or the solver failed); score as a failure."""


def _usable(kpts_3d, kpts_2d, cov):
    ok = np.isfinite(kpts_3d).all(1) & np.isfinite(kpts_2d).all(1)
    if cov is not None:
        fin = np.isfinite(cov).all((1, 2))
        sym = np.zeros(len(cov), bool)
        c = cov[fin]
        sym[fin] = np.abs(c - c.transpose(0, 2, 1)).max((1, 2)) <= 1e-9 * (1 + np.abs(c).max((1, 2)))
        pd = np.zeros(len(cov), bool)
        pd[fin & sym] = np.linalg.eigvalsh(cov[fin & sym]).min(1) > 0
        ok &= fin & sym & pd
    return ok


def _epnp(X: np.ndarray, x: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EPnP; SQPnP where EPnP fails or puts points behind the camera. Returns rvec (3,), tvec (3,)."""
    for flag in (cv2.SOLVEPNP_EPNP, cv2.SOLVEPNP_SQPNP):
        try:
            ok, rvec, tvec = cv2.solvePnP(X, x, K, None, flags=flag)
        except cv2.error as exc:  # degenerate configurations
            log.debug("cv2.solvePnP flag %d failed: %s", flag, exc)
            continue
        if ok and np.isfinite(rvec).all() and np.isfinite(tvec).all():
            rvec, tvec = rvec.reshape(3), tvec.reshape(3)
            R, _ = cv2.Rodrigues(rvec)
            if np.all((X @ R.T + tvec)[:, 2] > 0):
                return rvec, tvec
    raise PnPError(f"EPnP and SQPnP found no pose with the {len(X)} keypoints in front of the camera")


def _whitening(cov: np.ndarray) -> np.ndarray:
    """(N, 2, 2) covariances -> (N, 2, 2) W with W^T W = cov^-1, so |W r|^2 = r^T cov^-1 r."""
    L = np.linalg.cholesky(np.linalg.inv(cov))  # cov^-1 = L L^T
    return L.transpose(0, 2, 1)


def solve_pnp(
    kpts_3d: np.ndarray,
    kpts_2d: np.ndarray,
    K: np.ndarray,
    cov: np.ndarray | None = None,
    method: str = "uncertainty",
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of the model from keypoint correspondences.

    Args:
        kpts_3d: (N, 3) model keypoints, mm, model frame.
        kpts_2d: (N, 2) detected keypoints, pixels; NaN rows are left out.
        K: (3, 3) camera matrix.
        cov: (N, 2, 2) px^2 keypoint covariances (e.g. from innovcnn.voting.ransac_voting), or None.
        method: "uncertainty" | "iterative" | "epnp" (module docstring).
    Returns:
        R_m2c (3, 3) float64 rotation, t_m2c (3,) float64 mm.
    Raises:
        PnPError: fewer than 4 usable keypoints, or no pose found.
        ValueError: bad shapes or method.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    X = np.asarray(kpts_3d, dtype=np.float64)
    x = np.asarray(kpts_2d, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or x.shape != (len(X), 2):
        raise ValueError(f"kpts_3d must be (N, 3) and kpts_2d (N, 2), got {X.shape} and {x.shape}")
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite (3, 3) camera matrix, got shape {K.shape}")
    C = None
    if cov is not None:
        C = np.asarray(cov, dtype=np.float64)
        if C.shape != (len(X), 2, 2):
            raise ValueError(f"cov must be (N={len(X)}, 2, 2), got {C.shape}")
    ok = _usable(X, x, C)
    if ok.sum() < MIN_POINTS:
        raise PnPError(f"PnP needs at least {MIN_POINTS} usable keypoints, got {int(ok.sum())} of {len(X)}")
    X, x = X[ok], x[ok]
    C = None if C is None else C[ok]

    rvec, tvec = _epnp(X, x, K)
    if method == "epnp":
        return cv2.Rodrigues(rvec)[0], tvec
    if method == "iterative":
        done, rvec, tvec = cv2.solvePnP(X, x, K, None, rvec.reshape(3, 1).copy(), tvec.reshape(3, 1).copy(),
                                        useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not done:
            raise PnPError("cv2.solvePnP(SOLVEPNP_ITERATIVE) failed")
        return cv2.Rodrigues(rvec)[0], tvec.reshape(3)
    return _lm(X, x, K, C, cv2.Rodrigues(rvec)[0], tvec)


def _lm(X, x, K, C, R0, t0):
    """Levenberg-Marquardt on (whitened) reprojection residuals from (R0, t0)."""
    W = None if C is None else _whitening(C)

    def residuals(p: np.ndarray) -> np.ndarray:
        r = project_points(X, Rotation.from_rotvec(p[:3]).as_matrix() @ R0, p[3:], K) - x  # (N, 2) px
        if W is not None:
            r = np.einsum("nij,nj->ni", W, r)
        return r.ravel()

    p0 = np.concatenate([np.zeros(3), t0])
    cost0 = float(np.sum(residuals(p0) ** 2))
    res = least_squares(residuals, p0, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12)
    if not np.isfinite(res.x).all() or 2.0 * res.cost > cost0:
        log.debug("LM did not improve on EPnP (cost %.3g -> %.3g); keeping EPnP", cost0, 2.0 * res.cost)
        return R0, t0
    return Rotation.from_rotvec(res.x[:3]).as_matrix() @ R0, res.x[3:].copy()
