"""The Innovation CNN (paper, "Network Architecture"): an innovation estimator beside an estimate autoencoder.

F(I, X(t)) estimates the gradient X(t) - X_true of the state X (the (B, 2K, H, W) unit vector field), used as
X(t+1) = X(t) - alpha * F(I, X(t)) by the refiner. Two encoder-decoders built from PVNet's parts
(:mod:`innovcnn.nets.pvnet`):

- :class:`EstimateAutoencoder`: the output-stride-8 ResNet-18 with conv1 taking the 2K-channel state, and the PVNet
  decoder whose last stage concatenates the state instead of the image; it reconstructs the state (the auxiliary
  L_state task) and exposes its encoder features.
- :class:`InnovationEstimator`: the ResNet-18 on the image (optionally with two normalised pixel-coordinate
  channels); its decoder concatenates, at each resolution, the autoencoder's encoder features beside its own skips:
  at H/8 [own head output, own layer2, autoencoder head output, autoencoder layer2], at H/4 [own layer1,
  autoencoder layer1], at H/2 [own conv1 features, autoencoder conv1 features], at H the estimator's input.
  Output: the innovation (2K), optionally 2 segmentation logits.

Convention: the state fed in must be zero outside a mask (the ground-truth mask in training, PVNet's predicted mask
at test time), and masking is the caller's job; each refinement iteration feeds the current X(t), not X(0).
"""

from __future__ import annotations

import os

import torch
from torch import Tensor, nn

from innovcnn.nets.pvnet import Encoder, SkipDecoder
from innovcnn.nets.resnet import check_input_size

__all__ = ["EstimateAutoencoder", "InnovationCNN", "InnovationEstimator", "pixel_coordinates"]

#: The autoencoder features the estimator concatenates, with their stride.
STATE_FEATURES = {"final": 8, "x8s": 8, "x4s": 4, "x2s": 2}


def pixel_coordinates(x: Tensor) -> Tensor:
    """Normalised pixel coordinates for a batch like ``x`` (B, C, H, W).

    Returns:
        (B, 2, H, W), channel 0 = column, channel 1 = row, mapped linearly so that pixel centres 0 and W-1
        (resp. H-1) are -1 and +1; device and dtype of ``x``.
    """
    B, _, H, W = x.shape
    cols = torch.linspace(-1.0, 1.0, W, device=x.device, dtype=x.dtype)
    rows = torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype)
    grid = torch.stack([cols.view(1, W).expand(H, W), rows.view(H, 1).expand(H, W)])
    return grid.unsqueeze(0).expand(B, 2, H, W)


def _check_state(state: Tensor, num_keypoints: int, name: str) -> None:
    check_input_size(state, name)
    if state.shape[1] != 2 * num_keypoints:
        raise ValueError(f"{name}: expected {2 * num_keypoints} channels (2K, K={num_keypoints}), got {state.shape[1]}")


class EstimateAutoencoder(nn.Module):
    """Autoencoder of the state: ResNet-18 encoder on the 2K-channel state, PVNet decoder.

    Args:
        num_keypoints: K.
        width: channel multiplier (1.0 is the paper's net).
    Attributes:
        channels: channel counts of the encoder features (``x2s``, ``x4s``, ``x8s``, ``final``).
    """

    def __init__(self, num_keypoints: int = 9, width: float = 1.0):
        super().__init__()
        self.num_keypoints = num_keypoints
        c = 2 * num_keypoints
        self.encoder = Encoder(c, width)
        ch = self.encoder.channels
        self.decoder = SkipDecoder(ch["final"] + ch["x8s"], ch["x4s"], ch["x2s"], c, c, width)
        self.channels = dict(ch)

    def encode(self, state: Tensor) -> dict[str, Tensor]:
        """(B, 2K, H, W) masked state -> dict ``x2s`` (B, 64w, H/2, W/2), ``x4s`` (B, 64w, H/4, W/4),
        ``x8s`` (B, 128w, H/8, W/8), ``final`` (B, 256w, H/8, W/8) (head on layer4)."""
        _check_state(state, self.num_keypoints, "EstimateAutoencoder state")
        return self.encoder(state)

    def decode(self, feats: dict[str, Tensor], state: Tensor) -> Tensor:
        """Encoder features and the state (concatenated at full resolution) -> (B, 2K, H, W) reconstruction."""
        return self.decoder([feats["final"], feats["x8s"]], [feats["x4s"]], [feats["x2s"]], [state])

    def forward(self, state: Tensor) -> dict:
        """(B, 2K, H, W) masked state -> dict ``state_rec`` (B, 2K, H, W) and ``feats`` (see :meth:`encode`)."""
        feats = self.encode(state)
        return {"state_rec": self.decode(feats, state), "feats": feats}


