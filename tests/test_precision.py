"""Precision: bf16 autocast and channels_last give fp32's loss within a stated tolerance, the fallback on a
CPU without bf16 units is fp32 with one log line, and ImageNet weights resolve from torch's hub cache."""
import logging

import pytest
import torch

from innovcnn.nets import precision as P
from innovcnn.nets.innovation import InnovationCNN
from innovcnn.nets.losses import innovation_loss, pvnet_loss
from innovcnn.nets.pvnet import PVNet
from innovcnn.nets.resnet import WeightsUnavailable, resolve_backbone_weights

CPU = torch.device("cpu")


def _batch(B=4, H=48, W=64, K=9):
    g = torch.Generator().manual_seed(0)
    img = torch.randn(B, 3, H, W, generator=g)
    mask = (torch.rand(B, H, W, generator=g) > 0.6).long()
    field = torch.nn.functional.normalize(torch.randn(B, 2 * K, H, W, generator=g), dim=1) * mask.unsqueeze(1)
    return img, mask, field


def _pvnet_loss(prec):
    torch.manual_seed(0)
    net = prec.prepare(PVNet(9, width=0.25)).train()
    img, mask, field = _batch()
    with prec.autocast():
        out = net(prec.input(img))
    return float(pvnet_loss({k: v.float() for k, v in out.items()}, mask, field)[0].detach())


def _innov_loss(prec):
    torch.manual_seed(0)
    net = prec.prepare(InnovationCNN(9, width=0.25)).train()
    img, mask, field = _batch()
    X = field.roll(1, dims=-1) * mask.unsqueeze(1)
    with prec.autocast():
        out = net(prec.input(img), prec.input(X))
    return float(innovation_loss(out["innov"].float(), out["state_rec"].float(), X, field, mask)[0].detach())


@pytest.mark.parametrize("loss_of", [_pvnet_loss, _innov_loss])
def test_channels_last_matches_nchw_in_fp32(loss_of):
    a = loss_of(P.resolve_precision("fp32", CPU, False))
    b = loss_of(P.resolve_precision("fp32", CPU, True))
    assert b == pytest.approx(a, rel=1e-5)


@pytest.mark.parametrize("loss_of", [_pvnet_loss, _innov_loss])
def test_bf16_loss_matches_fp32(loss_of):
    """bf16 keeps 8 bits of mantissa (relative step 2^-8 = 0.4%); through a net of ~20 layers the loss on a
    fixed batch agrees with fp32's within 2% (measured here: 0.009% for PVNet, 0.025% for the Innovation CNN)."""
    a = loss_of(P.resolve_precision("fp32", CPU, False))
    b = loss_of(P.Precision("bf16", "cpu", torch.bfloat16, True))   # autocast runs without bf16 units too
    assert b == pytest.approx(a, rel=2e-2)
    assert b != a                                   # the autocast really ran in bf16


def test_auto_and_fallback(monkeypatch, caplog):
    monkeypatch.setattr(P, "cpu_has_bf16", lambda: True)
    assert P.resolve_precision("auto", CPU).name == "bf16"
    monkeypatch.setattr(P, "cpu_has_bf16", lambda: False)
    assert P.resolve_precision("auto", CPU).name == "fp32"
    with caplog.at_level(logging.WARNING, logger="innovcnn.nets.precision"):
        p = P.resolve_precision("bf16", CPU)
    assert p.name == "fp32" and p.dtype is None
    assert len(caplog.records) == 1 and "no bf16" in caplog.records[0].getMessage()
    assert P.resolve_precision("fp16", CPU).name == "fp32"          # fp16 AMP is for CUDA
    assert P.resolve_precision("fp32", CPU, "auto").channels_last
    with pytest.raises(ValueError, match="precision"):
        P.resolve_precision("int8", CPU)


def test_imagenet_weights_from_the_hub_cache(tmp_path, monkeypatch):
    """``imagenet`` resolves to torchvision's file in $TORCH_HOME/hub/checkpoints (a torchvision-keyed file made
    here), and the backbone then holds exactly those weights."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    import torch.hub
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    ck = tmp_path / "hub" / "checkpoints"
    ck.mkdir(parents=True)
    torch.manual_seed(5)
    src = PVNet(9).encoder.backbone.state_dict()
    src = {k: v for k, v in src.items()}
    torch.save(src, ck / "resnet18-f37072fd.pth")
    path = resolve_backbone_weights("imagenet")
    assert path == str(ck / "resnet18-f37072fd.pth")
    torch.manual_seed(6)
    net = PVNet(9)
    net.encoder.load_torchvision_weights(path)
    got = net.encoder.backbone.state_dict()
    for k, v in src.items():
        if not k.startswith("fc."):
            assert torch.equal(got[k], v), k
    assert resolve_backbone_weights("/some/file.pth") == "/some/file.pth"


def test_imagenet_weights_unavailable_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    import torch.hub
    monkeypatch.setattr(torch.hub, "_hub_dir", None)

    def offline(url, dst, hash_prefix=None, progress=True):
        raise OSError("network is unreachable")

    with pytest.raises(WeightsUnavailable) as e:
        resolve_backbone_weights("imagenet", download=offline)
    msg = str(e.value)
    assert "\n" not in msg and "resnet18-f37072fd.pth" in msg and "backbone_weights" in msg
    assert not list((tmp_path / "hub" / "checkpoints").glob("*"))       # nothing half-written left
