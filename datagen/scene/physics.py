"""Rigid bodies at rest: objects dropped onto a plane (or into a bin of four walls) and simulated with pybullet
until they stop, or placed upright / in a stable resting pose on the plane without simulation; the checks that
physics did its job.

Frames and units: the world has z up, the plane at z = 0; poses are ``(R_m2w (3, 3), t_m2w (3,) mm)`` of the
mesh's own frame (the simulator works in metres; the bodies' inertial frames sit at their mesh origins, so the
simulator's base pose is the mesh's pose). Collision shapes are convex decompositions of each mesh made once by
pybullet's VHACD and cached by mesh content (a convex hull alone would fill a concave object's hollows).

Everything is deterministic for a given ``numpy.random.Generator``: the simulator is single threaded and each
scene starts from ``resetSimulation``.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..bop.files import atomic_write_bytes
from ..errors import DatagenError

__all__ = ["PhysicsError", "Body", "SimResult", "World", "convex_decomposition", "random_rotation", "stable_poses",
           "place_on_surface"]

log = logging.getLogger(__name__)

MM = 1000.0                        # millimetres per metre: the simulator's bodies are in metres
GRAVITY = 9.81                     # m/s^2, along -z
#: VHACD's voxels per mesh: 1e6 fits a 170 mm object's parts to about 1 mm (2e5: 2-3 mm, so bodies float)
VHACD_RESOLUTION = 1_000_000
#: the bodies' collision margin (m): pybullet's default (1 mm) keeps bodies that far apart
COLLISION_MARGIN_M = 0.0002
#: the constraint solver's iterations a step (pybullet's default 50): 20 settle a drop as well (overlaps under
#: 0.2 mm) in two thirds of the time
SOLVER_ITERATIONS = 20


@contextlib.contextmanager
def _quiet_stdout():
    """Silence the C library's own prints to fd 1 and 2 (pybullet's build banner, VHACD's progress); Python
    exceptions still propagate."""
    import ctypes
    import sys
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    try:
        with open(os.devnull, "w") as null:
            for fd in saved:
                os.dup2(null.fileno(), fd)
        yield
    finally:
        libc.fflush(None)                  # the C library's buffered prints go to /dev/null, not later
        for fd, dup in saved.items():
            os.dup2(dup, fd)
            os.close(dup)


class PhysicsError(DatagenError):
    """Physics cannot run (pybullet missing, a mesh VHACD cannot decompose); one line."""


def _pybullet():
    try:
        with _quiet_stdout():
            import pybullet
    except ImportError:
        raise PhysicsError("physics scenes need pybullet: pip install 'innovcnn[physics]' (or scripts/setup.sh, "
                           "which installs it)") from None
    return pybullet


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniform on SO(3), from a normalised gaussian quaternion (4 draws from ``rng``)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _quaternion(R: np.ndarray) -> list[float]:
    """(x, y, z, w), pybullet's order, of a rotation matrix."""
    from scipy.spatial.transform import Rotation
    return [float(v) for v in Rotation.from_matrix(R).as_quat()]


#: an optional folder of decompositions shared by datasets (the same names: a file there is copied, not made)
ENV_COLLISION_CACHE = "DATAGEN_COLLISION_CACHE"


def convex_decomposition(vertices_mm: np.ndarray, faces: np.ndarray, cache_dir: Path, name: str) -> Path:
    """The convex parts of a mesh (VHACD) as an OBJ in metres, made once and cached in ``cache_dir`` under
    ``<name>_<digest of the mesh and VHACD_RESOLUTION>.obj``: the same mesh gives the same file, another mesh
    another name. Where the environment names a folder ``DATAGEN_COLLISION_CACHE``, a file of that name there is
    copied instead of made, and a file made is copied there too."""
    v = np.ascontiguousarray(vertices_mm, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    digest = hashlib.sha1(v.tobytes() + f.tobytes() + f"vhacd {VHACD_RESOLUTION}".encode()).hexdigest()[:12]
    out = Path(cache_dir) / f"{name}_{digest}.obj"
    if out.is_file():
        return out
    shared = Path(os.environ[ENV_COLLISION_CACHE]) / out.name if os.environ.get(ENV_COLLISION_CACHE) else None
    if shared is not None and shared.is_file():
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out, shared.read_bytes(), unique=True)
        return out
    p = _pybullet()
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    src = cache_dir / f".{name}_{digest}.{os.getpid()}.in.obj"
    dst = cache_dir / f".{name}_{digest}.{os.getpid()}.out.obj"
    logf = cache_dir / f".{name}_{digest}.{os.getpid()}.log"
    try:
        trimesh.Trimesh(v / MM, f, process=False).export(src)
        with _quiet_stdout():
            p.vhacd(str(src), str(dst), str(logf), resolution=VHACD_RESOLUTION, maxNumVerticesPerCH=64)
        if not dst.is_file() or dst.stat().st_size == 0:
            raise PhysicsError(f"{name}: VHACD made no convex parts of the mesh")
        atomic_write_bytes(out, dst.read_bytes(), unique=True)
    finally:
        for tmp in (src, dst, logf):
            tmp.unlink(missing_ok=True)
    if shared is not None:
        shared.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(shared, out.read_bytes(), unique=True)
    log.info("%s: convex decomposition cached in %s", name, out)
    return out


