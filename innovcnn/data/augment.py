"""Training augmentation: one affine per sample (resize to the training size, scale, rotation, crop) and
photometric jitter (brightness, contrast, saturation, hue, blur), after clean-pvnet's training transforms.

Pixel convention (docs/design.md, "Pixel and camera conventions"): x = column, y = row, pixel (i, j) centred at
integer coordinates; an image of width W covers x in [-0.5, W - 0.5]. ``cv2.warpAffine(src, M)`` computes
``dst(x, y) = src(M^-1 (x, y))`` on integer pixel centres in that same convention, so a keypoint p of the source
maps exactly to ``M @ [p, 1]``.

Matrices: every affine here is (3, 3) float64 mapping *source* pixel coordinates (the full-size image the
mask and the annotated keypoints refer to) to *output* pixel coordinates; :func:`augment` returns its top
two rows.

* Resize (H0, W0) -> (h, w) keeps the image extent: ``x' = sx * (x + 0.5) - 0.5``, ``sx = w / W0``, i.e.
  ``x' = sx * x + (sx - 1) / 2`` (for 640 -> 160: ``x' = x / 4 - 3 / 8``; source pixels 0..3 form output
  pixel 0, whose centre is source x = 1.5).
* An image decoded at 1/f (``cv2.IMREAD_REDUCED_COLOR_f`` of a JPEG, or ``cv2.resize(..., INTER_AREA)`` by
  an integer factor f) has pixel u covering source pixels f*u .. f*u + f - 1, centred at source
  ``f * u + (f - 1) / 2`` (:func:`reduced_grid`). It is warped with ``M @ reduced_grid(f)``.
* Augmented: ``M = T(d) @ C(c, s, theta) @ B`` with B the resize, C a rotation by theta and a scale s about
  the visible mask's centroid c (output coordinates), T(d) a random crop offset that keeps at least
  ``min_visible`` of the visible-mask pixels inside the output window.
"""

from __future__ import annotations

import math
from typing import cast

import cv2
import numpy as np

from ..config import AugmentConfig

__all__ = ["augment", "resize_affine", "reduced_grid", "sample_affine", "transform_points", "warp_image",
           "warp_mask", "color_jitter", "random_blur", "zoom_affine", "mask_box", "sample_zoom_affine"]

_MAX_MASK_POINTS = 2048   # mask pixels used to measure how much of the object stays in view
_CROP_TRIES = 10


# ---------------------------------------------------------------------------------------------- geometry


def resize_affine(src_hw: tuple[int, int], out_hw: tuple[int, int]) -> np.ndarray:
    """(3, 3) affine resizing an (H0, W0) image to (h, w), extent-preserving (pixel centres at integers):
    ``x' = sx * x + (sx - 1) / 2`` with ``sx = w / W0``; the same in y with ``sy = h / H0``."""
    (H0, W0), (h, w) = src_hw, out_hw
    sx, sy = w / W0, h / H0
    return np.array([[sx, 0.0, (sx - 1) / 2], [0.0, sy, (sy - 1) / 2], [0.0, 0.0, 1.0]])


def reduced_grid(f: int) -> np.ndarray:
    """(3, 3) affine from the pixel grid of an image reduced by the integer factor ``f`` to source pixels:
    reduced pixel u is centred at source ``f * u + (f - 1) / 2``."""
    return np.array([[f, 0.0, (f - 1) / 2], [0.0, f, (f - 1) / 2], [0.0, 0.0, 1.0]])


