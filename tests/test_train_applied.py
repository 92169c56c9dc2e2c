"""Training settings observed where they act, not where they are computed: gamma in the loss and in what the
optimiser changes, the keypoint noise of ``init: gt_noise`` in the states the trainer feeds the net, and the
Innovation CNN's resume against an uninterrupted run (the same losses, step by step)."""
import copy
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from bop_fixture import write_tiny_bop

import innovcnn.train.steps as steps_mod
from innovcnn.config import InnovTrainConfig, PVNetTrainConfig
from innovcnn.fields import vector_field_torch
from innovcnn.nets.innovation import InnovationCNN
from innovcnn.nets.losses import masked_smooth_l1
from innovcnn.train.loop import train
from innovcnn.train.steps import innov_step


@pytest.fixture(autouse=True)
def one_thread():
    """These nets are tiny: one thread trains them as fast as two, and many times faster than two while another
    process holds a core (measured here: 3.6 s against 96 s for three of these tests)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("applied")
    write_tiny_bop(root, n_images=12, split="train_render", seed=3, size=(240, 320))
    return root


@pytest.fixture(scope="module")
def four_images(tmp_path_factory):
    root = tmp_path_factory.mktemp("four")
    write_tiny_bop(root, n_images=4, split="train_render", seed=4, size=(120, 160))
    return root


def _fixed_batch():
    g = torch.Generator().manual_seed(5)
    img = torch.randn(2, 3, 32, 40, generator=g)
    mask = torch.zeros(2, 32, 40, dtype=torch.long)
    mask[0, 6:26, 8:30] = 1
    mask[1, 10:30, 4:20] = 1
    kp = torch.tensor([[[20.0, 16.0], [5.0, 2.0]], [[12.0, 20.0], [30.0, 8.0]]])
    return img, mask, vector_field_torch(mask, kp + 2.5), vector_field_torch(mask, kp)


@pytest.mark.parametrize("gamma", [0.0, 3.0])
def test_innov_step_applies_gamma(gamma):
    """On a fixed batch the recorded loss is L_innov + gamma L_state of this very net (computed here from its
    output), and the optimiser moves the autoencoder's decoder, which only L_state reaches, iff gamma > 0."""
    torch.manual_seed(0)
    net = InnovationCNN(num_keypoints=2, width=0.25)
    before = copy.deepcopy(net)
    img, mask, X0, Xgt = _fixed_batch()
    m = mask.float().unsqueeze(1)
    with torch.no_grad():
        out = copy.deepcopy(net)(img, X0 * m)
    l_innov = float(masked_smooth_l1(out["innov"], X0 * m - Xgt, mask))
    l_state = float(masked_smooth_l1(out["state_rec"], X0 * m, mask))
    assert l_state > 0.01 and l_innov > 0.01                       # both terms matter on this batch
    tc = dataclasses.replace(InnovTrainConfig(), T=1, gamma=gamma, backprop="each")
    losses, steps = innov_step(net, torch.optim.Adam(net.parameters(), lr=1e-3), img, X0, Xgt, mask, tc)
    assert steps == 1
    assert losses[0]["l_innov"] == pytest.approx(l_innov, rel=1e-5)
    assert losses[0]["l_state"] == pytest.approx(l_state, rel=1e-5)
    assert losses[0]["loss"] == pytest.approx(l_innov + gamma * l_state, rel=1e-5)
    dec = dict(before.autoencoder.decoder.named_parameters())
    moved = [n for n, p in net.autoencoder.decoder.named_parameters() if not torch.equal(p, dec[n])]
    est = dict(before.estimator.named_parameters())
    assert any(not torch.equal(p, est[n]) for n, p in net.estimator.named_parameters())   # the step happened
    assert bool(moved) is (gamma > 0), moved