@dataclass(frozen=True)
class Body:
    """A body of a scene: ``key`` (the caller's: an object id or a distractor's), the collision OBJ (metres,
    :func:`convex_decomposition`; None: the convex hull of the vertices, for a convex shape), the mesh's
    vertices (V, 3) in mm and faces (F, 3) (for placement and checks) and its mass in kg."""
    key: object
    collision: Path | None
    vertices: np.ndarray
    faces: np.ndarray
    mass: float = 0.2

    @property
    def radius(self) -> float:
        """mm, the bounding sphere about the mesh origin."""
        return float(np.linalg.norm(self.vertices, axis=1).max())


@dataclass
class SimResult:
    """Poses at the end (``(R_m2w, t_m2w mm)`` per body, in the bodies' order) and the checks: ``at_rest``
    (every body slower than the thresholds), the largest linear (mm/s) and angular (deg/s) speeds at the end,
    the simulated seconds, the deepest penetration between bodies or with the surface (mm, >= 0) and
    ``inside`` (every body's origin within the square it was dropped over, or the bin)."""
    poses: list
    at_rest: bool
    max_speed_mm_s: float
    max_spin_deg_s: float
    seconds: float
    penetration_mm: float
    inside: bool

    def record(self) -> dict:
        """The checks as plain values, for the scene's record."""
        return {"at_rest": self.at_rest, "max_speed_mm_s": round(self.max_speed_mm_s, 3),
                "max_spin_deg_s": round(self.max_spin_deg_s, 3), "simulated_s": round(self.seconds, 3),
                "penetration_mm": round(self.penetration_mm, 3), "inside": self.inside}


def _disconnect(p, cid: int) -> None:
    if p.isConnected(physicsClientId=cid):
        p.disconnect(physicsClientId=cid)


