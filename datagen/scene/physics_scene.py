"""One physics scene (docs/design.md, Physics scenes): which objects and distractors it holds, where physics put
them, the textures of its ground plane and walls, whether it passed its checks, and the cameras that look at it.

Frames and units: the world has z up and the ground plane at z = 0 (:mod:`datagen.scene.physics`); poses are
``(R_m2w (3, 3), t_m2w (3,) mm)``; a camera is ``(R_w2c, t_w2c mm)`` in BOP's (OpenCV's) camera axes, ``X_c =
R_w2c @ X_w + t_w2c``.

Seeds: attempt ``a`` of a scene draws everything from one generator (the caller's ``rng_of(a)``, which the
frame makers seed with ``[seed, 0, split code, scene, a]``), in this order: the objects, the distractors, the
plane's texture, the walls' texture (with a bin), the drop or the placement. A scene that fails a check (a
body not at rest, an overlap deeper than ``max_penetration_mm``, an object some view could miss) is made again
from attempt a + 1.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from ..config.pipeline import ConfigError, PhysicsConfig, ViewConfig
from .distractors import procedural_distractor
from .physics import Body, PhysicsError, World, place_on_surface

__all__ = ["PhysicsScene", "Distractor", "simulate_scene", "sample_camera", "view_cone_deg", "views_see",
           "bin_of", "check_bin"]

log = logging.getLogger(__name__)


@dataclass
class Distractor:
    """A distractor of a scene: its render mesh (trimesh, mm) and its body (for the simulation)."""
    mesh: object
    body: Body


@dataclass
class PhysicsScene:
    """A scene that passed its checks. ``obj_ids`` and ``object_poses``: the trained objects in ``scene_gt``
    order, each ``(R_m2w, t_m2w mm)``; ``distractors`` and ``distractor_poses`` likewise; ``plane_texture`` and
    ``wall_texture`` (with a bin) (H, W, 3) uint8 RGB; ``bin_mm`` (inner x, inner y, wall height) or None;
    ``centroid`` (3,) mm, the mean of the objects' centres, which the cameras look at; ``points`` (N, 3) mm,
    the objects' convex-hull vertices in the world, which every view must see; ``record``: the
    scene's ``scene_physics.json``; ``rng``: the accepted attempt's generator after the scene's draws, for the
    caller's own per-scene draws (materials)."""
    obj_ids: list
    object_poses: list
    distractors: list
    distractor_poses: list
    plane_texture: np.ndarray
    wall_texture: np.ndarray | None
    bin_mm: tuple | None
    centroid: np.ndarray
    points: np.ndarray
    record: dict
    rng: np.random.Generator


def bin_of(p: PhysicsConfig) -> tuple | None:
    """(inner x, inner y, wall height) mm of the section's bin, or None without one."""
    return (float(p.bin.size_mm[0]), float(p.bin.size_mm[1]), float(p.bin.height_mm)) if p.bin.enable else None


def check_bin(p: PhysicsConfig, radii: dict, where: str = "<config>") -> None:
    """ConfigError (one line) when the bin is narrower than the bounding sphere (about its mesh origin, the
    sphere the drop places) of an object or of the largest procedural distractor; ``radii``: {name: mm}."""
    if not p.bin.enable:
        return
    side = min(p.bin.size_mm)
    name, r = max(radii.items(), key=lambda kv: kv[1])
    if 2 * r > side:
        raise ConfigError(f"{where}: 'train_physics.bin.size_mm' {p.bin.size_mm} is smaller than the bounding "
                          f"sphere of {name} ({2 * r:.1f} mm across): make the bin at least that wide")


def view_cone_deg(K: np.ndarray, width: int, height: int) -> float:
    """The half-angle (degrees) of the largest cone about the optical axis that the image holds: the smallest
    angle from the optical axis to the plane that each image edge back-projects to (pixel centres at
    integers, the image spanning -0.5 .. width - 0.5; K (3, 3) with its skew)."""
    edges = np.array([[1.0, 0.0, 0.5], [-1.0, 0.0, width - 0.5],          # image lines l . (u, v, 1) = 0
                      [0.0, 1.0, 0.5], [0.0, -1.0, height - 0.5]])
    normals = edges @ np.asarray(K, np.float64)                            # the planes' normals: K^T l
    return float(np.degrees(np.min(np.arctan2(np.abs(normals[:, 2]), np.hypot(normals[:, 0], normals[:, 1])))))


