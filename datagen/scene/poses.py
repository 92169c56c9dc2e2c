"""Object pose sampling and the camera rotations used by cut-and-paste fusion.

Conventions (docs/design.md, Units and frames; Pixel and camera conventions): ``R_m2c`` (3, 3) maps model to
camera coordinates, ``t_m2c`` (3,) mm; OpenCV camera (x right, y down, z forward); ``K`` (3, 3) in pixels; pixel
(u, v) = (column, row), pixel centres at integer coordinates, so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].

Samplers (each has ``sample(rng) -> (R_m2c, t_m2c)``):

- :class:`SpherePoseSampler`: viewpoints uniform on the view sphere (or a band of elevations), in-plane rotation
  and distance uniform, the object centre placed on a pixel drawn in a centre window, redrawn until enough of the
  object lies inside the image.
- :class:`SceneGtPoseSampler`: real poses from a BOP ``scene_gt.json``, jittered (as pvnet-rendering does for
  LINEMOD).

Fusion helpers: :func:`camera_rotation_to_pixel` (rotate the camera about its centre so that a pixel moves to
another) and :func:`homography_from_rotation` (the exact image warp of such a rotation, H = K R K^-1).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from ..bop.format import load_scene_gt
from ..config.pipeline import check_range
from ..errors import DatagenError

__all__ = [
    "PoseSamplingError", "PoseSample", "look_at_rotation", "inplane_rotation",
    "rotation_between", "axis_angle_rotation", "random_rotation_within", "viewpoint_direction",
    "visible_fraction", "SpherePoseSampler", "SceneGtPoseSampler", "load_scene_gt_poses",
    "pose_sampler_from_config", "camera_rotation_to_pixel", "homography_from_rotation",
]

logger = logging.getLogger(__name__)

#: vertices used to measure the visible fraction (evenly spaced subsample of the model points)
VISIBILITY_POINTS = 2000


class PoseSamplingError(DatagenError, ValueError):
    """No acceptable pose was found, or the sampler's settings are invalid. The message names the settings."""


class PoseSample(NamedTuple):
    """One pose of :meth:`SpherePoseSampler.sample_detailed` with the parameters it was drawn from.

    R_m2c (3, 3); t_m2c (3,) mm; elevation_rad, azimuth_rad: the viewpoint (camera position in the model frame,
    see :func:`viewpoint_direction`); inplane_rad: rotation about the viewing ray; distance_mm = ||t_m2c||;
    uv (2,) px: where the model origin projects; visible_fraction in [0, 1]; tries: draws it took (>= 1).
    """
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    elevation_rad: float
    azimuth_rad: float
    inplane_rad: float
    distance_mm: float
    uv: np.ndarray
    visible_fraction: float
    tries: int


# --------------------------------------------------------------------------------------------- rotations