class World:
    """One pybullet client (DIRECT mode: no GUI), reused scene after scene by one worker."""

    def __init__(self, time_step_s: float = 1.0 / 240.0):
        self.p = _pybullet()
        with _quiet_stdout():
            self.cid = self.p.connect(self.p.DIRECT)
        self.time_step_s = float(time_step_s)
        self._shapes: dict = {}
        self._finalizer = weakref.finalize(self, _disconnect, self.p, self.cid)   # a dropped world disconnects

    def close(self) -> None:
        """Disconnect from the simulator (once; also when the world is garbage-collected)."""
        self._finalizer()
        self.cid = None

    def _reset(self) -> None:
        p = self.p
        p.resetSimulation(physicsClientId=self.cid)
        self._shapes.clear()                   # shapes do not survive a reset
        p.setGravity(0, 0, -GRAVITY, physicsClientId=self.cid)
        p.setTimeStep(self.time_step_s, physicsClientId=self.cid)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, numSolverIterations=SOLVER_ITERATIONS,
                                    physicsClientId=self.cid)

    def _static_box(self, half_m, pos_m, friction: float) -> int:
        p = self.p
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_m), physicsClientId=self.cid)
        uid = p.createMultiBody(0, shape, basePosition=list(pos_m), physicsClientId=self.cid)
        p.changeDynamics(uid, -1, lateralFriction=friction, physicsClientId=self.cid)
        return uid

    def _surface(self, bin_mm: tuple | None, friction: float) -> list[int]:
        """The plane (a thick box whose top is z = 0) and, with ``bin_mm`` = (inner x, inner y, wall height) or
        (inner side, wall height), four walls around the origin."""
        ids = [self._static_box((50.0, 50.0, 0.5), (0.0, 0.0, -0.5), friction)]
        if bin_mm is not None:
            sx_m, sy_m, height = (v / MM for v in _bin_xyh(bin_mm))
            t = 0.05                                       # 50 mm thick walls (no tunnelling), outside the inside
            for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                half = (t / 2, sy_m / 2 + t, height / 2) if sx else (sx_m / 2 + t, t / 2, height / 2)
                pos = (sx * (sx_m / 2 + t / 2), sy * (sy_m / 2 + t / 2), height / 2)
                ids.append(self._static_box(half, pos, friction))
        return ids

    def _body(self, b: Body, R: np.ndarray, t_mm, friction: float, restitution: float,
              rolling_friction: float = 0.005) -> int:
        """Add body ``b`` at pose (R, t mm); its collision shape is made once per scene."""
        p = self.p
        if b.collision is not None:
            key = str(b.collision)
            if key not in self._shapes:
                self._shapes[key] = p.createCollisionShape(p.GEOM_MESH, fileName=key, physicsClientId=self.cid)
        else:                                              # a convex shape: the hull of its vertices
            v = np.ascontiguousarray(b.vertices, np.float64)
            key = hashlib.sha1(v.tobytes()).hexdigest()
            if key not in self._shapes:
                self._shapes[key] = p.createCollisionShape(p.GEOM_MESH, vertices=(v / MM).tolist(),
                                                           physicsClientId=self.cid)
        uid = p.createMultiBody(b.mass, self._shapes[key], basePosition=[float(c) / MM for c in t_mm],
                                baseOrientation=_quaternion(R), baseInertialFramePosition=[0, 0, 0],
                                physicsClientId=self.cid)
        p.changeDynamics(uid, -1, lateralFriction=friction, restitution=restitution,
                         rollingFriction=rolling_friction, spinningFriction=rolling_friction,
                         collisionMargin=COLLISION_MARGIN_M, physicsClientId=self.cid)
        return uid

    def drop(self, bodies: list[Body], rng: np.random.Generator, area_mm: float, bin_mm: tuple | None = None,
             max_seconds: float = 8.0, rest_speed_mm_s: float = 5.0, rest_spin_deg_s: float = 5.0,
             friction: float = 0.6, restitution: float = 0.1, drop_height_mm: float = 5.0,
             rolling_friction: float = 0.005) -> SimResult:
        """Drop ``bodies`` from random poses above the plane (x, y uniform over a square of side ``area_mm``, or
        the bin's inside (``bin_mm``: inner x, inner y, wall height, or inner side, wall height), less each
        body's radius; each body's bounding sphere ``drop_height_mm`` above the plane, and 5 mm above those it
        overlaps in x, y, so no two start in contact and none falls far) and simulate until every body is at
        rest (checked every 0.1 s) or ``max_seconds`` have passed. ``rolling_friction`` (rolling and spinning
        resistance) stops balls and cylinders rolling on for ever. The penetration reported is between a body
        and anything."""
        p = self.p
        self._reset()
        static = self._surface(bin_mm, friction)
        side_x, side_y = _bin_xyh(bin_mm)[:2] if bin_mm is not None else (area_mm, area_mm)
        ids: list[int] = []
        spheres: list[tuple[float, float, float, float]] = []
        gap = 5.0                                         # mm between bounding spheres at the start
        for b in bodies:
            r = b.radius
            half = np.array([max(side_x / 2 - r, 0.0), max(side_y / 2 - r, 0.0)])
            x, y = rng.uniform(-half, half, size=2)
            z = r + drop_height_mm
            for (x2, y2, z2, r2) in spheres:              # above every earlier sphere it overlaps in x, y
                if np.hypot(x - x2, y - y2) < r + r2 + gap:
                    z = max(z, z2 + r2 + r + gap)
            spheres.append((x, y, z, r))
            ids.append(self._body(b, random_rotation(rng), (x, y, z), friction, restitution, rolling_friction))
        check_every = max(1, round(0.1 / self.time_step_s))
        steps, max_steps = 0, int(round(max_seconds / self.time_step_s))
        lin = spin = float("inf")
        while steps < max_steps:
            for _ in range(check_every):
                p.stepSimulation(physicsClientId=self.cid)
            steps += check_every
            lin, spin = self._speeds(ids)
            if lin < rest_speed_mm_s and spin < rest_spin_deg_s:
                break
        poses = []
        for uid in ids:
            pos, quat = p.getBasePositionAndOrientation(uid, physicsClientId=self.cid)
            R = np.asarray(p.getMatrixFromQuaternion(quat), np.float64).reshape(3, 3)
            poses.append((R, np.asarray(pos, np.float64) * MM))
        pen = self._penetration(ids, ids + static)
        inside = all(abs(t[0]) <= side_x / 2 and abs(t[1]) <= side_y / 2 for _, t in poses)
        return SimResult(poses, bool(lin < rest_speed_mm_s and spin < rest_spin_deg_s), lin, spin,
                         steps * self.time_step_s, pen, inside)

    def penetration(self, bodies: list[Body], poses: list, bin_mm: tuple | None = None) -> float:
        """The deepest overlap (mm, >= 0) of ``bodies`` at ``poses`` ((R_m2w, t_m2w mm) each, e.g. placed by
        :func:`place_on_surface`) between two bodies or with the plane and walls, by the simulator's closest
        points, without simulating."""
        self._reset()
        static = self._surface(bin_mm, 0.6)
        ids = [self._body(b, R, t, 0.6, 0.1) for b, (R, t) in zip(bodies, poses)]
        return self._penetration(ids, ids + static)

    def _speeds(self, ids) -> tuple[float, float]:
        lin = spin = 0.0
        for uid in ids:
            v, w = self.p.getBaseVelocity(uid, physicsClientId=self.cid)
            lin = max(lin, float(np.linalg.norm(v)) * MM)
            spin = max(spin, float(np.degrees(np.linalg.norm(w))))
        return lin, spin

    def _penetration(self, moving, everything) -> float:
        """The deepest overlap (mm) between a body of ``moving`` and any other of ``everything`` (the static
        plane and walls touch each other by construction), by the simulator's closest points."""
        deepest = 0.0
        for i, a in enumerate(moving):
            for b in everything[i + 1:]:
                for pt in self.p.getClosestPoints(a, b, 0.0, physicsClientId=self.cid):
                    deepest = max(deepest, -float(pt[8]) * MM)
        return deepest


