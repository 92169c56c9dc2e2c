"""3D keypoints of an object: farthest point sampling (FPS) on the mesh vertices, plus the bounding-box centre.

Convention (docs/design.md, Poses and keypoints; clean-pvnet's ``init_center=True``): the set starts as
{bounding-box centre, (min + max) / 2}; ``num`` times, add the point whose squared distance to the nearest member
of the set is largest (ties: the lowest index); return the added points in the order added (the centre is not
among them). The keypoints of an object are those FPS points, then the centre as the last row. Units: those of
the input, millimetres in this project (model frame).
"""

from __future__ import annotations

import numpy as np

from .errors import DatagenError

__all__ = ["KeypointError", "farthest_point_sampling", "object_keypoints", "keypoints_json", "bbox_center"]


class KeypointError(DatagenError, ValueError):
    """The points have too few distinct members for the keypoints asked; with ``source`` (the mesh file) the
    message names it, the number of vertices and the number of keypoints."""

    def with_hint(self, hint: str) -> KeypointError:
        """This error with ``hint`` (the way out, e.g. the setting to lower) appended to its one line."""
        return KeypointError(f"{self}; {hint}")


def _check_points(points) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        raise ValueError("points is empty")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or infinite values")
    return pts


def bbox_center(points) -> np.ndarray:
    """(3,) float64: (min + max) / 2 of ``points`` (N, 3)."""
    pts = _check_points(points)
    return (pts.min(axis=0) + pts.max(axis=0)) / 2.0


def _sq_dist(pts: np.ndarray, q: np.ndarray) -> np.ndarray:
    # written out so that every implementation summing dx*dx + dy*dy + dz*dz in this order gets the same bits
    dx = pts[:, 0] - q[0]
    dy = pts[:, 1] - q[1]
    dz = pts[:, 2] - q[2]
    return dx * dx + dy * dy + dz * dz


def _too_few_points(num: int, picked: int, n_points: int, source: str | None) -> KeypointError:
    """The error of an FPS that found only ``picked`` of the ``num`` points asked among ``n_points``; one line
    naming ``source`` (a mesh file) and the numbers when given."""
    if source is None:
        return KeypointError(f"cannot pick {num} farthest points: only {picked} of the {n_points} points are "
                             "distinct from each other and from the bounding-box centre")
    return KeypointError(f"{source}: {n_points} vertices, too few for {num} FPS keypoints (only {picked} are "
                         "distinct from each other and from the bounding-box centre)")


def farthest_point_sampling(points, num: int, source: str | None = None) -> np.ndarray:
    """Deterministic FPS initialised with the bounding-box centre.

    Args:
        points: (N, 3) float, e.g. mesh vertices in mm.
        num: number of points to pick, >= 0.
        source: what the points are (a mesh file), named by the error.
    Returns:
        (num, 3) float64, the picked points in the order picked (the centre is not among them).
    Raises:
        ValueError: bad shape, empty or non-finite points, negative ``num``, or ``num`` larger than the number
            of points that are distinct from each other and from the centre (the next pick would repeat a
            member of the set, i.e. every remaining distance is 0).
    Cost: O(N * num) time, O(N) memory.
    """
    pts = _check_points(points)
    num = int(num)
    if num < 0:
        raise ValueError(f"num must be >= 0, got {num}")
    center = (pts.min(axis=0) + pts.max(axis=0)) / 2.0
    d = _sq_dist(pts, center)  # squared distance of each point to its nearest set member
    out = np.empty((num, 3), dtype=np.float64)
    for i in range(num):
        j = int(np.argmax(d))  # first maximum: lowest index on ties
        if d[j] <= 0.0:
            raise _too_few_points(num, i, len(pts), source)
        out[i] = pts[j]
        np.minimum(d, _sq_dist(pts, pts[j]), out=d)
    return out


def object_keypoints(points, num_fps: int = 8, include_center: bool = True,
                     source: str | None = None) -> np.ndarray:
    """The object's 3D keypoints: ``num_fps`` FPS points, then the bounding-box centre when ``include_center``.

    Args:
        points: (N, 3) float, mesh vertices (mm, model frame).
        source: the mesh file, named by the error of a mesh with too few vertices.
    Returns:
        (K, 3) float64 with K = num_fps + include_center.
    """
    fps = farthest_point_sampling(points, num_fps, source)
    if not include_center:
        return fps
    return np.concatenate([fps, bbox_center(points)[None, :]], axis=0)


def keypoints_json(points, num_fps: int = 8, include_center: bool = True, source: str | None = None) -> dict:
    """The ``keypoints.json`` entry of one object (and the output of ``datagen keypoints --json``); ``source``:
    the mesh file, named by the error of a mesh with too few vertices.

    Returns:
        {"fps": [[x, y, z], ...] (num_fps rows), "center": [x, y, z] or None, "units": "mm"}
    """
    fps = farthest_point_sampling(points, num_fps, source)
    center = bbox_center(points) if include_center else None
    return {"fps": [[float(v) for v in row] for row in fps],
            "center": None if center is None else [float(v) for v in center],
            "units": "mm"}
