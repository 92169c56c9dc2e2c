"""Tests of innovcnn.nets.losses against plain-loop references and on degenerate masks."""
import math

import pytest
import torch

from innovcnn.nets.losses import innovation_loss, masked_smooth_l1, pvnet_loss


def _smooth_l1(d: float, beta: float) -> float:
    a = abs(d)
    if beta == 0:
        return a
    return 0.5 * a * a / beta if a < beta else a - 0.5 * beta


def _reference(pred, target, mask, beta, norm="image"):
    """Plain python loops: per image sum over mask pixels and channels / (C * mask pixels), batch mean; with
    ``norm="batch"`` the batch's sum / (C * the batch's mask pixels)."""
    B, C, H, W = pred.shape
    total, all_num, all_px = 0.0, 0.0, 0.0
    for b in range(B):
        num, npx = 0.0, 0.0
        for i in range(H):
            for j in range(W):
                m = float(mask[b, i, j])
                if m == 0:
                    continue
                npx += m
                for c in range(C):
                    num += m * _smooth_l1(float(pred[b, c, i, j] - target[b, c, i, j]), beta)
        total += num / (C * npx) if npx > 0 else 0.0
        all_num, all_px = all_num + num, all_px + npx
    if norm == "batch":
        return all_num / (C * all_px) if all_px > 0 else 0.0
    return total / B


@pytest.fixture
def small():
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(3, 4, 5, 6, generator=g, dtype=torch.float64) * 2
    target = torch.randn(3, 4, 5, 6, generator=g, dtype=torch.float64)
    mask = torch.rand(3, 5, 6, generator=g) > 0.5
    mask[1] = False  # an image with an empty mask contributes 0 and still counts in the mean
    mask[2, 0, 0] = True
    return pred, target, mask


@pytest.mark.parametrize("beta", [1.0, 0.5, 0.0])
def test_masked_smooth_l1_matches_loop(small, beta):
    pred, target, mask = small
    got = masked_smooth_l1(pred, target, mask, beta=beta)
    assert got.dtype == torch.float64
    assert math.isclose(got.item(), _reference(pred, target, mask, beta), rel_tol=1e-12)
    # (B, 1, H, W) masks and 0/1 float masks give the same value.
    assert math.isclose(masked_smooth_l1(pred, target, mask[:, None], beta).item(), got.item(), rel_tol=1e-12)
    assert math.isclose(masked_smooth_l1(pred, target, mask.double(), beta).item(), got.item(), rel_tol=1e-12)


@pytest.mark.parametrize("beta", [1.0, 0.1])
def test_masked_smooth_l1_batch_normalisation(small, beta):
    """clean-pvnet's normalisation: one sum over the batch over C x the batch's mask pixels; differs from the
    per-image mean when masks differ in size; an all-empty batch gives 0."""
    pred, target, mask = small
    got = masked_smooth_l1(pred, target, mask, beta=beta, norm="batch")
    assert math.isclose(got.item(), _reference(pred, target, mask, beta, "batch"), rel_tol=1e-12)
    assert abs(got.item() - masked_smooth_l1(pred, target, mask, beta=beta).item()) > 1e-3
    assert masked_smooth_l1(pred, target, torch.zeros_like(mask), norm="batch").item() == 0.0
    with pytest.raises(ValueError, match="norm"):
        masked_smooth_l1(pred, target, mask, norm="pixel")


def test_masked_smooth_l1_fractional_weights(small):
    pred, target, _ = small
    w = torch.rand(3, 5, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    assert math.isclose(masked_smooth_l1(pred, target, w).item(), _reference(pred, target, w, 1.0), rel_tol=1e-12)


def test_masked_smooth_l1_empty_masks_and_gradients(small):
    pred, target, mask = small
    pred = pred.clone().requires_grad_(True)
    target = target.clone().requires_grad_(True)
    zero = masked_smooth_l1(pred, target, torch.zeros_like(mask))
    assert zero.item() == 0.0
    zero.backward()
    assert torch.count_nonzero(pred.grad) == 0
    pred.grad = None
    masked_smooth_l1(pred, target, mask).backward()
    assert torch.isfinite(pred.grad).all()
    assert torch.count_nonzero(pred.grad[1]) == 0  # the empty-mask image
    assert torch.count_nonzero(pred.grad[0].sum(0)[~mask[0]]) == 0  # pixels outside the mask
    assert target.grad is None  # targets are constants


def test_masked_smooth_l1_bad_shapes():
    with pytest.raises(ValueError, match="must be equal"):
        masked_smooth_l1(torch.zeros(1, 2, 4, 4), torch.zeros(1, 3, 4, 4), torch.ones(1, 4, 4))
    with pytest.raises(ValueError, match="mask shape"):
        masked_smooth_l1(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 4), torch.ones(1, 4, 5))