def _bin_xyh(bin_mm) -> tuple[float, float, float]:
    """(inner x, inner y, wall height) mm of a bin given as those three or as (inner side, wall height)."""
    v = [float(x) for x in bin_mm]
    return (v[0], v[1], v[2]) if len(v) == 3 else (v[0], v[0], v[1])


_STABLE: dict = {}                 # mesh content digest -> (transforms, probabilities): computed once a process
_STABLE_MAX = 64                   # entries kept (procedural distractors are new meshes every scene)


def stable_poses(vertices_mm: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's stable resting poses on a plane (trimesh, from its convex hull): (n, 4, 4) transforms that put
    the mesh on z = 0 (translations in mm) and their (n,) probabilities; computed once per mesh and process (the
    last 64 meshes are kept)."""
    v = np.ascontiguousarray(vertices_mm, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    key = hashlib.sha1(v.tobytes() + f.tobytes()).hexdigest()
    if key not in _STABLE:
        hull = trimesh.Trimesh(v, f, process=False).convex_hull
        T, prob = trimesh.poses.compute_stable_poses(hull, n_samples=1, sigma=0.0)
        if len(_STABLE) >= _STABLE_MAX:
            _STABLE.pop(next(iter(_STABLE)))
        _STABLE[key] = (np.asarray(T, np.float64), np.asarray(prob, np.float64))
    T, prob = _STABLE[key]
    return T.copy(), prob.copy()


def place_on_surface(bodies: list[Body], rng: np.random.Generator, area_mm: float,
                     upright: bool = False, max_tries: int = 100) -> list:
    """Poses ``(R_m2w, t_m2w mm)`` on the plane without simulation: each body upright (its mesh frame's z up,
    lifted to rest on z = 0) or in one of its stable poses drawn by probability, at a random yaw and a random
    position in the square of side ``area_mm`` whose footprint circle overlaps no earlier one (redrawn up to
    ``max_tries`` times; then placed anyway, beside the others)."""
    placed: list = []
    out = []
    for b in bodies:
        if upright:
            T0 = np.eye(4)
            T0[2, 3] = -float(b.vertices[:, 2].min())
        else:
            T, prob = stable_poses(b.vertices, b.faces)
            T0 = T[int(rng.choice(len(prob), p=prob / prob.sum()))]
        yaw = rng.uniform(0.0, 2 * np.pi)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        R = Rz @ T0[:3, :3]
        v = b.vertices @ R.T
        centre = (v[:, :2].max(0) + v[:, :2].min(0)) / 2
        r = float(np.linalg.norm(v[:, :2] - centre, axis=1).max())
        half = max(area_mm / 2 - r, 0.0)
        for _ in range(max_tries):
            xy = rng.uniform(-half, half, size=2)
            if all(np.linalg.norm(xy - c) > r + rc for c, rc in placed):
                break
        placed.append((xy, r))
        t = np.array([xy[0] - centre[0], xy[1] - centre[1], -float(v[:, 2].min())])
        out.append((R, t))
    return out
