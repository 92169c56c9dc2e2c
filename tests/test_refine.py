"""Algorithm 1 with an oracle innovation converges; innovation training steps T or 1 times per batch."""
import dataclasses

import numpy as np
import pytest
import torch

from datagen.targets import vector_field
from innovcnn.config import InnovTrainConfig
from innovcnn.infer.refine import innovation_norm, refine
from innovcnn.metrics import add, state_distance
from innovcnn.nets.innovation import InnovationCNN
from innovcnn.pnp import solve_pnp


def oracle_innovation(X_gt):
    """The true gradient of Phi = 1/2 |X - X_gt|^2: F(X) = X - X_gt."""
    return lambda X: X - X_gt
from innovcnn.train.steps import innov_step
from innovcnn.voting import ransac_voting

K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]]) / 4
K[2, 2] = 1.0
K[0, 2], K[1, 2] = (325.2611 + 0.5) / 4 - 0.5, (242.04899 + 0.5) / 4 - 0.5


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    kp3 = np.concatenate([rng.uniform(-50, 50, (8, 3)), np.zeros((1, 3))])
    ang = rng.normal(size=3) * 0.6
    import cv2
    R, _ = cv2.Rodrigues(ang)
    t = np.array([10.0, -5.0, 700.0])
    uv = (kp3 @ R.T + t) @ K.T
    kpts = uv[:, :2] / uv[:, 2:]
    H, W = 120, 160
    yy, xx = np.mgrid[:H, :W]
    c = kpts[-1]
    mask = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < 18 ** 2
    return kp3, R, t, kpts, mask


def test_oracle_refinement_converges_and_recovers_pose():
    kp3, R, t, kpts, mask = _scene()
    rng = np.random.default_rng(1)
    X_gt = torch.from_numpy(vector_field(mask, kpts))[None]
    X0 = torch.from_numpy(vector_field(mask, kpts + rng.normal(0, 4.0, kpts.shape)))[None]
    X0 = X0 + 0.2 * torch.randn(X0.shape, generator=torch.Generator().manual_seed(0)) * torch.from_numpy(mask)
    m = torch.from_numpy(mask)[None]
    sds = []
    res = refine(X0, m, oracle_innovation(X_gt), alpha=0.1, t_max=150, tol=1e-6,
                 callback=lambda it, X, active: sds.append(float(state_distance(X[0], X_gt[0], m[0]))))
    sds = np.array(sds)
    assert (np.diff(sds) < 0).all(), "SD must fall monotonically"
    assert np.allclose(sds[1:41] / sds[:40], 0.81, rtol=1e-4)      # (1 - alpha)^2 per step (float32 after)
    assert sds[-1] < 1e-8 * sds[0]
    kp_est, cov = ransac_voting(m, res.X, seed=0)
    R_est, t_est = solve_pnp(kp3, kp_est[0].double().numpy(), K, cov=cov[0].double().numpy())
    assert add(R_est, t_est, R, t, kp3) < 0.01 * 100.0


def test_refine_stops_at_tolerance_and_freezes_state():
    kp3, R, t, kpts, mask = _scene(2)
    X_gt = torch.from_numpy(vector_field(mask, kpts))[None].repeat(2, 1, 1, 1)
    X0 = X_gt.clone()
    X0[1] = X0[1] * 0.5                               # image 0 starts converged, image 1 does not
    m = torch.from_numpy(mask)[None].repeat(2, 1, 1)
    res = refine(X0, m, oracle_innovation(X_gt), alpha=0.5, t_max=50, tol=1e-4)
    assert bool(res.converged.all())
    assert res.iterations[0] == 0 and res.iterations[1] > 5
    assert torch.equal(res.X[0], X0[0])
    assert float(innovation_norm(res.X - X_gt, m)[1]) < 1e-4


class _CountingAdam(torch.optim.Adam):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.count = 0

    def step(self, *a, **k):
        self.count += 1
        return super().step(*a, **k)


@pytest.mark.parametrize("backprop, expected", [("each", 3), ("end", 1)])
def test_backprop_each_steps_T_times(backprop, expected):
    torch.manual_seed(0)
    net = InnovationCNN(num_keypoints=2, width=0.25)
    opt = _CountingAdam(net.parameters(), lr=1e-3)
    tc = dataclasses.replace(InnovTrainConfig(), T=3, backprop=backprop)
    img = torch.randn(2, 3, 32, 40)
    mask = torch.zeros(2, 32, 40, dtype=torch.long)
    mask[:, 8:24, 10:30] = 1
    kp = torch.tensor([[[20.0, 16.0], [5.0, 2.0]]]).repeat(2, 1, 1)
    from innovcnn.fields import vector_field_torch
    Xgt = vector_field_torch(mask, kp)
    X0 = vector_field_torch(mask, kp + 3.0)
    losses, steps = innov_step(net, opt, img, X0, Xgt, mask, tc)
    assert steps == expected and opt.count == expected and len(losses) == 3
    assert all(np.isfinite(l["loss"]) for l in losses)


def test_update_true_follows_the_true_gradient():
    """With update: true the state after T updates is X_gt + (1 - alpha)^T (X0 - X_gt), whatever F says."""
    torch.manual_seed(0)
    net = InnovationCNN(num_keypoints=1, width=0.25)
    seen = []

    class Spy(torch.nn.Module):
        def forward(self, img, X):
            seen.append(X.clone())
            return net(img, X)
    tc = dataclasses.replace(InnovTrainConfig(), T=3, alpha=0.5, update="true")
    img = torch.randn(1, 3, 32, 40)
    mask = torch.ones(1, 32, 40, dtype=torch.long)
    Xgt = torch.nn.functional.normalize(torch.randn(1, 2, 32, 40), dim=1)
    X0 = torch.nn.functional.normalize(torch.randn(1, 2, 32, 40), dim=1)
    innov_step(Spy(), torch.optim.SGD(net.parameters(), lr=0.0), img, X0, Xgt, mask, tc)
    for t, X in enumerate(seen):
        assert torch.allclose(X, Xgt + 0.5 ** t * (X0 - Xgt), atol=1e-6)


def test_refine_leaves_every_pixel_outside_the_mask_unchanged():
    """F is non-zero everywhere; the state moves inside the mask only, at every iteration (the update is
    masked), and X0's values outside the mask are dropped (the state lives in the mask)."""
    g = torch.Generator().manual_seed(3)
    B, C, H, W = 2, 6, 12, 16
    mask = torch.rand(B, H, W, generator=g) > 0.5
    inside = mask[:, None].expand(B, C, H, W)
    X0 = torch.randn(B, C, H, W, generator=g) * inside
    drift = torch.randn(B, C, H, W, generator=g) + 0.5

    def F(X):
        return 0.2 * X + drift                                   # non-zero outside the mask too

    states = []
    res = refine(X0, mask, F, alpha=0.3, t_max=6, tol=0.0, callback=lambda t, X, active: states.append(X.clone()))
    assert len(states) == 7 and int(res.iterations.min()) == 6
    for X in states + [res.X]:
        assert torch.equal(X[~inside], X0[~inside])              # zero before, zero after: not one pixel moved
    assert bool((res.X[inside] != X0[inside]).all())             # while every pixel inside did
    noisy = refine(X0 + 5.0 * ~inside, mask, F, alpha=0.3, t_max=6, tol=0.0)
    assert torch.equal(noisy.X, res.X)                           # values outside the mask never enter