def views_see(points_w: np.ndarray, centroid: np.ndarray, cam: ViewConfig, cone_deg: float) -> tuple[bool, float]:
    """Whether a camera of the band at its largest distance sees every point, whatever its direction and
    look-at jitter: a camera at distance d from a look-at point within ``lookat_jitter_mm`` of ``centroid``
    sees a ball of radius rho = (the points' largest distance from the centroid) + jitter about that point
    within asin(rho / d) of its optical axis, which must be within ``cone_deg`` (:func:`view_cone_deg`).
    Returns (sees, rho mm)."""
    rho = float(np.linalg.norm(points_w - centroid, axis=1).max()) + float(cam.lookat_jitter_mm)
    d = float(cam.distance_mm[1])
    return bool(rho < d and np.degrees(np.arcsin(rho / d)) <= cone_deg), rho


def _look_at(az: float, el: float, dist: float, look: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    back = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])   # look-at -> camera
    z = -back
    x = np.array([-np.sin(az), np.cos(az), 0.0])
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ (look + dist * back)


def _inside(points_w: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray | None,
            size: tuple[int, int] | None) -> bool:
    if K is None or size is None:
        raise ValueError("sample_camera: points_w needs K and size")
    pc = points_w @ R.T + t
    xy = pc[:, :2] / pc[:, 2:3]
    uv = xy * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    uv[:, 0] += K[0, 1] * xy[:, 1]                                         # the skew
    return bool((pc[:, 2] > 0).all() and (uv >= -0.5).all() and (uv[:, 0] <= size[0] - 0.5).all()
                and (uv[:, 1] <= size[1] - 0.5).all())


