"""The Python entry points users and checks call (docs/design.md, "Python entry points") keep their module paths,
names and argument order, and answer a small known case."""
import inspect

import numpy as np

from datagen.keypoints import farthest_point_sampling, object_keypoints
from datagen.targets import vector_field
from innovcnn.metrics import add, adds, proj
from innovcnn.pnp import solve_pnp
from innovcnn.voting import ransac_voting


def _args(f):
    return list(inspect.signature(f).parameters)


def test_names_and_argument_order():
    assert _args(farthest_point_sampling)[:2] == ["points", "num"]
    assert _args(object_keypoints)[:3] == ["points", "num_fps", "include_center"]
    assert _args(vector_field)[:2] == ["mask", "kpts_2d"]
    assert _args(add)[:5] == _args(adds)[:5] == ["R_est", "t_est", "R_gt", "t_gt", "pts"]
    assert _args(proj)[:6] == ["R_est", "t_est", "R_gt", "t_gt", "K", "pts"]
    assert _args(ransac_voting)[:2] == ["mask", "field"]
    assert _args(solve_pnp)[:4] == ["kpts_3d", "kpts_2d", "K", "cov"]


def test_known_answers():
    m = np.zeros((3, 3), bool)
    m[1, 1] = True
    f = vector_field(m, np.array([[4.0, 5.0]]))                    # from pixel (1, 1) to (4, 5): (3, 4) / 5
    assert f.shape == (2, 3, 3) and f.dtype == np.float32 and np.array_equal(f[:, 1, 1], np.float32([0.6, 0.8]))
    assert np.count_nonzero(f) == 2                                  # zero outside the mask
    pts = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    t = np.array([0.0, 0.0, 500.0])
    assert add(np.eye(3), t + [0, 0, 2.0], np.eye(3), t, pts) == 2.0   # every point 2 mm off
    assert object_keypoints(np.array([[0.0, 0, 0], [2, 0, 0], [1, 3, 0]]), 1).tolist()[-1] == [1.0, 1.5, 0.0]