def axis_angle_rotation(axis: ArrayLike, angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle_rad`` about the unit vector ``axis`` (right-hand rule; Rodrigues)."""
    a = np.asarray(axis, np.float64).reshape(3)
    n = np.linalg.norm(a)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"rotation axis must be a non-zero finite vector, got {a.tolist()}")
    a = a / n
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def rotation_between(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """The smallest rotation (3, 3) taking direction ``a`` to direction ``b`` (about the axis a x b).

    Antiparallel directions turn by pi about an axis perpendicular to ``a``."""
    a = np.asarray(a, np.float64).reshape(3)
    b = np.asarray(b, np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return axis_angle_rotation(perp, np.pi)
    return axis_angle_rotation(axis / s, np.arctan2(s, c))


def inplane_rotation(angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) about the camera's optical axis (z) by ``angle_rad``.

    Applied as x_cam' = R x_cam. With y pointing down, a positive angle turns the image clockwise on screen
    (x towards y)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation_within(rng: np.random.Generator, max_angle_rad: float) -> np.ndarray:
    """A random rotation (3, 3): axis uniform on the unit sphere, angle uniform in [0, max_angle_rad]."""
    axis = rng.normal(size=3)
    while np.linalg.norm(axis) < 1e-9:  # measure zero; keeps the draw well defined
        axis = rng.normal(size=3)
    return axis_angle_rotation(axis, rng.uniform(0.0, max_angle_rad))


def look_at_rotation(viewpoint: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """R_m2c (3, 3) of a camera placed in direction ``viewpoint`` from the model origin, looking at the origin.

    Args:
        viewpoint: (3,) direction, in the model frame, from the model origin to the camera centre (any length).
        up: (3,) model-frame direction that appears pointing up in the image (towards -y). When it is (nearly)
            parallel to ``viewpoint`` (looking straight down or up), the model's y axis is used instead.

    Returns:
        R_m2c whose camera z axis (optical axis) is -viewpoint in model coordinates; with t_m2c = (0, 0, d) the
        camera sits at d * viewpoint / ||viewpoint|| in the model frame.
    """
    v = np.asarray(viewpoint, np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"look_at_rotation: viewpoint must be a non-zero finite vector, got {v.tolist()}")
    z = -v / n                                  # camera forward, in model coordinates
    u = np.asarray(up, np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    if np.linalg.norm(np.cross(z, u)) < 1e-6:
        u = np.array([0.0, 1.0, 0.0]) if abs(u[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, u)                          # camera right: z x up (y is down, so up = -y)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)                          # camera down; right-handed: x cross y = z
    return np.stack([x, y, z], axis=0)          # rows: camera axes in model coordinates -> R_m2c


def viewpoint_direction(R_m2c: np.ndarray, t_m2c: np.ndarray) -> np.ndarray:
    """Unit (3,) direction, in the model frame, from the model origin to the camera centre: -R^T t / ||t||."""
    c = -np.asarray(R_m2c, np.float64).T @ np.asarray(t_m2c, np.float64).reshape(3)
    return c / np.linalg.norm(c)


# ------------------------------------------------------------------------------------------- visibility


def _subsample(points: np.ndarray, n: int = VISIBILITY_POINTS) -> np.ndarray:
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"model_points must be an (N, 3) array with N >= 1, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("model_points contain NaN or infinite values")
    if len(pts) > n:
        pts = pts[np.linspace(0, len(pts) - 1, n).round().astype(np.int64)]
    return pts


def visible_fraction(R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray, width: int, height: int,
                     points: np.ndarray) -> float:
    """Share of ``points`` (N, 3) mm, model frame, that project inside the image (in front of the camera and
    within [-0.5, W - 0.5) x [-0.5, H - 0.5), the area the pixels cover). Occlusion is not considered."""
    pc = np.asarray(points, np.float64) @ np.asarray(R_m2c, np.float64).T + np.asarray(t_m2c, np.float64)
    z = pc[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    uvw = pc @ np.asarray(K, np.float64).T
    u = uvw[:, 0] / zs
    v = uvw[:, 1] / zs
    inside = front & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return float(np.count_nonzero(inside)) / len(pc)


def _range(name: str, value, lo: float = -np.inf, hi: float = np.inf) -> tuple[float, float]:
    return check_range(value, name, lo, hi, error=PoseSamplingError)


def _radians(deg: tuple[float, float]) -> tuple[float, float]:
    """A (lo, hi) range in degrees, in radians (Python floats)."""
    lo, hi = (float(a) for a in np.deg2rad(deg))
    return lo, hi


# ------------------------------------------------------------------------------------------------ sphere


class SpherePoseSampler:
    """Poses from the view sphere, placed on a random pixel of a centre window.

    Each draw:

    1. viewpoint: sin(elevation) uniform in [sin(e0), sin(e1)] and azimuth uniform in ``azimuth_deg`` (default
       [-180, 180): the full turn), i.e. uniform on that part of the spherical band (the whole sphere for the
       defaults); the viewpoint direction in the model frame
       is (cos e cos a, cos e sin a, sin e) (model z is "up", elevation measured from the model's xy plane);
    2. R0 = look_at_rotation(viewpoint) (model z appears up in the image), then an in-plane rotation uniform in
       ``inplane_deg`` about the optical axis: R1 = inplane_rotation(theta) @ R0;
    3. distance d uniform in ``distance_mm``;
    4. a pixel (u, v) uniform in the centre window, where window fraction f maps to pixel coordinate
       f * W - 0.5 (fractions 0 and 1 are the image's outer edges). R_ray = rotation_between(e_z, r) with
       r = K^-1 [u, v, 1] / ||K^-1 [u, v, 1]||, and R_m2c = R_ray @ R1, t_m2c = d * r.

    So the model origin (the bounding-box centre in the BOP frame) projects exactly to (u, v), ``distance_mm``
    is the distance along the ray, ||t_m2c|| (not t_z), the camera sees the object from the sampled viewpoint
    (``viewpoint_direction(R_m2c, t_m2c)`` is the sampled direction) and the in-plane angle is a rotation about
    that ray. A draw whose visible fraction (:func:`visible_fraction` on the model points subsampled to
    ~2000) is below ``min_visible_fraction`` is redrawn entirely, up to ``max_tries`` times; truncated
    objects above the threshold are kept. Rejection makes the accepted distribution non-uniform only where
    the window and distances let objects leave the image.
    """

    def __init__(self, K: np.ndarray, width: int, height: int, model_points: np.ndarray,
                 elevation_deg: Sequence[float] = (-90.0, 90.0), inplane_deg: Sequence[float] = (-180.0, 180.0),
                 azimuth_deg: Sequence[float] = (-180.0, 180.0), distance_mm: Sequence[float] = (500.0, 1100.0),
                 center_window: Sequence[float] = (0.15, 0.15, 0.85, 0.85), min_visible_fraction: float = 0.7,
                 max_tries: int = 100):
        # camera.K and the image size: checked at load (datagen.config.validation)
        self.K = np.asarray(K, np.float64)
        self.K_inv = np.linalg.inv(self.K)
        self.width, self.height = int(width), int(height)
        self.points = _subsample(model_points)
        self.elevation_deg = _range("elevation_deg", elevation_deg, -90.0, 90.0)
        self.inplane_deg = _range("inplane_deg", inplane_deg)
        self.azimuth_deg = _range("azimuth_deg", azimuth_deg, -360.0, 360.0)
        # the full turn draws from exactly [-pi, pi), as before the band existed (the same poses, byte for byte)
        self._azim = (-np.pi, np.pi) if tuple(self.azimuth_deg) == (-180.0, 180.0) else \
            _radians(self.azimuth_deg)
        self.distance_mm = _range("distance_mm", distance_mm, 0.0)
        if self.distance_mm[0] <= 0.0:
            raise PoseSamplingError(f"distance_mm must be > 0, got {list(self.distance_mm)}")
        try:
            x0, y0, x1, y1 = (float(c) for c in center_window)
        except (TypeError, ValueError):
            raise PoseSamplingError(f"center_window must be [x0, y0, x1, y1], got {center_window!r}") from None
        if not (0.0 <= x0 <= x1 <= 1.0 and 0.0 <= y0 <= y1 <= 1.0):
            raise PoseSamplingError(f"center_window must satisfy 0 <= x0 <= x1 <= 1 and 0 <= y0 <= y1 <= 1, "
                                    f"got {[x0, y0, x1, y1]}")
        self.center_window = (x0, y0, x1, y1)
        if not 0.0 <= float(min_visible_fraction) <= 1.0:
            raise PoseSamplingError(f"min_visible_fraction must be in [0, 1], got {min_visible_fraction}")
        self.min_visible_fraction = float(min_visible_fraction)
        if int(max_tries) < 1:
            raise PoseSamplingError(f"max_tries must be >= 1, got {max_tries}")
        self.max_tries = int(max_tries)

    @classmethod
    def from_config(cls, cfg, K: np.ndarray, width: int, height: int, model_points: np.ndarray,
                    **kwargs) -> SpherePoseSampler:
        """Build from a :class:`datagen.config.pipeline.PoseConfig`."""
        return cls(K, width, height, model_points, elevation_deg=cfg.elevation_deg, inplane_deg=cfg.inplane_deg,
                   azimuth_deg=cfg.azimuth_deg, distance_mm=cfg.distance_mm, center_window=cfg.center_window,
                   min_visible_fraction=cfg.min_visible_fraction, **kwargs)

    @property
    def window_px(self) -> tuple[float, float, float, float]:
        """The centre window in pixel coordinates (u0, v0, u1, v1)."""
        x0, y0, x1, y1 = self.center_window
        return (x0 * self.width - 0.5, y0 * self.height - 0.5, x1 * self.width - 0.5, y1 * self.height - 0.5)

    def _draw(self, rng: np.random.Generator):
        s0, s1 = np.sin(np.deg2rad(self.elevation_deg))
        elev = float(np.arcsin(np.clip(rng.uniform(s0, s1), -1.0, 1.0)))
        azim = float(rng.uniform(*self._azim))
        inplane = float(np.deg2rad(rng.uniform(*self.inplane_deg)))
        dist = float(rng.uniform(*self.distance_mm))
        u0, v0, u1, v1 = self.window_px
        uv = np.array([rng.uniform(u0, u1), rng.uniform(v0, v1)])
        view = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        R1 = inplane_rotation(inplane) @ look_at_rotation(view)
        ray = self.K_inv @ np.array([uv[0], uv[1], 1.0])
        ray /= np.linalg.norm(ray)
        R_m2c = rotation_between([0.0, 0.0, 1.0], ray) @ R1
        t_m2c = dist * ray
        return R_m2c, t_m2c, elev, azim, inplane, dist, uv

    def sample_detailed(self, rng: np.random.Generator) -> PoseSample:
        """One pose with the parameters it came from; raises :class:`PoseSamplingError` after ``max_tries``."""
        best = 0.0
        for tries in range(1, self.max_tries + 1):
            R, t, elev, azim, inplane, dist, uv = self._draw(rng)
            frac = visible_fraction(R, t, self.K, self.width, self.height, self.points)
            if frac >= self.min_visible_fraction:
                return PoseSample(R, t, elev, azim, inplane, dist, uv, frac, tries)
            best = max(best, frac)
        raise PoseSamplingError(
            f"no pose with visible fraction >= {self.min_visible_fraction} in {self.max_tries} tries (best "
            f"{best:.3f}); settings: distance_mm={list(self.distance_mm)}, center_window="
            f"{list(self.center_window)}, image {self.width}x{self.height}; lower poses.min_visible_fraction, "
            f"raise poses.distance_mm or narrow poses.center_window")

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(R_m2c (3, 3), t_m2c (3,) mm)."""
        s = self.sample_detailed(rng)
        return s.R_m2c, s.t_m2c


# ---------------------------------------------------------------------------------------------- scene gt


def load_scene_gt_poses(path: str | Path, obj_id: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses [(R_m2c (3, 3), t_m2c (3,) mm), ...] from a BOP ``scene_gt.json``, in image-id then instance order,
    of object ``obj_id`` (all objects when None). Raises :class:`PoseSamplingError` when there are none."""
    gt = load_scene_gt(path)
    poses = [(g["cam_R_m2c"], g["cam_t_m2c"]) for im_id in sorted(gt) for g in gt[im_id]
             if obj_id is None or g["obj_id"] == int(obj_id)]
    if not poses:
        which = "any object" if obj_id is None else f"obj_id {obj_id}"
        raise PoseSamplingError(f"{path}: no poses of {which}")
    return poses


class SceneGtPoseSampler:
    """Real poses, jittered: draw one of ``poses`` uniformly, then

    - R_m2c = R_jit @ R, with R_jit a rotation about an axis uniform on the sphere by an angle uniform in
      [0, jitter_deg] (about the object centre: t is not rotated), so the angle between the drawn and the real
      rotation is at most ``jitter_deg``;
    - t_m2c = t + dt with dt uniform in the ball of radius ``jitter_mm``.

    With ``model_points``, ``K``, ``width`` and ``height`` given and ``min_visible_fraction`` > 0, a draw whose
    :func:`visible_fraction` is below the threshold is redrawn, up to ``max_tries`` times.
    """

    def __init__(self, poses: Sequence[tuple[np.ndarray, np.ndarray]], jitter_deg: float = 5.0,
                 jitter_mm: float = 10.0, K: np.ndarray | None = None, width: int | None = None,
                 height: int | None = None, model_points: np.ndarray | None = None,
                 min_visible_fraction: float = 0.0, max_tries: int = 100):
        if len(poses) == 0:
            raise PoseSamplingError("SceneGtPoseSampler needs at least one pose")
        self.R = np.stack([np.asarray(R, np.float64).reshape(3, 3) for R, _ in poses])
        self.t = np.stack([np.asarray(t, np.float64).reshape(3) for _, t in poses])
        if not (float(jitter_deg) >= 0.0 and float(jitter_mm) >= 0.0):
            raise PoseSamplingError(f"jitter_deg and jitter_mm must be >= 0, got {jitter_deg}, {jitter_mm}")
        self.jitter_deg, self.jitter_mm = float(jitter_deg), float(jitter_mm)
        if not 0.0 <= float(min_visible_fraction) <= 1.0:
            raise PoseSamplingError(f"min_visible_fraction must be in [0, 1], got {min_visible_fraction}")
        self.min_visible_fraction = float(min_visible_fraction)
        self.check = self.min_visible_fraction > 0.0
        if self.check:
            if K is None or width is None or height is None or model_points is None:
                raise PoseSamplingError("min_visible_fraction > 0 needs K, width, height and model_points")
            self.K = np.asarray(K, np.float64)
            self.width, self.height = int(width), int(height)
            self.points = _subsample(model_points)
        if int(max_tries) < 1:
            raise PoseSamplingError(f"max_tries must be >= 1, got {max_tries}")
        self.max_tries = int(max_tries)

    @classmethod
    def from_config(cls, cfg, poses: Sequence[tuple[np.ndarray, np.ndarray]], K: np.ndarray | None = None,
                    width: int | None = None, height: int | None = None,
                    model_points: np.ndarray | None = None, **kwargs) -> SceneGtPoseSampler:
        """Build from a :class:`datagen.config.pipeline.PoseConfig` and loaded ``poses``; the visibility threshold is
        applied when the camera and model points are given."""
        have = K is not None and width is not None and height is not None and model_points is not None
        return cls(poses, jitter_deg=cfg.jitter_deg, jitter_mm=cfg.jitter_mm, K=K, width=width, height=height,
                   model_points=model_points, min_visible_fraction=cfg.min_visible_fraction if have else 0.0,
                   **kwargs)

    def __len__(self) -> int:
        return len(self.R)

    def _draw(self, rng: np.random.Generator):
        i = int(rng.integers(len(self.R)))
        R = random_rotation_within(rng, np.deg2rad(self.jitter_deg)) @ self.R[i]
        d = rng.normal(size=3)
        n = np.linalg.norm(d)
        d = d / n if n > 1e-12 else np.array([1.0, 0.0, 0.0])
        t = self.t[i] + d * self.jitter_mm * rng.uniform() ** (1.0 / 3.0)
        return R, t

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(R_m2c (3, 3), t_m2c (3,) mm)."""
        best = 0.0
        for _ in range(self.max_tries):
            R, t = self._draw(rng)
            if not self.check:
                return R, t
            frac = visible_fraction(R, t, self.K, self.width, self.height, self.points)
            if frac >= self.min_visible_fraction:
                return R, t
            best = max(best, frac)
        raise PoseSamplingError(
            f"no jittered scene_gt pose with visible fraction >= {self.min_visible_fraction} in {self.max_tries} "
            f"tries (best {best:.3f}); settings: jitter_deg={self.jitter_deg}, jitter_mm={self.jitter_mm}, "
            f"image {self.width}x{self.height}")


def pose_sampler_from_config(cfg, base_dir: str | Path, K: np.ndarray, width: int, height: int,
                             model_points: np.ndarray, obj_id: int | None):
    """The sampler named by ``cfg.sampler`` (a :class:`datagen.config.pipeline.PoseConfig`): 'sphere' or 'scene_gt'
    (``cfg.scene_gt`` relative to ``base_dir``, the pipeline file's folder; poses of ``obj_id``)."""
    if cfg.sampler == "sphere":
        return SpherePoseSampler.from_config(cfg, K, width, height, model_points)
    if cfg.sampler == "scene_gt":
        if not cfg.scene_gt:
            raise PoseSamplingError("poses.scene_gt is required when poses.sampler is 'scene_gt'")
        path = Path(cfg.scene_gt).expanduser()
        if not path.is_absolute():
            path = Path(base_dir) / path
        poses = load_scene_gt_poses(path, obj_id)
        return SceneGtPoseSampler.from_config(cfg, poses, K, width, height, model_points)
    raise PoseSamplingError(f"poses.sampler must be 'sphere' or 'scene_gt', got {cfg.sampler!r}")


# ------------------------------------------------------------------------------------------------ fusion


def camera_rotation_to_pixel(K: np.ndarray, uv_from: Sequence[float], uv_to: Sequence[float],
                             inplane_rad: float = 0.0) -> np.ndarray:
    """Camera rotation R (3, 3) about the camera centre that moves what is seen at pixel ``uv_from`` to ``uv_to``.

    Applied as x_cam' = R x_cam, so a pose becomes R_new = R @ R_m2c, t_new = R @ t_m2c and the image warps by
    :func:`homography_from_rotation` (K, R). R = A(r_to, inplane_rad) @ rotation_between(r_from, r_to), where
    r = K^-1 [u, v, 1] are the viewing rays and A(r_to, angle) rotates about the ray through ``uv_to`` (right-hand
    about the forward ray: clockwise on screen for a positive angle), so the point stays on ``uv_to`` and the
    object turns about it. At the principal point this is the in-plane rotation about the optical axis.
    """
    K = np.asarray(K, np.float64)
    K_inv = np.linalg.inv(K)
    r_from = K_inv @ np.array([float(uv_from[0]), float(uv_from[1]), 1.0])
    r_to = K_inv @ np.array([float(uv_to[0]), float(uv_to[1]), 1.0])
    R = rotation_between(r_from, r_to)
    if inplane_rad:
        R = axis_angle_rotation(r_to, inplane_rad) @ R
    return R


def homography_from_rotation(K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """H (3, 3) = K R K^-1: maps pixels [u, v, 1] of the image before the camera rotation x_cam' = R x_cam to
    the pixels after it (exact for every scene point, whatever its depth; pixel centres at integers, so usable
    with ``cv2.warpPerspective`` as it is)."""
    K = np.asarray(K, np.float64)
    return K @ np.asarray(R, np.float64) @ np.linalg.inv(K)
