"""ResNet-18 backbone with torchvision's parameter names, optionally dilated to output stride 8.

torchvision is not a dependency: the network is written here, with the module names of
``torchvision.models.resnet18`` (``conv1``, ``bn1``, ``layer1``..``layer4`` made of blocks with ``conv1``, ``bn1``,
``conv2``, ``bn2``, ``downsample.0`` / ``downsample.1``, then ``fc``), so that a torchvision ImageNet state_dict file
loads by path with :func:`load_torchvision_weights`.

Convention (after clean-pvnet): with ``dilated=True`` layer3 and layer4 keep the H/8 resolution of layer2: their
first block has stride 1 (the 1x1 shortcut conv too) and every 3x3 conv in layer3 / layer4 has dilation 2 / 4
(padding = dilation), as clean-pvnet's ``resnet18(output_stride=8)`` does. (torchvision's
``replace_stride_with_dilation=[False, True, True]`` gives the same strides; its first dilated block keeps the previous
dilation in its first conv, and torchvision's own BasicBlock refuses dilation altogether.)

Input normalisation is the caller's: ImageNet mean / std, as the torchvision weights expect
(:func:`innovcnn.data.dataset.normalize_image`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from ..errors import InnovcnnError

__all__ = [
    "BasicBlock",
    "ResNet18",
    "check_input_size",
    "load_torchvision_weights",
    "scaled",
]

logger = logging.getLogger(__name__)

#: conv1 adaptation modes of :func:`load_torchvision_weights` for a model whose conv1 does not take 3 channels.
CONV1_MODES = ("mean", "rgb_first", "random")


def check_input_size(x: Tensor, name: str = "input") -> None:
    """Raise ValueError unless ``x`` is (B, C, H, W) with H and W multiples of 8 (the decoders' skips need it)."""
    if x.ndim != 4:
        raise ValueError(f"{name}: expected a (B, C, H, W) tensor, got shape {tuple(x.shape)}")
    H, W = x.shape[-2:]
    if H % 8 or W % 8 or H == 0 or W == 0:
        raise ValueError(f"{name}: height and width must be positive multiples of 8, got {H}x{W}")


def scaled(channels: int, width: float) -> int:
    """``channels * width`` rounded, at least 1: the channel count of a ``width``-scaled network."""
    if width <= 0:
        raise ValueError(f"width must be > 0, got {width}")
    return max(1, int(round(channels * width)))


def _conv3x3(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with BN, identity or 1x1-conv shortcut; torchvision's names.

    Args:
        inplanes: input channels.
        planes: output channels.
        stride: stride of the first conv and of the shortcut conv.
        dilation: dilation (and padding) of both 3x3 convs.
    Shapes: (B, inplanes, H, W) -> (B, planes, H / stride, W / stride).
    """

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(inplanes, planes, stride, dilation)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes, 1, dilation)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 with torchvision's parameter names.

    Args:
        in_channels: channels of conv1's input (3 for RGB; 2K for a vector-field state).
        dilated: True: output stride 8 (layer3 / layer4 at H/8 with dilation 2 / 4); False: torchvision's stride 32.
        num_classes: size of the ``fc`` classifier (1000 as torchvision); None builds no avgpool / fc, for the
            fully convolutional nets, which only call :meth:`forward_features`.
        width: channel multiplier (64, 128, 256, 512 times ``width``); names are unchanged, but only
            ``width=1`` matches torchvision's shapes. Small widths are for fast CPU tests.

    Attributes:
        channels: dict of the :meth:`forward_features` channel counts, keys ``x2s, x4s, x8s, final``.
    """

    def __init__(self, in_channels: int = 3, dilated: bool = True, num_classes: int | None = 1000,
                 width: float = 1.0):
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"ResNet18: in_channels must be >= 1, got {in_channels}")
        c1, c2, c3, c4 = (scaled(c, width) for c in (64, 128, 256, 512))
        self.in_channels = in_channels
        self.dilated = dilated
        self.conv1 = nn.Conv2d(in_channels, c1, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(c1)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = self._make_layer(c1, c1, stride=1, dilation=1)
        self.layer2 = self._make_layer(c1, c2, stride=2, dilation=1)
        if dilated:
            self.layer3 = self._make_layer(c2, c3, stride=1, dilation=2)
            self.layer4 = self._make_layer(c3, c4, stride=1, dilation=4)
        else:
            self.layer3 = self._make_layer(c2, c3, stride=2, dilation=1)
            self.layer4 = self._make_layer(c3, c4, stride=2, dilation=1)
        self.avgpool: nn.Module | None = None
        self.fc: nn.Module | None = None
        if num_classes is not None:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(c4, num_classes)
        self.channels = {"x2s": c1, "x4s": c1, "x8s": c2, "final": c4}
        self._init_weights()

    @staticmethod
    def _make_layer(inplanes: int, planes: int, stride: int, dilation: int) -> nn.Sequential:
        return nn.Sequential(BasicBlock(inplanes, planes, stride, dilation), BasicBlock(planes, planes, 1, dilation))

    def _init_weights(self) -> None:
        # torchvision's initialisation: He (fan_out) for convs, BN weight 1 / bias 0.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward_features(self, x: Tensor) -> dict[str, Tensor]:
        """Skip features and final features.

        Args:
            x: (B, in_channels, H, W); H and W multiples of 8 (checked).
        Returns:
            dict of
            ``x2s``: (B, 64w, H/2, W/2), conv1 + BN + ReLU, before the max-pool;
            ``x4s``: (B, 64w, H/4, W/4), layer1;
            ``x8s``: (B, 128w, H/8, W/8), layer2;
            ``final``: (B, 512w, H/8, W/8) with ``dilated`` (else H/32), layer4.
        """
        check_input_size(x, "ResNet18 input")
        if x.shape[1] != self.in_channels:
            raise ValueError(f"ResNet18: expected {self.in_channels} input channels, got {x.shape[1]}")
        x2s = self.relu(self.bn1(self.conv1(x)))
        x4s = self.layer1(self.maxpool(x2s))
        x8s = self.layer2(x4s)
        final = self.layer4(self.layer3(x8s))
        return {"x2s": x2s, "x4s": x4s, "x8s": x8s, "final": final}

    def forward(self, x: Tensor) -> Tensor:
        """Classifier logits, as torchvision: (B, in_channels, H, W) -> (B, num_classes). Needs ``num_classes``."""
        if self.fc is None or self.avgpool is None:
            raise RuntimeError("ResNet18 built with num_classes=None has no classifier; call forward_features")
        return self.fc(torch.flatten(self.avgpool(self.forward_features(x)["final"]), 1))


def _adapt_conv1(weight: Tensor, in_channels: int, mode: str) -> Tensor | None:
    """torchvision's (C1, 3, 7, 7) conv1 weight for ``in_channels`` inputs; None for ``mode='random'``."""
    if mode == "random":
        return None
    if mode == "mean":
        # Same response as the RGB filters to an input whose channels are all equal.
        mean = weight.mean(dim=1, keepdim=True)
        return mean.repeat(1, in_channels, 1, 1) * (3.0 / in_channels)
    # rgb_first: image channels first, extra channels (e.g. pixel coordinates) start ignored.
    if in_channels < 3:
        raise ValueError(f"conv1 mode 'rgb_first' needs >= 3 input channels, the model has {in_channels}")
    out = weight.new_zeros((weight.shape[0], in_channels) + tuple(weight.shape[2:]))
    out[:, :3] = weight
    return out


def load_torchvision_weights(model: ResNet18, path: str | os.PathLike, conv1: str = "mean") -> None:
    """Load a torchvision ResNet-18 state_dict file (e.g. ``resnet18-f37072fd.pth``) into ``model``, in place.

    The file's ``fc.*`` entries are always dropped (the nets replace the classifier); ``model``'s own ``fc``, if it
    has one, is left as it is. Missing ``*.num_batches_tracked`` entries (files saved by old torchvision) are
    allowed and leave the counters as they are. The file is read with ``torch.load(weights_only=True)`` on the CPU.

    Args:
        model: a :class:`ResNet18` with ``width=1`` (any ``in_channels``, ``dilated`` and ``num_classes``:
            dilation changes no shape).
        path: the state_dict file.
        conv1: how conv1 is set when ``model.in_channels != 3``:
            ``"mean"``: the RGB filters averaged over their input channels, repeated to ``in_channels`` and scaled
            by ``3 / in_channels`` (same response to channel-constant input);
            ``"rgb_first"``: the RGB filters on the first 3 channels, zeros on the others (image + extra channels);
            ``"random"``: conv1 keeps its random initialisation.
            With 3 input channels conv1 is copied whatever the mode.
    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not a torch state_dict, or its keys or shapes are not torchvision's ResNet-18's
            (the message names the file and the first offending keys).
    """
    if conv1 not in CONV1_MODES:
        raise ValueError(f"load_torchvision_weights: conv1 must be one of {CONV1_MODES}, got {conv1!r}")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such ResNet-18 weights file")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises many types for corrupt / foreign files
        raise ValueError(f"{path}: not a readable torch state_dict file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a state_dict (a mapping of names to tensors), got {type(state).__name__}")

    src = {k: v for k, v in state.items() if not k.startswith("fc.")}
    dst = {k: v for k, v in model.state_dict().items() if not k.startswith("fc.")}
    missing = sorted(k for k in dst if k not in src and not k.endswith("num_batches_tracked"))
    unexpected = sorted(k for k in src if k not in dst)
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a torchvision ResNet-18 state_dict: {len(missing)} missing keys {missing[:3]}, "
            f"{len(unexpected)} unexpected keys {unexpected[:3]}"
        )
    expected_conv1 = (dst["conv1.weight"].shape[0], 3, 7, 7)
    if tuple(src["conv1.weight"].shape) != expected_conv1:
        raise ValueError(f"{path}: shape mismatch for 'conv1.weight': file {tuple(src['conv1.weight'].shape)}, "
                         f"torchvision ResNet-18 {expected_conv1}")
    if model.in_channels != 3:
        adapted = _adapt_conv1(src["conv1.weight"], model.in_channels, conv1)
        if adapted is None:
            src.pop("conv1.weight")
        else:
            src["conv1.weight"] = adapted
    for k, v in src.items():
        if v.shape != dst[k].shape:
            raise ValueError(
                f"{path}: shape mismatch for {k!r}: file {tuple(v.shape)}, model {tuple(dst[k].shape)}"
            )
    result = model.load_state_dict(src, strict=False)
    # Anything still missing is fc.* (kept) or conv1 (mode 'random') or num_batches_tracked (kept).
    logger.info("loaded ResNet-18 weights from %s (%d tensors; kept as they were: %s)", path, len(src),
                sorted(result.missing_keys) or "none")


IMAGENET_RESNET18_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"   # torchvision's IMAGENET1K_V1


class WeightsUnavailable(InnovcnnError):
    """``backbone_weights: imagenet`` where the file is neither cached nor downloadable; one line."""


def resolve_backbone_weights(spec: str, download=None) -> str:
    """The state-dict file that ``backbone_weights`` names: a path as it is, or for ``imagenet`` torchvision's
    ImageNet ResNet-18 file (``resnet18-f37072fd.pth``) from torch's hub cache (``$TORCH_HOME/hub/checkpoints``,
    where torchvision keeps it), downloaded there first where the machine has the network. ``download``
    (tests) replaces ``torch.hub.download_url_to_file``. Raises :class:`WeightsUnavailable` saying how to pass
    a file instead."""
    if spec != "imagenet":
        return spec
    import torch.hub
    cache = Path(torch.hub.get_dir()) / "checkpoints"
    path = cache / IMAGENET_RESNET18_URL.rsplit("/", 1)[1]
    if path.is_file():
        return str(path)
    download = download or torch.hub.download_url_to_file
    try:
        cache.mkdir(parents=True, exist_ok=True)
        download(IMAGENET_RESNET18_URL, str(path), hash_prefix="f37072fd", progress=False)
    except Exception as exc:  # no network, a proxy, a bad hash: all mean the same to the user
        Path(str(path) + ".partial").unlink(missing_ok=True)
        raise WeightsUnavailable(
            f"backbone_weights: imagenet: {path.name} is not in {cache} and cannot be downloaded "
            f"({type(exc).__name__}); copy torchvision's file there or set backbone_weights to its path") from None
    return str(path)