class InnovationEstimator(nn.Module):
    """Innovation estimator: ResNet-18 encoder on the image, decoder fed the autoencoder's features as extra skips.

    Args:
        num_keypoints: K; the innovation has 2K channels.
        coord_channels: append two normalised pixel-coordinate channels (:func:`pixel_coordinates`) to the image.
        seg_head: also output 2 segmentation logits.
        width: channel multiplier; the autoencoder beside it must have the same width.
    """

    def __init__(self, num_keypoints: int = 9, coord_channels: bool = False, seg_head: bool = False,
                 width: float = 1.0):
        super().__init__()
        self.num_keypoints = num_keypoints
        self.coord_channels = coord_channels
        self.seg_head = seg_head
        in_ch = 3 + (2 if coord_channels else 0)
        self.encoder = Encoder(in_ch, width)
        ch = self.encoder.channels
        # The autoencoder is an Encoder of the same width, so its features have the same channel counts.
        self.state_channels = dict(ch)
        sc = self.state_channels
        self.num_seg = 2 if seg_head else 0
        self.decoder = SkipDecoder(ch["final"] + ch["x8s"] + sc["final"] + sc["x8s"], ch["x4s"] + sc["x4s"],
                                   ch["x2s"] + sc["x2s"], in_ch, self.num_seg + 2 * num_keypoints, width)

    def zero_state_features(self, img: Tensor) -> dict[str, Tensor]:
        """Zeros in place of the autoencoder features for an image batch (B, 3, H, W) (the no-autoencoder ablation)."""
        B, _, H, W = img.shape
        return {k: img.new_zeros((B, self.state_channels[k], H // s, W // s)) for k, s in STATE_FEATURES.items()}

    def forward(self, img: Tensor, state_feats: dict[str, Tensor] | None = None) -> dict[str, Tensor | None]:
        """Args:
            img: (B, 3, H, W) normalised image, H and W multiples of 8.
            state_feats: the autoencoder's :meth:`EstimateAutoencoder.encode` output for the same batch; None feeds
                zeros (same parameter shapes, no state information).
        Returns:
            dict ``innov``: (B, 2K, H, W) estimate of X(t) - X_true; ``seg``: (B, 2, H, W) logits or None.
        """
        check_input_size(img, "InnovationEstimator image")
        if img.shape[1] != 3:
            raise ValueError(f"InnovationEstimator image: expected 3 channels (RGB), got {img.shape[1]}")
        x = torch.cat([img, pixel_coordinates(img)], 1) if self.coord_channels else img
        if state_feats is None:
            state_feats = self.zero_state_features(img)
        f = self.encoder(x)
        s = state_feats
        out = self.decoder([f["final"], f["x8s"], s["final"], s["x8s"]], [f["x4s"], s["x4s"]],
                           [f["x2s"], s["x2s"]], [x])
        seg = out[:, : self.num_seg] if self.seg_head else None
        return {"innov": out[:, self.num_seg:], "seg": seg}


class InnovationCNN(nn.Module):
    """Innovation CNN: F(I, X(t)) with the estimate autoencoder injecting the state through skip connections.

    Args:
        num_keypoints: K.
        use_autoencoder: False is the paper's ablation: no autoencoder is built, the estimator gets zeros in place
            of its features (same estimator parameter shapes), so the output does not depend on the state and
            ``state_rec`` is None.
        coord_channels: see :class:`InnovationEstimator`.
        seg_head: see :class:`InnovationEstimator`.
        width: channel multiplier of both sub-nets (1.0 is the paper's net).
    """

    def __init__(self, num_keypoints: int = 9, use_autoencoder: bool = True, coord_channels: bool = False,
                 seg_head: bool = False, width: float = 1.0):
        super().__init__()
        self.num_keypoints = num_keypoints
        self.use_autoencoder = use_autoencoder
        self.estimator = InnovationEstimator(num_keypoints, coord_channels, seg_head, width)
        self.autoencoder = EstimateAutoencoder(num_keypoints, width) if use_autoencoder else None

    def forward(self, img: Tensor, state: Tensor) -> dict[str, Tensor | None]:
        """Args:
            img: (B, 3, H, W) normalised image, H and W multiples of 8.
            state: (B, 2K, H, W) current state X(t), zero outside the mask (the caller masks it).
        Returns:
            dict ``innov`` (B, 2K, H, W); ``state_rec`` (B, 2K, H, W) or None without autoencoder;
            ``seg`` (B, 2, H, W) logits or None without seg head.
        """
        _check_state(state, self.num_keypoints, "InnovationCNN state")
        check_input_size(img, "InnovationCNN image")
        if img.shape[0] != state.shape[0] or img.shape[-2:] != state.shape[-2:]:
            raise ValueError(f"InnovationCNN: image {tuple(img.shape)} and state {tuple(state.shape)} differ in "
                             "batch or size")
        state_rec = None
        feats = None
        if self.autoencoder is not None:
            ae = self.autoencoder(state)
            state_rec, feats = ae["state_rec"], ae["feats"]
        est = self.estimator(img, feats)
        return {"innov": est["innov"], "state_rec": state_rec, "seg": est["seg"]}

    def load_torchvision_weights(self, path: str | os.PathLike) -> None:
        """ImageNet ResNet-18 initialisation of both encoders from a torchvision state_dict file: the estimator's
        conv1 gets the RGB filters on the image channels (zeros on coordinate channels), the autoencoder's the
        channel-averaged filters (see :func:`innovcnn.nets.resnet.load_torchvision_weights`)."""
        self.estimator.encoder.load_torchvision_weights(path, conv1="rgb_first")
        if self.autoencoder is not None:
            self.autoencoder.encoder.load_torchvision_weights(path, conv1="mean")
