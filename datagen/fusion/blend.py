"""Blending a placed cut-out into the output image: photometric variety of the cut-out, then one of
:data:`BLEND_MODES` (see :mod:`datagen.fusion.compose` for what each does), with Poisson image editing solved by a
sine transform (:func:`poisson_blend`).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..config.pipeline import FuseConfig
from ..config.validation import BLEND_MODES
from ..scene.poses import axis_angle_rotation
from .placement import Placement, warp_rgb
from .source import ComposeError, Cutout

__all__ = ["POISSON_MARGIN", "poisson_blend", "paste"]

#: free pixels needed between a Poisson-blended mask and the image border
POISSON_MARGIN = 3


def _photometric(rgb: np.ndarray, mask: np.ndarray, rng: np.random.Generator, fc: FuseConfig) -> np.ndarray:
    """Photometric variety of one cut-out crop (h, w, 3) uint8 RGB; ``mask`` (h, w) bool marks its pixels.

    Brightness x [1 - b, 1 + b]; contrast x [1 - c, 1 + c] about the cut-out's mean grey; hue: a rotation of
    the colour about the grey axis by an angle in [-hue_deg, hue_deg]; gaussian noise of a std drawn in
    [0, noise_std] (0..255 units), drawn by OpenCV's per-thread generator seeded from ``rng``. Returns a new
    uint8 crop (saturated, rounded)."""
    fb = 1.0 + rng.uniform(-fc.brightness, fc.brightness)
    fcn = 1.0 + rng.uniform(-fc.contrast, fc.contrast)
    hue = np.deg2rad(rng.uniform(-fc.hue_deg, fc.hue_deg))
    sigma = rng.uniform(0.0, fc.noise_std)
    seed = int(rng.integers(2 ** 31))
    mean = float(np.mean(cv2.mean(rgb, mask.view(np.uint8))[:3]))
    A = fb * fcn * axis_angle_rotation([1.0, 1.0, 1.0], hue)
    b = np.full((3, 1), fb * (1.0 - fcn) * mean)
    out = cv2.transform(rgb, np.hstack([A, b]))
    if sigma > 0:
        h, w = out.shape[:2]
        noise = np.empty((h, w * 3), np.float32)
        cv2.setRNGSeed(seed)
        cv2.randn(noise, 0.0, float(sigma))  # type: ignore[call-overload]  # stub: mean/stddev take a Scalar
        out = cv2.add(out.reshape(h, w * 3), noise, dtype=cv2.CV_8U).reshape(h, w, 3)
    return out



def _blend_alpha(view: np.ndarray, fg: np.ndarray, alpha: np.ndarray) -> None:
    """view = alpha * fg + (1 - alpha) * view, in place; alpha (h, w) float32 in [0, 1]."""
    a = alpha[..., None]
    res = fg.astype(np.float32) * a + view.astype(np.float32) * (1.0 - a) + 0.5
    view[...] = res.astype(np.uint8)


def _inward_alpha(mask: np.ndarray, blurred: np.ndarray) -> np.ndarray:
    """Alpha 0 at and outside the mask edge, ramping to 1 inside: clip(2 * blurred - 1, 0, 1) * mask."""
    return np.clip(2.0 * blurred - 1.0, 0.0, 1.0) * mask


def _motion_kernel(rng: np.random.Generator) -> np.ndarray:
    """A normalised linear motion-blur kernel (L, L) float32: a line of length L in 3..9 px at a random angle."""
    length = int(rng.integers(3, 10))
    angle = rng.uniform(0.0, np.pi)
    ker = np.zeros((length, length), np.float32)
    c = (length - 1) / 2.0
    dx, dy = np.cos(angle) * c, np.sin(angle) * c
    cv2.line(ker, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
    return ker / ker.sum()


def poisson_blend(src: np.ndarray, dst: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Poisson image editing (Perez et al. 2003, the guided interpolation of ``cv2.seamlessClone`` with
    NORMAL_CLONE, solved exactly and fast with a sine transform).

    Over the rectangle of the arrays, find f with f = dst on the rectangle's outer ring and, at every inner
    pixel p, sum over its 4 neighbours q of (f_p - f_q) = sum of v_pq, where v_pq = src_p - src_q when p or q
    is in ``mask`` and dst_p - dst_q otherwise. So the cut-out keeps its gradients and its colours adapt to
    the destination. f = dst + g with g = 0 on the ring, -laplacian(g) = div of the (src - dst) gradients on
    mask edges: diagonal in the DST-I basis.

    Args: src, dst (h, w, 3) (any real dtype), mask (h, w) bool not touching the outer ring; h, w >= 3.
    The transform is fastest when h - 1 and w - 1 have only small prime factors.
    Returns: f (h, w, 3) float32 (not clipped).
    """
    from scipy import fft

    e = src.astype(np.float32) - dst.astype(np.float32)
    mx = (mask[:, :-1] | mask[:, 1:])[..., None]
    my = (mask[:-1] | mask[1:])[..., None]
    dx = np.where(mx, e[:, :-1] - e[:, 1:], np.float32(0))
    dy = np.where(my, e[:-1] - e[1:], np.float32(0))
    rho = np.zeros_like(e)
    rho[:, :-1] += dx
    rho[:, 1:] -= dx
    rho[:-1] += dy
    rho[1:] -= dy
    inner = rho[1:-1, 1:-1]
    n, k = inner.shape[:2]
    lam = ((4.0 - 2.0 * np.cos(np.pi * np.arange(1, n + 1) / (n + 1)))[:, None]
           - 2.0 * np.cos(np.pi * np.arange(1, k + 1) / (k + 1))[None, :]).astype(np.float32)
    g = fft.idstn(fft.dstn(inner, type=1, axes=(0, 1), norm="ortho") / lam[..., None], type=1, axes=(0, 1),
                  norm="ortho")
    f = dst.astype(np.float32)
    f[1:-1, 1:-1] += g
    return f