def _pvnet_out(B=2, K=3, H=8, W=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"seg": torch.randn(B, 2, H, W, generator=g), "vertex": torch.randn(B, 2 * K, H, W, generator=g)}


def test_pvnet_loss_terms():
    out = _pvnet_out()
    g = torch.Generator().manual_seed(1)
    mask = torch.rand(2, 8, 8, generator=g) > 0.4
    vgt = torch.randn(2, 6, 8, 8, generator=g) * mask[:, None]
    total, parts = pvnet_loss(out, mask, vgt)
    assert torch.isfinite(total)
    # Cross-entropy written out: mean over pixels of -log softmax at the label.
    logp = out["seg"].log_softmax(1)
    ce = -torch.where(mask, logp[:, 1], logp[:, 0]).mean()
    torch.testing.assert_close(parts["seg"], ce)
    ref = _reference(out["vertex"].double(), vgt.double(), mask, 1.0)
    assert math.isclose(parts["vertex"].item(), ref, rel_tol=1e-5)
    torch.testing.assert_close(total, parts["seg"] + parts["vertex"])


def test_pvnet_loss_perfect_and_empty():
    mask = torch.zeros(2, 8, 8, dtype=torch.bool)
    mask[0, 2:5, 3:6] = True
    vgt = torch.randn(2, 6, 8, 8) * mask[:, None]
    seg = torch.where(mask[:, None], torch.tensor([-20.0, 20.0]).view(1, 2, 1, 1),
                      torch.tensor([20.0, -20.0]).view(1, 2, 1, 1))
    total, parts = pvnet_loss({"seg": seg, "vertex": vgt.clone()}, mask, vgt)
    assert parts["vertex"].item() == 0.0 and parts["seg"].item() < 1e-6
    # Both images without object: finite, field term 0.
    empty = torch.zeros_like(mask)
    total, parts = pvnet_loss(_pvnet_out(), empty, torch.zeros(2, 6, 8, 8))
    assert torch.isfinite(total) and parts["vertex"].item() == 0.0
    with pytest.raises(ValueError, match="mask shape"):
        pvnet_loss(_pvnet_out(), torch.zeros(2, 8, 9, dtype=torch.bool), torch.zeros(2, 6, 8, 8))


def test_innovation_loss():
    g = torch.Generator().manual_seed(2)
    B, C, H, W = 2, 6, 8, 8
    mask = torch.rand(B, H, W, generator=g) > 0.5
    state_gt = torch.randn(B, C, H, W, generator=g) * mask[:, None]
    state = (state_gt + 0.3 * torch.randn(B, C, H, W, generator=g)) * mask[:, None]
    innov = torch.randn(B, C, H, W, generator=g, requires_grad=True)
    rec = torch.randn(B, C, H, W, generator=g, requires_grad=True)
    state.requires_grad_(True)
    total, parts = innovation_loss(innov, rec, state, state_gt, mask, gamma=10.0)
    ref_innov = _reference(innov.detach().double(), (state - state_gt).detach().double(), mask, 1.0)
    ref_state = _reference(rec.detach().double(), state.detach().double(), mask, 1.0)
    assert math.isclose(parts["l_innov"].item(), ref_innov, rel_tol=1e-5)
    assert math.isclose(parts["l_state"].item(), ref_state, rel_tol=1e-5)
    torch.testing.assert_close(total, parts["l_innov"] + 10.0 * parts["l_state"])
    total.backward()
    assert innov.grad.abs().sum() > 0 and rec.grad.abs().sum() > 0
    assert state.grad is None  # X(t) and X_true are constants of the loss

    # The exact gradient and a perfect reconstruction give 0; no autoencoder: L_state = 0.
    perfect, parts = innovation_loss((state - state_gt).detach(), state.detach(), state, state_gt, mask)
    assert perfect.item() == 0.0
    total, parts = innovation_loss(innov, None, state, state_gt, mask, gamma=10.0)
    assert parts["l_state"].item() == 0.0 and math.isclose(total.item(), ref_innov, rel_tol=1e-5)