def sample_camera(rng: np.random.Generator, cam: ViewConfig, centroid: np.ndarray, points_w: np.ndarray | None = None,
                  K: np.ndarray | None = None, size: tuple[int, int] | None = None,
                  tries: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """A camera (R_w2c (3, 3), t_w2c (3,) mm) on the band: azimuth ~ U(0, 360), elevation ~ U(elevation_deg)
    above the plane, distance ~ U(distance_mm) from a look-at point uniform in the ball of radius
    ``lookat_jitter_mm`` about ``centroid``, looking at it, image x along the plane (no roll), image y down.

    With ``points_w`` (N, 3) mm, K (3, 3) and size (width, height): drawn again (up to ``tries`` times) until
    every point projects into the image; then the last draw is moved back to the band's largest distance,
    where a scene that passed :func:`views_see` is wholly in view."""
    for _ in range(tries):
        az = rng.uniform(0.0, 2 * np.pi)
        el = np.radians(rng.uniform(*cam.elevation_deg))
        dist = rng.uniform(*cam.distance_mm)
        u = rng.normal(size=3)
        look = np.asarray(centroid, np.float64) + u / max(float(np.linalg.norm(u)), 1e-12) * cam.lookat_jitter_mm \
            * rng.uniform() ** (1.0 / 3.0)
        R, t = _look_at(az, el, dist, look)
        if points_w is None or _inside(points_w, R, t, K, size):
            return R, t
    return _look_at(az, el, float(cam.distance_mm[1]), look)


def _draw_objects(rng: np.random.Generator, obj_ids: list, n: int) -> list:
    if n == 0:
        return sorted(obj_ids)
    return sorted(int(v) for v in rng.choice(np.asarray(sorted(obj_ids)), size=n, replace=True))


def _draw_distractors(rng, p: PhysicsConfig, folder_meshes: list | None) -> list:
    lo, hi = (int(v) for v in p.distractors.count)
    out = []
    for k in range(int(rng.integers(lo, hi + 1))):
        if folder_meshes is None:
            mesh = procedural_distractor(rng, tuple(p.distractors.size_mm))
            out.append(Distractor(mesh, Body(f"distractor {k}", None, np.asarray(mesh.vertices), np.asarray(
                mesh.faces), mass=0.1)))
        else:
            out.append(folder_meshes[int(rng.integers(len(folder_meshes)))])
    return out


def _centroid(hulls: list, poses: list) -> np.ndarray:
    """The mean of the objects' bounding-box centres (world, mm)."""
    centres = []
    for h, (R, t) in zip(hulls, poses):
        w = h @ R.T + t
        centres.append((w.min(0) + w.max(0)) / 2)
    return np.mean(centres, axis=0)


def simulate_scene(world: World, rng_of, p: PhysicsConfig, bodies: dict, hulls: dict, backgrounds,
                   cone_deg: float, folder_meshes: list | None = None, name: str = "scene") -> PhysicsScene:
    """Make a scene that passes its checks: attempt 0, 1, ... (``rng_of(attempt)`` gives each attempt's
    generator) until one does, at most ``p.max_attempts``; PhysicsError (one line, naming the scene and the
    last attempt's failures) when none does.

    bodies: {obj_id: Body} of the trained objects (collision shapes made); hulls: {obj_id: (M, 3) mm} their
    convex hulls' vertices; backgrounds: the split's pool (``sample(rng) -> (H, W, 3) uint8``), for the plane
    and the walls; cone_deg: :func:`view_cone_deg` of the camera; folder_meshes: the distractors of a mesh
    folder (:class:`Distractor`), None for procedural ones; name: the scene in messages."""
    bin_mm = bin_of(p)
    failures: list[str] = []
    t0 = time.perf_counter()
    for attempt in range(p.max_attempts):
        rng = rng_of(attempt)
        obj_ids = _draw_objects(rng, list(bodies), p.objects_per_scene)
        distractors = _draw_distractors(rng, p, folder_meshes)
        plane = backgrounds.sample(rng)
        walls = backgrounds.sample(rng) if bin_mm is not None else None
        scene_bodies = [bodies[o] for o in obj_ids] + [d.body for d in distractors]
        if p.placement == "drop":
            res = world.drop(scene_bodies, rng, p.area_mm, bin_mm, max_seconds=p.rest.max_seconds,
                             rest_speed_mm_s=p.rest.linear_mm_s, rest_spin_deg_s=p.rest.angular_deg_s,
                             drop_height_mm=p.drop_height_mm)
            poses, checks = res.poses, res.record()
        else:
            area = min(bin_mm[:2]) if bin_mm is not None else p.area_mm
            poses = place_on_surface(scene_bodies, rng, area, upright=p.upright)
            checks = {"at_rest": True, "max_speed_mm_s": 0.0, "max_spin_deg_s": 0.0, "simulated_s": 0.0,
                      "penetration_mm": round(world.penetration(scene_bodies, poses, bin_mm), 3)}
        obj_poses = poses[:len(obj_ids)]
        centroid = _centroid([hulls[o] for o in obj_ids], obj_poses)
        pts = np.concatenate([hulls[o] @ R.T + t for o, (R, t) in zip(obj_ids, obj_poses)])
        sees, rho = views_see(pts, centroid, p.camera, cone_deg)
        why = []
        if not checks["at_rest"]:
            why.append(f"not at rest after {checks['simulated_s']} s (speed {checks['max_speed_mm_s']} mm/s, "
                       f"spin {checks['max_spin_deg_s']} deg/s)")
        if checks["penetration_mm"] > p.max_penetration_mm:
            why.append(f"bodies overlap by {checks['penetration_mm']} mm")
        if not sees:
            why.append(f"the objects spread {rho:.0f} mm from their centre: no view might see them all")
        if why:
            failures.append("; ".join(why))
            continue
        wall_s = time.perf_counter() - t0
        if attempt:
            log.info("%s: accepted at attempt %d (%s)", name, attempt + 1, " | ".join(failures))
        record = {"attempts": attempt + 1, "failed": failures, "placement": p.placement, "objects": obj_ids,
                  "distractors": len(distractors), **{k: v for k, v in checks.items() if k != "inside"},
                  "spread_mm": round(rho, 3), "wall_s": round(wall_s, 4)}
        return PhysicsScene(obj_ids, obj_poses, distractors, poses[len(obj_ids):], plane, walls, bin_mm,
                            centroid, pts, record, rng)
    raise PhysicsError(f"{name}: no attempt of {p.max_attempts} passed the checks (last: {failures[-1]}); raise "
                       f"'train_physics.max_attempts', or widen 'train_physics.camera.distance_mm' or the rest "
                       f"thresholds")