def transform_points(M: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a (2, 3) or (3, 3) affine to (N, 2) points; returns (N, 2) float64."""
    M = np.asarray(M, np.float64)
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    return pts @ M[:2, :2].T + M[:2, 2]


def _about(c: np.ndarray, s: float, theta: float) -> np.ndarray:
    """(3, 3): scale s and rotate by theta (radians, x towards y) about point c."""
    cs, sn = s * math.cos(theta), s * math.sin(theta)
    A = np.array([[cs, -sn], [sn, cs]])
    out = np.eye(3)
    out[:2, :2] = A
    out[:2, 2] = c - A @ c
    return out


def _translate(d: np.ndarray) -> np.ndarray:
    out = np.eye(3)
    out[:2, 2] = d
    return out


def _inside_fraction(pts: np.ndarray, out_hw: tuple[int, int]) -> float:
    h, w = out_hw
    x, y = pts[:, 0], pts[:, 1]
    return float(np.mean((x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5)))


def _mask_points(mask: np.ndarray, stride: int) -> np.ndarray | None:
    """(N, 2) source pixel coordinates of mask pixels on a grid of step ``stride`` (about the output's
    pixel density; every pixel if that finds none), at most ``_MAX_MASK_POINTS``; None for an empty mask."""
    o = stride // 2
    nz = cv2.findNonZero(np.ascontiguousarray(mask[o::stride, o::stride], dtype=np.uint8)) if stride > 1 else None
    if nz is not None:
        pts = nz.reshape(-1, 2) * stride + o
    else:
        nz = cv2.findNonZero(np.ascontiguousarray(mask, dtype=np.uint8))
        if nz is None:
            return None
        pts = nz.reshape(-1, 2)
    if len(pts) > _MAX_MASK_POINTS:
        pts = pts[:: -(-len(pts) // _MAX_MASK_POINTS)]
    return pts


def sample_affine(mask: np.ndarray, out_hw: tuple[int, int], rng: np.random.Generator,
                  cfg: AugmentConfig | None) -> np.ndarray:
    """Draw the (3, 3) source -> output affine for one sample.

    Args:
        mask: (H0, W0) visible mask of the instance at source resolution (nonzero = object).
        out_hw: (h, w) output size in pixels.
        rng: the sample's generator (draws: scale, angle, then crop offsets).
        cfg: None or ``enable=False``: the plain resize.
    """
    B = resize_affine(mask.shape[:2], out_hw)
    if cfg is None or not cfg.enable:
        return B
    pts = _mask_points(mask, max(1, int(min(mask.shape[0] / out_hw[0], mask.shape[1] / out_hw[1]))))
    if pts is None:  # nothing to keep in view: resize only
        return B
    pts = transform_points(B, pts)
    c = pts.mean(axis=0)
    s = rng.uniform(cfg.scale[0], cfg.scale[1])
    theta = math.radians(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg))
    G = _about(c, s, theta) @ B
    if not cfg.crop:
        return G
    q = transform_points(_about(c, s, theta), pts)
    h, w = out_hw
    best_d, best_f = np.zeros(2), -1.0       # the first try replaces them (f >= 0)
    for _ in range(_CROP_TRIES):
        d = rng.uniform([0.0, 0.0], [w - 1.0, h - 1.0]) - c
        f = _inside_fraction(q + d, out_hw)
        if f >= cfg.min_visible:
            return _translate(d) @ G
        if f > best_f:
            best_d, best_f = d, f
    # fall back to whichever keeps most in view: the best try, no shift, or the mask's box centred
    centred = np.array([(w - 1) / 2, (h - 1) / 2]) - (q.min(axis=0) + q.max(axis=0)) / 2
    for d in (np.zeros(2), centred):
        f = _inside_fraction(q + d, out_hw)
        if f > best_f:
            best_d, best_f = d, f
    return _translate(best_d) @ G


def mask_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Centre (2,) and size (2,) in pixels of the box of a mask's nonzero pixels, in the mask's pixel grid
    (pixel extents: a single pixel at (x, y) has centre (x, y) and size (1, 1)); None when the mask is empty."""
    nz = cv2.findNonZero(np.ascontiguousarray(mask, dtype=np.uint8))
    if nz is None:
        return None
    x, y, w, h = cv2.boundingRect(nz)
    return np.array([x + (w - 1) / 2, y + (h - 1) / 2], np.float64), np.array([w, h], np.float64)


def zoom_affine(center, size, out_hw: tuple[int, int], fill: float, theta: float = 0.0) -> np.ndarray:
    """(3, 3) source -> output affine of a zoomed crop: the box (``center``, ``size``, source pixels) is
    centred in the (h, w) output and scaled so that its larger side (relative to the output's) covers
    ``fill`` of the output; ``theta`` (radians) rotates about the output centre. Without rotation the crop's
    camera is the pinhole ``M @ K_source``."""
    h, w = out_hw
    size = np.maximum(np.asarray(size, np.float64), 1.0)
    s = fill * min(w / size[0], h / size[1])
    oc = np.array([(w - 1) / 2, (h - 1) / 2])
    M = np.eye(3)
    M[:2, :2] = s * np.eye(2)
    M[:2, 2] = oc - s * np.asarray(center, np.float64)
    return _about(oc, 1.0, theta) @ M if theta else M


def sample_zoom_affine(mask: np.ndarray, out_hw: tuple[int, int], rng: np.random.Generator, fill: float,
                       fill_jitter, shift: float, rotation_deg: float) -> np.ndarray | None:
    """A training crop as :func:`zoom_affine` makes it at test time, jittered: the visible mask's box
    (source pixels) with its centre moved by up to ``shift`` x its size, ``fill`` times a factor drawn from
    ``fill_jitter`` and a rotation in +- ``rotation_deg``. None for an empty mask."""
    box = mask_box(mask)
    if box is None:
        return None
    c, size = box
    c = c + rng.uniform(-shift, shift, 2) * size
    f = fill * rng.uniform(fill_jitter[0], fill_jitter[1])
    theta = math.radians(rng.uniform(-rotation_deg, rotation_deg)) if rotation_deg else 0.0
    return zoom_affine(c, size, out_hw, f, theta)


def warp_image(img: np.ndarray, M: np.ndarray, out_hw: tuple[int, int], reduction: int = 1) -> np.ndarray:
    """Warp an image (bilinear, black border) by the source -> output affine ``M`` (3, 3).

    ``img`` is at 1/``reduction`` of the source size (see :func:`reduced_grid`). Where the warp would shrink
    it by 2 or more, it is first area-averaged by a power of two (same grid convention), so that the
    bilinear warp does not alias.
    """
    h, w = out_hw
    Mi = M @ reduced_grid(reduction)
    shrink = 1.0 / math.sqrt(abs(np.linalg.det(Mi[:2, :2])))
    g = 1
    while 2 * g <= shrink and img.shape[0] % (2 * g) == 0 and img.shape[1] % (2 * g) == 0:
        g *= 2
    if g > 1:
        img = cv2.resize(img, (img.shape[1] // g, img.shape[0] // g), interpolation=cv2.INTER_AREA)
        Mi = Mi @ reduced_grid(g)
    if img.shape[:2] == (h, w) and np.allclose(Mi, np.eye(3), rtol=0.0, atol=1e-9):
        return img.copy()
    return cv2.warpAffine(img, Mi[:2], (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)


def warp_mask(mask: np.ndarray, M: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Warp a (H0, W0) source-resolution mask (nearest neighbour) by ``M`` (3, 3); returns (h, w) uint8 0/1."""
    h, w = out_hw
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    out = cv2.warpAffine(m, M[:2], (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)
    return (out > 0).astype(np.uint8)


# -------------------------------------------------------------------------------------------- photometric


def color_jitter(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """torchvision-style ColorJitter on an (h, w, 3) uint8 RGB image: brightness, contrast, saturation, hue
    in a random order, clamped to [0, 255] after each; returns uint8. Gray is BT.601 luma
    (0.299 R + 0.587 G + 0.114 B, OpenCV's RGB2GRAY, as torchvision)."""
    order = rng.permutation(4)
    b = rng.uniform(max(0.0, 1 - cfg.brightness), 1 + cfg.brightness)
    c = rng.uniform(max(0.0, 1 - cfg.contrast), 1 + cfg.contrast)
    s = rng.uniform(max(0.0, 1 - cfg.saturation), 1 + cfg.saturation)
    hshift = rng.uniform(-cfg.hue, cfg.hue)
    x: np.ndarray = img.astype(np.float32)
    for op in order:
        if op == 0 and cfg.brightness > 0:
            x *= b
        elif op == 1 and cfg.contrast > 0:
            m = float(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).mean())
            x *= c
            x += m * (1 - c)
        elif op == 2 and cfg.saturation > 0:
            g = cv2.cvtColor(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
            x = cv2.addWeighted(x, s, g, 1 - s, 0.0)
        elif op == 3 and cfg.hue > 0:
            # float32 in, float32 out (cv2's stubs type the result as integer or floating)
            hsv = cast(np.ndarray, cv2.cvtColor(x * (1.0 / 255.0), cv2.COLOR_RGB2HSV))  # H in degrees [0, 360)
            h = hsv[..., 0]
            h += (hshift * 360.0) % 360.0                           # in [0, 720)
            np.subtract(h, 360.0, out=h, where=h >= 360.0)          # wrap into [0, 360)
            x = cast(np.ndarray, cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB))
            x *= 255.0
        else:
            continue
        np.clip(x, 0.0, 255.0, out=x)
    return (x + 0.5).astype(np.uint8)


def random_blur(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """With probability ``cfg.blur_prob``, a Gaussian blur with sigma uniform in ``cfg.blur_sigma`` (px)."""
    if cfg.blur_prob > 0 and rng.random() < cfg.blur_prob:
        return cv2.GaussianBlur(img, (0, 0), rng.uniform(cfg.blur_sigma[0], cfg.blur_sigma[1]))
    return img


# ----------------------------------------------------------------------------------------------- entry


def augment(img: np.ndarray, mask: np.ndarray, kpts_2d: np.ndarray, rng: np.random.Generator,
            out_hw: tuple[int, int], cfg: AugmentConfig | None, reduction: int = 1, M: np.ndarray | None = None):
    """Augment one sample and bring it to the training resolution.

    Args:
        img: (H0 / reduction, W0 / reduction, 3) uint8 RGB (rounded up when the size is not a multiple).
        mask: (H0, W0) visible mask at source resolution (nonzero = object); it defines the source grid.
        kpts_2d: (K, 2) keypoints, source pixels (may lie outside the image).
        rng: the sample's generator.
        out_hw: (h, w) output size.
        cfg: None or ``enable=False``: resize only, no photometric change.
        reduction: the factor ``img`` was decoded at (1, 2, 4, 8), see :func:`reduced_grid`.
        M: (3, 3) source -> output affine to use instead of drawing one (a zoomed crop).
    Returns:
        img (h, w, 3) uint8 RGB, mask (h, w) uint8 0/1, kpts_2d (K, 2) float64 output pixels,
        M (2, 3) float64 source -> output pixels (``kpts_out = M @ [x, y, 1]``).
    """
    H0, W0 = mask.shape[:2]
    exp = (-(-H0 // reduction), -(-W0 // reduction))
    if img.shape[:2] != exp:
        raise ValueError(f"image is {img.shape[1]}x{img.shape[0]} px, expected {exp[1]}x{exp[0]} "
                         f"(mask {W0}x{H0} px at reduction {reduction})")
    if M is None:
        M = sample_affine(mask, out_hw, rng, cfg)
    out_img = warp_image(img, M, out_hw, reduction)
    out_mask = warp_mask(mask, M, out_hw)
    out_kpts = transform_points(M, kpts_2d)
    if cfg is not None and cfg.enable:
        out_img = random_blur(out_img, rng, cfg)
        if cfg.brightness > 0 or cfg.contrast > 0 or cfg.saturation > 0 or cfg.hue > 0:
            out_img = color_jitter(out_img, rng, cfg)
    return out_img, out_mask, out_kpts, M[:2].copy()
