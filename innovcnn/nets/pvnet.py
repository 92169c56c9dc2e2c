"""PVNet: ResNet-18 encoder-decoder predicting segmentation logits and the unit vector field to K keypoints.

Layout (after clean-pvnet): the output-stride-8 ResNet-18 (:mod:`innovcnn.nets.resnet`)
whose classifier is replaced by a 3x3 conv 512 -> 256 + BN + ReLU (:class:`Encoder`); then :class:`SkipDecoder`:
at H/8 concatenate [encoder output 256, layer2 128] -> 3x3 conv -> 128, upsample x2; at H/4 concatenate layer1 ->
64, upsample; at H/2 concatenate the conv1 features -> 32, upsample; at H concatenate the input -> 32 -> 1x1 conv
-> seg_classes + 2K channels (segmentation logits first, then the field [k0x, k0y, k1x, ...]). The 3x3 convs are
bias-free + BN + LeakyReLU(0.1); upsampling is bilinear with ``align_corners=False``; the output has no activation
(the field is not normalised). Post-processing (voting, PnP) lives elsewhere.

Input: (B, 3, H, W) RGB normalised by the caller with ImageNet mean / std
(:func:`innovcnn.data.dataset.normalize_image`); H and W multiples of 8 (ValueError otherwise).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from innovcnn.nets.resnet import ResNet18, check_input_size, load_torchvision_weights, scaled

__all__ = ["ConvBNLeaky", "Encoder", "PVNet", "SkipDecoder"]


class ConvBNLeaky(nn.Sequential):
    """3x3 conv (no bias, padding 1) + BN + LeakyReLU(0.1): (B, cin, H, W) -> (B, cout, H, W)."""

    def __init__(self, cin: int, cout: int):
        super().__init__(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.LeakyReLU(0.1, inplace=True))


class Encoder(nn.Module):
    """Output-stride-8 ResNet-18 with the classifier replaced by a 3x3 conv 512 -> 256 + BN + ReLU.

    Args:
        in_channels: input channels (3 for an image, 2K for a state).
        width: channel multiplier of backbone and head (1.0 is the paper's net; torchvision weights need 1.0).

    Attributes:
        backbone: :class:`ResNet18` with torchvision's parameter names and no ``fc``.
        head: the replacement classifier.
        channels: channel counts of the :meth:`forward` dict: ``x2s`` 64w, ``x4s`` 64w, ``x8s`` 128w, ``final`` 256w.
    """

    def __init__(self, in_channels: int, width: float = 1.0):
        super().__init__()
        self.backbone = ResNet18(in_channels, dilated=True, num_classes=None, width=width)
        cfin = self.backbone.channels["final"]
        chead = scaled(256, width)
        self.head = nn.Sequential(nn.Conv2d(cfin, chead, 3, padding=1, bias=False), nn.BatchNorm2d(chead),
                                  nn.ReLU(inplace=True))
        self.in_channels = in_channels
        self.channels = dict(self.backbone.channels, final=chead)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """(B, in_channels, H, W) -> dict ``x2s`` (B, 64w, H/2, W/2) before the max-pool, ``x4s`` (B, 64w, H/4, W/4)
        layer1, ``x8s`` (B, 128w, H/8, W/8) layer2, ``final`` (B, 256w, H/8, W/8) the head on layer4."""
        feats = self.backbone.forward_features(x)
        feats["final"] = self.head(feats["final"])
        return feats

    def load_torchvision_weights(self, path: str | os.PathLike, conv1: str = "mean") -> None:
        """Load a torchvision ResNet-18 state_dict file into the backbone; see
        :func:`innovcnn.nets.resnet.load_torchvision_weights` (``conv1`` applies when in_channels != 3)."""
        load_torchvision_weights(self.backbone, path, conv1=conv1)


def _up_to(x: Tensor, ref: Tensor) -> Tensor:
    """Bilinear (align_corners=False) resize of ``x`` to the spatial size of ``ref`` (x2 for the nets here)."""
    return F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)


class SkipDecoder(nn.Module):
    """PVNet's decoder: from H/8 to H with concatenated skips at H/8, H/4, H/2 and H.

    Args:
        in8: channels concatenated at H/8 (the encoder output and its skips).
        in4: skip channels concatenated at H/4 (besides the upsampled 128w).
        in2: skip channels concatenated at H/2 (besides the upsampled 64w).
        in1: skip channels concatenated at H (besides the upsampled 32w), e.g. the input image.
        out_channels: channels of the final 1x1 conv (with bias).
        width: multiplier of the internal widths 128, 64, 32, 32.
    """

    def __init__(self, in8: int, in4: int, in2: int, in1: int, out_channels: int, width: float = 1.0):
        super().__init__()
        s8, s4, s2, raw = (scaled(c, width) for c in (128, 64, 32, 32))
        self.in_channels = (in8, in4, in2, in1)
        self.conv8s = ConvBNLeaky(in8, s8)
        self.conv4s = ConvBNLeaky(s8 + in4, s4)
        self.conv2s = ConvBNLeaky(s4 + in2, s2)
        self.convraw = nn.Sequential(ConvBNLeaky(s2 + in1, raw), nn.Conv2d(raw, out_channels, 1))

    def forward(self, at8: Sequence[Tensor], at4: Sequence[Tensor], at2: Sequence[Tensor],
                at1: Sequence[Tensor]) -> Tensor:
        """Each argument: tensors (B, C_i, H/s, W/s) concatenated along channels at that stride (s = 8, 4, 2, 1).

        Returns:
            (B, out_channels, H, W), no activation.
        """
        fm = self.conv8s(torch.cat(list(at8), 1))
        fm = self.conv4s(torch.cat([_up_to(fm, at4[0]), *at4], 1))
        fm = self.conv2s(torch.cat([_up_to(fm, at2[0]), *at2], 1))
        return self.convraw(torch.cat([_up_to(fm, at1[0]), *at1], 1))


class PVNet(nn.Module):
    """PVNet baseline.

    Args:
        num_keypoints: K (9 = 8 FPS points + centre); the field has 2K channels.
        in_channels: image channels (3, RGB normalised by :func:`innovcnn.data.dataset.normalize_image`).
        seg_classes: segmentation classes (2: background, object).
        width: channel multiplier of the whole net (1.0 is PVNet; small values only for fast CPU tests;
            parameter names do not change, torchvision weights need 1.0).

    Use ``net.encoder.load_torchvision_weights(path)`` for ImageNet initialisation.
    """

    def __init__(self, num_keypoints: int = 9, in_channels: int = 3, seg_classes: int = 2, width: float = 1.0):
        super().__init__()
        if num_keypoints < 1 or seg_classes < 1:
            raise ValueError(f"PVNet: num_keypoints and seg_classes must be >= 1, got {num_keypoints}, {seg_classes}")
        self.num_keypoints = num_keypoints
        self.seg_classes = seg_classes
        self.encoder = Encoder(in_channels, width)
        ch = self.encoder.channels
        self.decoder = SkipDecoder(ch["final"] + ch["x8s"], ch["x4s"], ch["x2s"], in_channels,
                                   seg_classes + 2 * num_keypoints, width)

    def forward(self, img: Tensor) -> dict[str, Tensor]:
        """Args:
            img: (B, in_channels, H, W) normalised image, H and W multiples of 8.
        Returns:
            dict ``seg``: (B, seg_classes, H, W) logits; ``vertex``: (B, 2K, H, W) field, channels [k0x, k0y, ...],
            x = column, y = row (unnormalised network output).
        """
        check_input_size(img, "PVNet image")
        f = self.encoder(img)
        out = self.decoder([f["final"], f["x8s"]], [f["x4s"]], [f["x2s"]], [img])
        return {"seg": out[:, : self.seg_classes], "vertex": out[:, self.seg_classes:]}
