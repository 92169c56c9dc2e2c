"""Tests of innovcnn.nets: ResNet-18 naming and weights loading, PVNet and Innovation CNN shapes and wiring."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from datagen.targets import vector_field
from innovcnn.data.dataset import IMAGENET_MEAN, IMAGENET_STD
from innovcnn.nets.innovation import EstimateAutoencoder, InnovationCNN, InnovationEstimator, pixel_coordinates
from innovcnn.nets.losses import innovation_loss, pvnet_loss
from innovcnn.nets.pvnet import PVNet
from innovcnn.nets.resnet import ResNet18, load_torchvision_weights

# torchvision.models.resnet18().state_dict(), in order: (name, shape).
TORCHVISION_RESNET18 = [
    ("conv1.weight", (64, 3, 7, 7)),
    ("bn1.weight", (64,)),
    ("bn1.bias", (64,)),
    ("bn1.running_mean", (64,)),
    ("bn1.running_var", (64,)),
    ("bn1.num_batches_tracked", ()),
    ("layer1.0.conv1.weight", (64, 64, 3, 3)),
    ("layer1.0.bn1.weight", (64,)),
    ("layer1.0.bn1.bias", (64,)),
    ("layer1.0.bn1.running_mean", (64,)),
    ("layer1.0.bn1.running_var", (64,)),
    ("layer1.0.bn1.num_batches_tracked", ()),
    ("layer1.0.conv2.weight", (64, 64, 3, 3)),
    ("layer1.0.bn2.weight", (64,)),
    ("layer1.0.bn2.bias", (64,)),
    ("layer1.0.bn2.running_mean", (64,)),
    ("layer1.0.bn2.running_var", (64,)),
    ("layer1.0.bn2.num_batches_tracked", ()),
    ("layer1.1.conv1.weight", (64, 64, 3, 3)),
    ("layer1.1.bn1.weight", (64,)),
    ("layer1.1.bn1.bias", (64,)),
    ("layer1.1.bn1.running_mean", (64,)),
    ("layer1.1.bn1.running_var", (64,)),
    ("layer1.1.bn1.num_batches_tracked", ()),
    ("layer1.1.conv2.weight", (64, 64, 3, 3)),
    ("layer1.1.bn2.weight", (64,)),
    ("layer1.1.bn2.bias", (64,)),
    ("layer1.1.bn2.running_mean", (64,)),
    ("layer1.1.bn2.running_var", (64,)),
    ("layer1.1.bn2.num_batches_tracked", ()),
    ("layer2.0.conv1.weight", (128, 64, 3, 3)),
    ("layer2.0.bn1.weight", (128,)),
    ("layer2.0.bn1.bias", (128,)),
    ("layer2.0.bn1.running_mean", (128,)),
    ("layer2.0.bn1.running_var", (128,)),
    ("layer2.0.bn1.num_batches_tracked", ()),
    ("layer2.0.conv2.weight", (128, 128, 3, 3)),
    ("layer2.0.bn2.weight", (128,)),
    ("layer2.0.bn2.bias", (128,)),
    ("layer2.0.bn2.running_mean", (128,)),
    ("layer2.0.bn2.running_var", (128,)),
    ("layer2.0.bn2.num_batches_tracked", ()),
    ("layer2.0.downsample.0.weight", (128, 64, 1, 1)),
    ("layer2.0.downsample.1.weight", (128,)),
    ("layer2.0.downsample.1.bias", (128,)),
    ("layer2.0.downsample.1.running_mean", (128,)),
    ("layer2.0.downsample.1.running_var", (128,)),
    ("layer2.0.downsample.1.num_batches_tracked", ()),
    ("layer2.1.conv1.weight", (128, 128, 3, 3)),
    ("layer2.1.bn1.weight", (128,)),
    ("layer2.1.bn1.bias", (128,)),
    ("layer2.1.bn1.running_mean", (128,)),
    ("layer2.1.bn1.running_var", (128,)),
    ("layer2.1.bn1.num_batches_tracked", ()),
    ("layer2.1.conv2.weight", (128, 128, 3, 3)),
    ("layer2.1.bn2.weight", (128,)),
    ("layer2.1.bn2.bias", (128,)),
    ("layer2.1.bn2.running_mean", (128,)),
    ("layer2.1.bn2.running_var", (128,)),
    ("layer2.1.bn2.num_batches_tracked", ()),
    ("layer3.0.conv1.weight", (256, 128, 3, 3)),
    ("layer3.0.bn1.weight", (256,)),
    ("layer3.0.bn1.bias", (256,)),
    ("layer3.0.bn1.running_mean", (256,)),
    ("layer3.0.bn1.running_var", (256,)),
    ("layer3.0.bn1.num_batches_tracked", ()),
    ("layer3.0.conv2.weight", (256, 256, 3, 3)),
    ("layer3.0.bn2.weight", (256,)),
    ("layer3.0.bn2.bias", (256,)),
    ("layer3.0.bn2.running_mean", (256,)),
    ("layer3.0.bn2.running_var", (256,)),
    ("layer3.0.bn2.num_batches_tracked", ()),
    ("layer3.0.downsample.0.weight", (256, 128, 1, 1)),
    ("layer3.0.downsample.1.weight", (256,)),
    ("layer3.0.downsample.1.bias", (256,)),
    ("layer3.0.downsample.1.running_mean", (256,)),
    ("layer3.0.downsample.1.running_var", (256,)),
    ("layer3.0.downsample.1.num_batches_tracked", ()),
    ("layer3.1.conv1.weight", (256, 256, 3, 3)),
    ("layer3.1.bn1.weight", (256,)),
    ("layer3.1.bn1.bias", (256,)),
    ("layer3.1.bn1.running_mean", (256,)),
    ("layer3.1.bn1.running_var", (256,)),
    ("layer3.1.bn1.num_batches_tracked", ()),
    ("layer3.1.conv2.weight", (256, 256, 3, 3)),
    ("layer3.1.bn2.weight", (256,)),
    ("layer3.1.bn2.bias", (256,)),
    ("layer3.1.bn2.running_mean", (256,)),
    ("layer3.1.bn2.running_var", (256,)),
    ("layer3.1.bn2.num_batches_tracked", ()),
    ("layer4.0.conv1.weight", (512, 256, 3, 3)),
    ("layer4.0.bn1.weight", (512,)),
    ("layer4.0.bn1.bias", (512,)),
    ("layer4.0.bn1.running_mean", (512,)),
    ("layer4.0.bn1.running_var", (512,)),
    ("layer4.0.bn1.num_batches_tracked", ()),
    ("layer4.0.conv2.weight", (512, 512, 3, 3)),
    ("layer4.0.bn2.weight", (512,)),
    ("layer4.0.bn2.bias", (512,)),
    ("layer4.0.bn2.running_mean", (512,)),
    ("layer4.0.bn2.running_var", (512,)),
    ("layer4.0.bn2.num_batches_tracked", ()),
    ("layer4.0.downsample.0.weight", (512, 256, 1, 1)),
    ("layer4.0.downsample.1.weight", (512,)),
    ("layer4.0.downsample.1.bias", (512,)),
    ("layer4.0.downsample.1.running_mean", (512,)),
    ("layer4.0.downsample.1.running_var", (512,)),
    ("layer4.0.downsample.1.num_batches_tracked", ()),
    ("layer4.1.conv1.weight", (512, 512, 3, 3)),
    ("layer4.1.bn1.weight", (512,)),
    ("layer4.1.bn1.bias", (512,)),
    ("layer4.1.bn1.running_mean", (512,)),
    ("layer4.1.bn1.running_var", (512,)),
    ("layer4.1.bn1.num_batches_tracked", ()),
    ("layer4.1.conv2.weight", (512, 512, 3, 3)),
    ("layer4.1.bn2.weight", (512,)),
    ("layer4.1.bn2.bias", (512,)),
    ("layer4.1.bn2.running_mean", (512,)),
    ("layer4.1.bn2.running_var", (512,)),
    ("layer4.1.bn2.num_batches_tracked", ()),
    ("fc.weight", (1000, 512)),
    ("fc.bias", (1000,)),
]

SIZES = [(64, 80), (120, 160)]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _randomize_bn_stats(model):
    """Non-trivial BN running statistics and affine parameters, so that eval-mode BN is not the identity."""
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.1)


# ----------------------------------------------------------------------------------------------- ResNet-18


def test_state_dict_keys_and_shapes_are_torchvision_resnet18():
    assert len(TORCHVISION_RESNET18) == 122
    for dilated in (True, False):
        sd = ResNet18(dilated=dilated).state_dict()
        assert [(k, tuple(v.shape)) for k, v in sd.items()] == TORCHVISION_RESNET18
    assert sum(p.numel() for p in ResNet18().parameters()) == 11_689_512  # torchvision's resnet18 count


def test_width_changes_shapes_not_names():
    names = [k for k, _ in TORCHVISION_RESNET18]
    sd = ResNet18(width=0.25).state_dict()
    assert list(sd) == names
    assert tuple(sd["layer4.1.conv2.weight"].shape) == (128, 128, 3, 3)


def test_dilated_layout():
    net = ResNet18(dilated=True)
    for layer, d in (("layer1", 1), ("layer2", 1), ("layer3", 2), ("layer4", 4)):
        for block in getattr(net, layer):
            assert block.conv1.dilation == (d, d) and block.conv1.padding == (d, d)
            assert block.conv2.dilation == (d, d) and block.conv2.padding == (d, d)
    assert net.layer2[0].conv1.stride == (2, 2) and net.layer2[0].downsample[0].stride == (2, 2)
    for layer in (net.layer3, net.layer4):
        assert layer[0].conv1.stride == (1, 1) and layer[0].downsample[0].stride == (1, 1)
    plain = ResNet18(dilated=False)
    assert plain.layer3[0].downsample[0].stride == (2, 2) and plain.layer4[0].conv1.dilation == (1, 1)


@pytest.mark.parametrize("dilated", [True, False])
def test_forward_features_shapes(dilated):
    net = ResNet18(dilated=dilated, num_classes=None, width=0.25).eval()
    with torch.no_grad():
        f = net.forward_features(torch.randn(2, 3, 64, 80))
    assert tuple(f["x2s"].shape) == (2, 16, 32, 40)
    assert tuple(f["x4s"].shape) == (2, 16, 16, 20)
    assert tuple(f["x8s"].shape) == (2, 32, 8, 10)
    assert tuple(f["final"].shape) == ((2, 128, 8, 10) if dilated else (2, 128, 2, 3))


def _reference_resnet(sd, x, dilated):
    """ResNet-18 in eval mode written with torch.nn.functional from a torchvision-named state_dict."""
    def bn(t, p):
        return F.batch_norm(t, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"], sd[p + ".bias"],
                            False, 0.0, 1e-5)
    strides = (1, 2, 1, 1) if dilated else (1, 2, 2, 2)
    dilations = (1, 1, 2, 4) if dilated else (1, 1, 1, 1)
    x = F.relu(bn(F.conv2d(x, sd["conv1.weight"], stride=2, padding=3), "bn1"))
    feats = {"x2s": x}
    x = F.max_pool2d(x, 3, 2, 1)
    for li in range(4):
        for b in range(2):
            p = f"layer{li + 1}.{b}"
            s, d = (strides[li] if b == 0 else 1), dilations[li]
            out = F.relu(bn(F.conv2d(x, sd[p + ".conv1.weight"], stride=s, padding=d, dilation=d), p + ".bn1"))
            out = bn(F.conv2d(out, sd[p + ".conv2.weight"], padding=d, dilation=d), p + ".bn2")
            if p + ".downsample.0.weight" in sd:
                x = bn(F.conv2d(x, sd[p + ".downsample.0.weight"], stride=s), p + ".downsample.1")
            x = F.relu(out + x)
        if li == 0:
            feats["x4s"] = x
        if li == 1:
            feats["x8s"] = x
    feats["final"] = x
    feats["logits"] = F.linear(x.mean(dim=(2, 3)), sd["fc.weight"], sd["fc.bias"])
    return feats


@pytest.mark.parametrize("dilated", [True, False])
def test_forward_matches_functional_reference(dilated):
    net = ResNet18(dilated=dilated, num_classes=7, width=0.25)
    _randomize_bn_stats(net)
    net.eval()
    x = torch.randn(2, 3, 64, 80)
    with torch.no_grad():
        got = net.forward_features(x)
        logits = net(x)
        ref = _reference_resnet(net.state_dict(), x, dilated)
    for k in ("x2s", "x4s", "x8s", "final"):
        torch.testing.assert_close(got[k], ref[k], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(logits, ref["logits"], rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------- loading weights by path


def _save_torchvision_like(tmp_path, name="resnet18.pth", drop_num_batches=False):
    src = ResNet18()
    _randomize_bn_stats(src)
    sd = src.state_dict()
    if drop_num_batches:
        sd = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / name
    torch.save(sd, path)
    return src.state_dict(), path


@pytest.mark.parametrize("drop_num_batches", [False, True])
def test_load_torchvision_weights_round_trip(tmp_path, drop_num_batches):
    sd, path = _save_torchvision_like(tmp_path, drop_num_batches=drop_num_batches)
    model = ResNet18(dilated=True)
    fc_before = model.fc.weight.detach().clone()
    load_torchvision_weights(model, path)
    got = model.state_dict()
    for k, v in sd.items():
        if k.startswith("fc.") or (drop_num_batches and k.endswith("num_batches_tracked")):
            continue
        assert torch.equal(got[k], v), k
    assert torch.equal(model.fc.weight, fc_before)  # the file's fc is dropped
    # A net without a classifier (what PVNet uses) loads the same file.
    headless = ResNet18(num_classes=None)
    load_torchvision_weights(headless, str(path))
    assert torch.equal(headless.layer4[1].bn2.running_var, sd["layer4.1.bn2.running_var"])


def test_load_torchvision_weights_adapts_conv1(tmp_path):
    sd, path = _save_torchvision_like(tmp_path)
    w = sd["conv1.weight"]
    state_net = ResNet18(in_channels=18, num_classes=None)
    load_torchvision_weights(state_net, path, conv1="mean")
    torch.testing.assert_close(state_net.conv1.weight, w.mean(1, keepdim=True).repeat(1, 18, 1, 1) * (3 / 18))
    # Channel-constant input gives the same conv1 response as the RGB filters.
    rgb = F.conv2d(torch.full((1, 3, 16, 16), 0.7), w, stride=2, padding=3)
    st = F.conv2d(torch.full((1, 18, 16, 16), 0.7), state_net.conv1.weight, stride=2, padding=3)
    torch.testing.assert_close(st, rgb, rtol=1e-4, atol=1e-5)
    assert torch.equal(state_net.layer1[0].conv1.weight, sd["layer1.0.conv1.weight"])

    coord_net = ResNet18(in_channels=5, num_classes=None)
    load_torchvision_weights(coord_net, path, conv1="rgb_first")
    assert torch.equal(coord_net.conv1.weight[:, :3], w)
    assert torch.count_nonzero(coord_net.conv1.weight[:, 3:]) == 0

    rand_net = ResNet18(in_channels=18, num_classes=None)
    before = rand_net.conv1.weight.detach().clone()
    load_torchvision_weights(rand_net, path, conv1="random")
    assert torch.equal(rand_net.conv1.weight, before)
    assert torch.equal(rand_net.bn1.running_mean, sd["bn1.running_mean"])
    with pytest.raises(ValueError, match="conv1 must be one of"):
        load_torchvision_weights(rand_net, path, conv1="sum")
    with pytest.raises(ValueError, match="rgb_first"):
        load_torchvision_weights(ResNet18(in_channels=2, num_classes=None), path, conv1="rgb_first")


def test_load_torchvision_weights_rejects_foreign_files(tmp_path):
    model = ResNet18()
    with pytest.raises(FileNotFoundError, match="absent.pth"):
        load_torchvision_weights(model, tmp_path / "absent.pth")

    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"PK\x03\x04 this is not a torch file" * 10)
    with pytest.raises(ValueError, match="corrupt.pth.*not a readable torch state_dict"):
        load_torchvision_weights(model, corrupt)

    not_a_dict = tmp_path / "list.pth"
    torch.save([torch.zeros(3)], not_a_dict)
    with pytest.raises(ValueError, match="list.pth.*expected a state_dict"):
        load_torchvision_weights(model, not_a_dict)

    foreign = tmp_path / "pvnet.pth"  # a whole PVNet checkpoint: names under encoder.backbone.*
    torch.save(PVNet(width=0.25).state_dict(), foreign)
    with pytest.raises(ValueError, match="pvnet.pth: not a torchvision ResNet-18.*missing keys.*unexpected.*decoder"):
        load_torchvision_weights(model, foreign)

    extra = tmp_path / "extra.pth"
    sd = ResNet18().state_dict()
    sd["layer5.0.conv1.weight"] = torch.zeros(1)
    torch.save(sd, extra)
    with pytest.raises(ValueError, match="extra.pth.*unexpected keys.*layer5"):
        load_torchvision_weights(model, extra)

    narrow = tmp_path / "narrow.pth"
    torch.save(ResNet18(width=0.5).state_dict(), narrow)
    with pytest.raises(ValueError, match="narrow.pth: shape mismatch for 'conv1.weight'"):
        load_torchvision_weights(model, narrow)
    torch.save(ResNet18(in_channels=18).state_dict(), narrow)
    with pytest.raises(ValueError, match="narrow.pth: shape mismatch for 'conv1.weight'"):
        load_torchvision_weights(ResNet18(in_channels=18), narrow)
    sd = ResNet18().state_dict()
    sd["layer3.1.bn1.running_var"] = torch.ones(7)
    torch.save(sd, narrow)
    with pytest.raises(ValueError, match="shape mismatch for 'layer3.1.bn1.running_var'"):
        load_torchvision_weights(model, narrow)


def test_innovation_cnn_loads_torchvision_weights(tmp_path):
    sd, path = _save_torchvision_like(tmp_path)
    net = InnovationCNN(coord_channels=True)
    net.load_torchvision_weights(path)
    w = sd["conv1.weight"]
    assert torch.equal(net.estimator.encoder.backbone.conv1.weight[:, :3], w)
    assert torch.count_nonzero(net.estimator.encoder.backbone.conv1.weight[:, 3:]) == 0
    torch.testing.assert_close(net.autoencoder.encoder.backbone.conv1.weight,
                               w.mean(1, keepdim=True).repeat(1, 18, 1, 1) / 6)
    for sub in (net.estimator, net.autoencoder):
        assert torch.equal(sub.encoder.backbone.layer2[0].downsample[0].weight, sd["layer2.0.downsample.0.weight"])


# ---------------------------------------------------------------------------------------------- PVNet


@pytest.mark.parametrize("hw", SIZES)
def test_pvnet_shapes(hw):
    H, W = hw
    net = PVNet(num_keypoints=9).eval()
    with torch.no_grad():
        out = net(torch.randn(1, 3, H, W))
    assert set(out) == {"seg", "vertex"}
    assert tuple(out["seg"].shape) == (1, 2, H, W)
    assert tuple(out["vertex"].shape) == (1, 18, H, W)
    small = PVNet(num_keypoints=4, seg_classes=3, width=0.25).eval()
    with torch.no_grad():
        out = small(torch.randn(2, 3, H, W))
    assert tuple(out["seg"].shape) == (2, 3, H, W) and tuple(out["vertex"].shape) == (2, 8, H, W)


def test_pvnet_backbone_keeps_torchvision_names():
    names = {k for k, _ in TORCHVISION_RESNET18 if not k.startswith("fc.")}
    for width in (1.0, 0.25):
        assert set(PVNet(width=width).encoder.backbone.state_dict()) == names


def test_pvnet_layout():
    net = PVNet()
    assert net.encoder.head[0].weight.shape == (256, 512, 3, 3)
    d = net.decoder
    assert d.conv8s[0].weight.shape == (128, 256 + 128, 3, 3)
    assert d.conv4s[0].weight.shape == (64, 128 + 64, 3, 3)
    assert d.conv2s[0].weight.shape == (32, 64 + 64, 3, 3)
    assert d.convraw[0][0].weight.shape == (32, 32 + 3, 3, 3)
    assert d.convraw[1].weight.shape == (2 + 18, 32, 1, 1) and d.convraw[1].bias is not None
    for block in (d.conv8s, d.conv4s, d.conv2s, d.convraw[0]):
        assert block[0].bias is None
        assert isinstance(block[2], torch.nn.LeakyReLU) and block[2].negative_slope == 0.1


def test_pvnet_bad_input():
    net = PVNet(width=0.25)
    with pytest.raises(ValueError, match="multiples of 8.*60x80"):
        net(torch.randn(1, 3, 60, 80))
    with pytest.raises(ValueError, match="expected 3 input channels, got 4"):
        net(torch.randn(1, 4, 64, 80))
    with pytest.raises(ValueError, match="B, C, H, W"):
        net(torch.randn(3, 64, 80))


def _toy_batch(B=2, H=64, W=80, K=9, seed=0):
    rng = np.random.default_rng(seed)
    masks, fields, imgs = [], [], []
    yy, xx = np.mgrid[0:H, 0:W]
    for _ in range(B):
        cx, cy = rng.uniform(25, W - 25), rng.uniform(20, H - 20)
        m = ((xx - cx) / 14.0) ** 2 + ((yy - cy) / 10.0) ** 2 <= 1.0
        kpts = np.stack([rng.uniform(cx - 15, cx + 15, K), rng.uniform(cy - 12, cy + 12, K)], 1)
        img = rng.uniform(0, 0.3, (3, H, W))
        img[:, m] = np.array([0.9, 0.6, 0.2])[:, None]
        masks.append(m)
        fields.append(vector_field(m, kpts))
        imgs.append(img)
    img = (np.stack(imgs) - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]   # ImageNet normalisation
    img = torch.tensor(img, dtype=torch.float32)
    return img, torch.tensor(np.stack(masks)), torch.tensor(np.stack(fields))


def test_tiny_pvnet_overfits_one_batch():
    img, mask, field = _toy_batch()
    net = PVNet(width=0.25).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        total, parts = pvnet_loss(net(img), mask, field)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(total.item())
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.5 * losses[0], losses


# ------------------------------------------------------------------------------------------ Innovation CNN


@pytest.mark.parametrize("hw", SIZES)
def test_innovation_shapes(hw):
    H, W = hw
    img, state = torch.randn(1, 3, H, W), torch.randn(1, 18, H, W)
    ae = EstimateAutoencoder(9, width=0.25).eval()
    with torch.no_grad():
        out = ae(state)
    assert tuple(out["state_rec"].shape) == (1, 18, H, W)
    f = out["feats"]
    assert tuple(f["x2s"].shape) == (1, 16, H // 2, W // 2) and tuple(f["x4s"].shape) == (1, 16, H // 4, W // 4)
    assert tuple(f["x8s"].shape) == (1, 32, H // 8, W // 8) and tuple(f["final"].shape) == (1, 64, H // 8, W // 8)
    assert ae.decoder.convraw[0][0].weight.shape == (8, 8 + 18, 3, 3)  # last stage takes the state

    net = InnovationCNN(9).eval()
    with torch.no_grad():
        out = net(img, state)
    assert tuple(out["innov"].shape) == (1, 18, H, W) and tuple(out["state_rec"].shape) == (1, 18, H, W)
    assert out["seg"] is None
    dec = net.estimator.decoder
    assert dec.conv8s[0].weight.shape == (128, 256 + 128 + 256 + 128, 3, 3)
    assert dec.conv4s[0].weight.shape == (64, 128 + 64 + 64, 3, 3)
    assert dec.conv2s[0].weight.shape == (32, 64 + 64 + 64, 3, 3)
    assert dec.convraw[0][0].weight.shape == (32, 32 + 3, 3, 3)
    assert net.autoencoder.encoder.backbone.conv1.weight.shape == (64, 18, 7, 7)
    assert net.autoencoder.decoder.convraw[0][0].weight.shape == (32, 32 + 18, 3, 3)

    full = InnovationCNN(4, coord_channels=True, seg_head=True, width=0.25).eval()
    with torch.no_grad():
        out = full(torch.randn(2, 3, H, W), torch.randn(2, 8, H, W))
    assert tuple(out["innov"].shape) == (2, 8, H, W) and tuple(out["seg"].shape) == (2, 2, H, W)
    assert full.estimator.encoder.backbone.conv1.weight.shape[1] == 5

    ablation = InnovationCNN(9, use_autoencoder=False, width=0.25).eval()
    with torch.no_grad():
        out = ablation(torch.randn(1, 3, H, W), state)
    assert tuple(out["innov"].shape) == (1, 18, H, W) and out["state_rec"] is None


def test_ablation_keeps_estimator_parameter_shapes():
    with_ae = InnovationCNN(width=0.25).estimator.state_dict()
    without = InnovationCNN(use_autoencoder=False, width=0.25)
    assert without.autoencoder is None
    assert {k: v.shape for k, v in without.estimator.state_dict().items()} == {k: v.shape for k, v in with_ae.items()}


def test_state_reaches_the_innovation_only_through_the_autoencoder():
    img = torch.randn(2, 3, 64, 80)
    s1, s2 = torch.randn(2, 18, 64, 80), torch.randn(2, 18, 64, 80)
    net = InnovationCNN(width=0.25)
    _randomize_bn_stats(net)
    net.eval()
    with torch.no_grad():
        a, b = net(img, s1)["innov"], net(img, s2)["innov"]
    assert (a - b).abs().max() > 1e-3
    ablation = InnovationCNN(use_autoencoder=False, width=0.25).eval()
    with torch.no_grad():
        a, b = ablation(img, s1)["innov"], ablation(img, s2)["innov"]
    assert torch.equal(a, b)
    # The ablation is the estimator fed zeros in place of the features.
    with torch.no_grad():
        zeros = ablation.estimator.zero_state_features(img)
        torch.testing.assert_close(ablation.estimator(img, zeros)["innov"], a)


def test_gradients_reach_both_subnets():
    img, mask, state_gt = _toy_batch(B=2)
    state = (state_gt + 0.2 * torch.randn_like(state_gt)) * mask[:, None]
    net = InnovationCNN(width=0.25).train()
    out = net(img, state)
    total, parts = innovation_loss(out["innov"], out["state_rec"], state, state_gt, mask)
    # L_innov alone reaches the autoencoder's encoder (through the skips) but not its decoder.
    parts["l_innov"].backward(retain_graph=True)
    ae, est = net.autoencoder, net.estimator
    assert est.encoder.backbone.conv1.weight.grad.abs().sum() > 0
    assert est.decoder.convraw[1].weight.grad.abs().sum() > 0
    assert ae.encoder.backbone.conv1.weight.grad.abs().sum() > 0
    assert ae.encoder.head[0].weight.grad.abs().sum() > 0
    assert ae.decoder.convraw[1].weight.grad is None
    net.zero_grad()
    total.backward()
    assert ae.decoder.convraw[1].weight.grad.abs().sum() > 0
    assert ae.encoder.backbone.conv1.weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_pixel_coordinates():
    c = pixel_coordinates(torch.zeros(2, 3, 8, 16, dtype=torch.float64))
    assert c.shape == (2, 2, 8, 16) and c.dtype == torch.float64
    assert c[0, 0, 3, 0] == -1 and c[0, 0, 3, 15] == 1 and c[1, 1, 0, 5] == -1 and c[1, 1, 7, 5] == 1
    torch.testing.assert_close(c[0, 0, 0], torch.linspace(-1, 1, 16, dtype=torch.float64))
    est = InnovationEstimator(coord_channels=True, width=0.25).eval()
    with torch.no_grad():
        out = est(torch.randn(1, 3, 64, 80))
    assert tuple(out["innov"].shape) == (1, 18, 64, 80) and out["seg"] is None


def test_innovation_bad_input():
    net = InnovationCNN(width=0.25)
    with pytest.raises(ValueError, match="expected 18 channels"):
        net(torch.randn(1, 3, 64, 80), torch.randn(1, 16, 64, 80))
    with pytest.raises(ValueError, match="multiples of 8"):
        net(torch.randn(1, 3, 60, 80), torch.randn(1, 18, 60, 80))
    with pytest.raises(ValueError, match="differ"):
        net(torch.randn(1, 3, 64, 80), torch.randn(1, 18, 64, 88))
    with pytest.raises(ValueError, match="expected 3 channels"):
        net(torch.randn(1, 5, 64, 80), torch.randn(1, 18, 64, 80))