def _mask_over(p: Placement, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """p's mask over the output rect [x0, x0 + w) x [y0, y0 + h): (h, w) bool, False outside p's ROI."""
    out = np.zeros((h, w), bool)
    ax0, ay0 = max(x0, p.x0), max(y0, p.y0)
    ax1, ay1 = min(x0 + w, p.x0 + p.mask.shape[1]), min(y0 + h, p.y0 + p.mask.shape[0])
    if ax1 > ax0 and ay1 > ay0:
        out[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = p.mask[ay0 - p.y0:ay1 - p.y0, ax0 - p.x0:ax1 - p.x0]
    return out


def _fast_span(lo: int, hi: int, limit: int) -> tuple[int, int] | None:
    """A span [a, b) within [0, limit) holding [lo - 1, hi + 1) whose inner length b - a - 2 plus one is a
    fast transform size; None when none fits."""
    from scipy import fft

    n = fft.next_fast_len(hi - lo + 1, real=True) - 1       # inner length
    total = n + 2
    a = lo - 1 - (total - (hi - lo + 2)) // 2
    a = min(max(a, 0), limit - total)
    if a < 0 or a > lo - 1 or a + total < hi + 1:
        return None
    return a, a + total


def paste(out: np.ndarray, p: Placement, cut: Cutout, mode: str, rng: np.random.Generator,
           fc: FuseConfig) -> str:
    """Warp, vary and blend one cut-out into ``out`` (H, W, 3) uint8 in place; returns the mode used
    (``poisson`` falls back to ``gaussian`` within :data:`POISSON_MARGIN` px of the image border)."""
    H, W = out.shape[:2]
    h, w = p.mask.shape
    m = p.mask
    if mode == "poisson":
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        by0, by1 = p.y0 + int(ys[0]), p.y0 + int(ys[-1]) + 1
        bx0, bx1 = p.x0 + int(xs[0]), p.x0 + int(xs[-1]) + 1
        near_border = (bx0 < POISSON_MARGIN or by0 < POISSON_MARGIN or bx1 > W - POISSON_MARGIN
                       or by1 > H - POISSON_MARGIN)
        sy = None if near_border else _fast_span(by0, by1, H)
        sx = None if near_border else _fast_span(bx0, bx1, W)
        if sy is None or sx is None or min(by1 - by0, bx1 - bx0) < 2:
            mode = "gaussian"
        else:
            (y0, y1), (x0, x1) = sy, sx
            mc = _mask_over(p, x0, y0, x1 - x0, y1 - y0)
            fg = _photometric(warp_rgb(p, cut, x0, y0, x1 - x0, y1 - y0), mc, rng, fc)
            view = out[y0:y1, x0:x1]
            f = poisson_blend(fg, view, mc)
            np.clip(f, 0.0, 255.0, out=f)
            f += 0.5
            view[mc] = f.astype(np.uint8)[mc]
            return "poisson"
    fg = _photometric(warp_rgb(p, cut, p.x0, p.y0, w, h), m, rng, fc)
    view = out[p.y0:p.y0 + h, p.x0:p.x0 + w]
    if mode == "none":
        view[m] = fg[m]
        return mode
    mf = m.astype(np.float32)
    if mode == "gaussian":
        sigma = rng.uniform(0.5, 1.5)
        _blend_alpha(view, fg, _inward_alpha(mf, cv2.GaussianBlur(mf, (0, 0), sigma)))
        return mode
    if mode == "box":
        k = int(rng.integers(1, 4)) * 2 + 1
        _blend_alpha(view, fg, _inward_alpha(mf, cv2.blur(mf, (k, k))))
        return mode
    if mode == "motion":
        ker = _motion_kernel(rng)
        r = ker.shape[0] // 2 + 1
        x0, y0 = max(p.x0 - r, 0), max(p.y0 - r, 0)
        x1, y1 = min(p.x0 + w + r, W), min(p.y0 + h + r, H)
        pad = ((p.y0 - y0, y1 - p.y0 - h), (p.x0 - x0, x1 - p.x0 - w))
        a: np.ndarray = np.pad(mf, pad)
        pre = np.pad(fg.astype(np.float32) * mf[..., None], pad + ((0, 0),))
        pre = cv2.filter2D(pre, -1, ker, borderType=cv2.BORDER_CONSTANT)
        a = cv2.filter2D(a, -1, ker, borderType=cv2.BORDER_CONSTANT)
        big = out[y0:y1, x0:x1]
        res = pre + big.astype(np.float32) * (1.0 - a)[..., None] + 0.5
        big[...] = np.clip(res, 0.0, 255.0).astype(np.uint8)
        return mode
    raise ComposeError(f"unknown blending mode {mode!r}; valid modes: {', '.join(BLEND_MODES)}")