def _triangulate(field: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """(K, 2) keypoints recovered from a unit vector field (2K, H, W) over ``mask`` (H, W): the least-squares
    intersection of the lines through every mask pixel along its vector (exact for a true field)."""
    ys, xs = np.nonzero(mask.numpy())
    p = np.stack([xs, ys], 1).astype(np.float64)
    F = field.double().numpy()
    out = []
    for k in range(F.shape[0] // 2):
        v = np.stack([F[2 * k, ys, xs], F[2 * k + 1, ys, xs]], 1)
        keep = np.linalg.norm(v, axis=1) > 0.5
        n = np.stack([-v[keep, 1], v[keep, 0]], 1)                  # normals of the lines
        out.append(np.linalg.lstsq(n, (n * p[keep]).sum(1), rcond=None)[0])
    return np.array(out)


def _icfg(**kw):
    base = dict(epochs=3, batch_size=4, lr=1e-3, height=64, width=80, splits=["train_render"], num_workers=0,
                val_every=0, net_width=0.125, log_every=1, T=2, init="gt_noise", noise=0.02)
    base.update(kw)
    c = InnovTrainConfig(**base)
    c.augment = dataclasses.replace(c.augment, enable=False)
    return c


def test_gt_noise_states_carry_the_configured_noise(tiny_data, tmp_path, monkeypatch):
    """The X(0) that train() feeds the net is the field of keypoints moved by N(0, (noise x diagonal)^2):
    keypoints triangulated from X(0) and from the true field differ by that spread (per coordinate)."""
    seen = []
    orig = steps_mod.innov_step

    def spy(net, optimizer, img, X0, Xgt, mask, *a, **k):
        seen.append((X0.detach().clone(), Xgt.detach().clone(), mask.detach().clone()))
        return orig(net, optimizer, img, X0, Xgt, mask, *a, **k)

    monkeypatch.setattr(steps_mod, "innov_step", spy)
    c = _icfg(max_steps=6, noise=0.02)
    train("innov", tiny_data, tmp_path, 1, c, progress=False)
    assert len(seen) == 3
    diffs = []
    for X0, Xgt, mask in seen:
        for b in range(X0.shape[0]):
            if int(mask[b].sum()) < 20:
                continue
            diffs.append(_triangulate(X0[b], mask[b]) - _triangulate(Xgt[b], mask[b]))
    d = np.concatenate(diffs).ravel()
    sigma = 0.02 * math.hypot(64, 80)                                  # 2.05 px
    assert len(d) >= 150
    # 216 values: the std's standard error is 1 / sqrt(2 * 216) = 4.8 %; measured 0.90 sigma; allowed +-25 %
    assert abs(d.std() / sigma - 1) < 0.25, (d.std(), sigma)
    assert abs(d.mean()) < 0.3 * sigma
    # the triangulation itself adds nothing: known keypoints come back from their field
    mask = seen[0][2][0]
    kp = torch.tensor([[3.0, 4.0], [40.5, 30.25], [-20.0, 90.0]])
    assert np.abs(_triangulate(vector_field_torch(mask[None], kp[None])[0], mask) - kp.numpy()).max() < 1e-3


def test_gt_noise_state_spread():
    """gt_noise_state alone, on many keypoints: the spread is noise x the image diagonal, per coordinate."""
    g = torch.Generator().manual_seed(0)
    B, H, W = 64, 64, 80
    mask = torch.zeros(B, H, W, dtype=torch.long)
    mask[:, 20:30, 30:40] = 1
    kp = torch.rand(B, 9, 2, generator=g) * torch.tensor([float(W), float(H)])
    for noise in (0.02, 0.05):
        X0 = steps_mod.gt_noise_state(mask, kp, noise, torch.Generator().manual_seed(1))
        d = np.concatenate([_triangulate(X0[b], mask[b]) - kp[b].numpy() for b in range(B)]).ravel()
        sigma = noise * math.hypot(H, W)
        # 1152 values: standard error of the std 2.1 %; measured 1.04 sigma at noise 0.02; allowed +-10 %
        assert abs(d.std() / sigma - 1) < 0.1, (noise, d.std() / sigma)
        assert abs(d.mean()) < 0.1 * sigma


class _Killed(Exception):
    pass


def _losses(run):
    lines = [json.loads(l) for l in (run / "innov" / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    return [(l["step"], l["loss_per_update"]) for l in lines if "loss" in l]


def _resume_matches_uninterrupted(data, tmp_path, monkeypatch, init):
    """Two epochs of one batch (T = 2 updates each); run b is killed after epoch 1's checkpoint and resumed."""
    pv = None
    if init == "pvnet":
        p = PVNetTrainConfig(epochs=1, batch_size=4, height=32, width=40, splits=["train_render"], num_workers=0,
                             val_every=0, net_width=0.125, max_steps=1)
        p.augment = dataclasses.replace(p.augment, enable=False)
        train("pvnet", data, tmp_path / "p", 1, p, progress=False)
        pv = tmp_path / "p" / "pvnet" / "obj_000001" / "checkpoint.pt"
    c = _icfg(init=init, epochs=2, batch_size=4, height=32, width=40)
    c.augment = dataclasses.replace(c.augment, enable=True)               # augmentation draws resume too
    train("innov", data, tmp_path / "a", 1, c, pvnet_ckpt=pv, progress=False)
    orig, calls = steps_mod.innov_step, []

    def dies_in_epoch_2(*a, **k):                                           # killed after epoch 1's checkpoint
        calls.append(1)
        if len(calls) == 2:
            raise _Killed()
        return orig(*a, **k)

    monkeypatch.setattr(steps_mod, "innov_step", dies_in_epoch_2)
    with pytest.raises(_Killed):
        train("innov", data, tmp_path / "b", 1, c, pvnet_ckpt=pv, progress=False)
    monkeypatch.setattr(steps_mod, "innov_step", orig)
    train("innov", data, tmp_path / "b", 1, c, resume=True, pvnet_ckpt=pv, progress=False)
    a, b = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert [s for s, _ in a] == [2, 4] and [s for s, _ in b] == [s for s, _ in a]
    for (step, la), (_, lb) in zip(a, b):
        assert lb == pytest.approx(la, rel=1e-6, abs=1e-7), step


def test_innovation_resume_is_exact_from_pvnet(four_images, tmp_path, monkeypatch):
    _resume_matches_uninterrupted(four_images, tmp_path, monkeypatch, "pvnet")


def test_innovation_resume_is_exact_with_gt_noise(four_images, tmp_path, monkeypatch):
    _resume_matches_uninterrupted(four_images, tmp_path, monkeypatch, "gt_noise")
