"""datagen.fusion.blend: pasting a placed cut-out into the output image. The photometric variety (brightness, contrast,
hue rotation about the grey axis, noise), the blend modes (none, gaussian, box, motion, poisson) on tiny images
with known answers, and Poisson image editing (``poisson_blend``) against its own discrete equations.

The cut-out is a 20 x 24 rectangle placed by the identity move (same camera, same pixel, no turn: H = I), so
the warped cut-out is the source image itself and every expected value is computed by hand here."""
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.config.pipeline import FuseConfig
from datagen.config.validation import BLEND_MODES
from datagen.fusion.blend import POISSON_MARGIN, paste, poisson_blend
from datagen.fusion.placement import place_cutout
from datagen.fusion.source import ComposeError, Cutout, SourceInstance

HS, WS = 64, 80
PLAIN = dict(brightness=0.0, contrast=0.0, hue_deg=0.0, noise_std=0.0)


def _rect(y0=20, y1=40, x0=28, x1=52, shape=(HS, WS)) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


def _placed(src_rgb: np.ndarray, mask: np.ndarray):
    """(Placement, Cutout) of ``mask`` over ``src_rgb`` moved by the identity (it stays where it is)."""
    K = np.array([[200.0, 0.0, 40.0], [0.0, 200.0, 32.0], [0.0, 0.0, 1.0]])
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    box = (int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max()))
    x0, y0 = max(box[0] - 2, 0), max(box[1] - 2, 0)
    x1, y1 = min(box[2] + 3, w), min(box[3] + 3, h)
    cut = Cutout(rgb=src_rgb[y0:y1, x0:x1].copy(), mask=np.where(mask[y0:y1, x0:x1], 255, 0).astype(np.uint8),
                 x0=x0, y0=y0, box=box)
    uv = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
    t = np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0]) * 500.0
    src = SourceInstance(obj_id=1, rgb=Path("unused.jpg"), mask_visib=Path("unused.png"), R_m2c=np.eye(3),
                         t_m2c=t, K=K, visib_fract=1.0, scene_id=0, im_id=0, inst=0)
    p = place_cutout(src, cut, K, w, h, uv, 0.0)
    full = np.zeros((h, w), bool)
    full[p.y0:p.y0 + p.mask.shape[0], p.x0:p.x0 + p.mask.shape[1]] = p.mask
    assert np.array_equal(full, mask)                  # the identity move: the mask stays where it was
    return p, cut


def _texture(seed=0, lo=40, hi=180) -> np.ndarray:
    return np.random.default_rng(seed).integers(lo, hi, (HS, WS, 3), dtype=np.uint8)


def _flat(value) -> np.ndarray:
    return np.full((HS, WS, 3), value, np.uint8)


def _distance_inside(mask: np.ndarray) -> np.ndarray:
    """Chessboard distance of each mask pixel to the nearest pixel outside (1 at the edge)."""
    return cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_C, 3)[1:-1, 1:-1]


def test_none_copies_the_cut_out_pixels_and_nothing_else():
    src, bg = _texture(0), _texture(1)
    mask = _rect()
    mask[25, 30] = False                                      # a hole stays background
    p, cut = _placed(src, mask)
    out = bg.copy()
    assert paste(out, p, cut, "none", np.random.default_rng(0), FuseConfig(**PLAIN)) == "none"
    assert np.array_equal(out[mask], src[mask]) and np.array_equal(out[~mask], bg[~mask])


@pytest.mark.parametrize("mode,reach", [("gaussian", 0), ("box", 0), ("motion", 5)])
@pytest.mark.parametrize("seed", range(4))
def test_soft_edges_are_a_mix_of_cut_out_and_background(mode, reach, seed):
    """With a flat cut-out F over a flat background B every pixel is a mix of the two; pixels outside the mask
    (farther than the motion kernel's reach) keep B, and pixels deep inside are F."""
    F, B = np.array([200, 60, 120], np.uint8), np.array([40, 220, 120], np.uint8)
    mask = _rect()
    p, cut = _placed(np.broadcast_to(F, (HS, WS, 3)).copy(), mask)
    out = np.broadcast_to(B, (HS, WS, 3)).copy()
    assert paste(out, p, cut, mode, np.random.default_rng(seed), FuseConfig(**PLAIN)) == mode
    depth = _distance_inside(mask)
    far = ~mask & (_distance_inside(~mask) > reach)
    assert np.array_equal(out[far], np.broadcast_to(B, out[far].shape))
    assert np.array_equal(out[depth >= 7], np.broadcast_to(F, out[depth >= 7].shape))
    lo, hi = np.minimum(F, B), np.maximum(F, B)
    assert np.all((out >= lo) & (out <= hi))
    # one mixing weight per pixel, the same in every channel: (out - B) / (F - B) agree for R and G
    f, b = F.astype(float), B.astype(float)
    a_r = (out[..., 0] - b[0]) / (f[0] - b[0])
    a_g = (out[..., 1] - b[1]) / (f[1] - b[1])
    assert np.abs(a_r - a_g).max() <= 1.0 / 160 + 1e-9
    if mode != "motion":          # the middle of each side is blended, not hard (a motion blur along a side
        mid = a_r[[30, 30, 20, 39], [28, 51, 40, 40]]        # may leave that side as it is)
        assert np.all((mid > 0.0) & (mid < 1.0))
    # the weight does not fall inwards along the middle row
    row = a_r[30, 28:40]
    assert np.all(np.diff(row) >= -1.0 / 160)
    if mode == "motion":
        assert np.any(a_r[~mask] > 0)                                    # the smear leaves the mask


@pytest.mark.parametrize("seed", range(6))
def test_the_box_edge_ramps_from_the_mask_edge_inwards(seed):
    """alpha = clip(2 * blurred - 1, 0, 1) inside the mask. Across a straight side, a k x k box blur (k = 2r + 1)
    gives a pixel d px inside (d = 1 at the edge) the blurred value (r + d) / k, so alpha = 2 (r + d) / k - 1 for
    d <= r and 1 beyond. The placement's mask is given a wide empty margin so that the blur sees no border."""
    F, B = 200.0, 40.0
    mask = _rect()
    p, cut = _placed(_flat(int(F)), mask)
    p = dataclasses.replace(p, x0=p.x0 - 6, y0=p.y0 - 6, mask=np.pad(p.mask, 6))
    out = _flat(int(B))
    assert paste(out, p, cut, "box", np.random.default_rng(seed), FuseConfig(**PLAIN)) == "box"
    row = out[30, 28:40, 0].astype(float)                       # from the left side inwards
    profiles = {k: [min(2 * ((k - 1) // 2 + d) / k - 1, 1.0) for d in range(1, 13)] for k in (3, 5, 7)}
    expected = {k: [np.floor(F * a + B * (1 - a) + 0.5) for a in prof] for k, prof in profiles.items()}
    assert any(list(row) == e for e in expected.values()), row
    assert np.array_equal(out[~mask], _flat(int(B))[~mask])


def test_poisson_of_a_flat_cut_out_on_a_flat_background_changes_nothing():
    """A cut-out without gradients takes the background's colour entirely (Perez et al.)."""
    p, cut = _placed(_flat(210), _rect())
    out = _flat(35)
    assert paste(out, p, cut, "poisson", np.random.default_rng(0), FuseConfig(**PLAIN)) == "poisson"
    assert np.array_equal(out, _flat(35))


def test_poisson_keeps_the_background_outside_the_mask_and_the_cut_outs_gradients_inside():
    src, bg = _texture(3), _flat(90)
    mask = _rect()
    p, cut = _placed(src, mask)
    out = bg.copy()
    assert paste(out, p, cut, "poisson", np.random.default_rng(0), FuseConfig(**PLAIN)) == "poisson"
    assert np.array_equal(out[~mask], bg[~mask])
    inner = _rect(21, 39, 29, 51)
    assert not np.array_equal(out[inner], src[inner])           # its colours adapt to the background
    # the offset that adapts them is smooth: neighbouring differences are the source's, nearly
    d_out = np.diff(out.astype(float), axis=1)[inner[:, 1:] & inner[:, :-1]]
    d_src = np.diff(src.astype(float), axis=1)[inner[:, 1:] & inner[:, :-1]]
    assert np.median(np.abs(d_out - d_src)) <= 2.0 and np.abs(d_src).mean() > 20


def test_poisson_near_the_border_falls_back_to_gaussian():
    mask = _rect(POISSON_MARGIN - 1, 20, 28, 52)                 # within the margin of the top row
    p, cut = _placed(_texture(4), mask)
    out = _flat(90)
    assert paste(out, p, cut, "poisson", np.random.default_rng(0), FuseConfig(**PLAIN)) == "gaussian"
    assert np.array_equal(out[~mask], _flat(90)[~mask])
    mask = _rect(POISSON_MARGIN, 20, 28, 52)                     # just clear of it
    p, cut = _placed(_texture(4), mask)
    assert paste(_flat(90), p, cut, "poisson", np.random.default_rng(0), FuseConfig(**PLAIN)) == "poisson"


def test_unknown_mode_names_the_valid_ones():
    p, cut = _placed(_texture(0), _rect())
    with pytest.raises(ComposeError) as e:
        paste(_flat(0), p, cut, "feather", np.random.default_rng(0), FuseConfig(**PLAIN))
    assert "'feather'" in str(e.value) and all(m in str(e.value) for m in BLEND_MODES)
    assert BLEND_MODES == ("none", "gaussian", "box", "motion", "poisson")


def _pasted(mask, seed, **photometric) -> np.ndarray:
    """The pasted pixels (mask order, float) of the texture cut-out with only ``photometric`` on."""
    p, cut = _placed(_texture(5), mask)
    out = _flat(0)
    paste(out, p, cut, "none", np.random.default_rng(seed), FuseConfig(**{**PLAIN, **photometric}))
    return out[mask].astype(float)


@pytest.mark.parametrize("seed", range(3))
def test_photometric_variety(seed):
    mask = _rect()
    fg = _texture(5)[mask].astype(float)
    # brightness: one factor f in [1 - b, 1 + b] for every pixel and channel, out = round(f * fg): the
    # intervals [(out - 0.5) / fg, (out + 0.5) / fg] of all pixels meet, within [0.7, 1.3]
    out = _pasted(mask, seed, brightness=0.3)
    lo, hi = ((out - 0.5) / fg).max(), ((out + 0.5) / fg).min()
    assert lo <= hi + 1e-9 and 0.7 - 1e-9 <= hi and lo <= 1.3 + 1e-9
    # contrast: out = round(mean + c (fg - mean)) about the cut-out's mean grey, c in [1 - c, 1 + c]
    out = _pasted(mask, seed, contrast=0.4)
    mean = fg.mean()
    away = np.abs(fg - mean) > 5
    e1, e2 = (out - 0.5 - mean)[away] / (fg - mean)[away], (out + 0.5 - mean)[away] / (fg - mean)[away]
    lo, hi = np.minimum(e1, e2).max(), np.maximum(e1, e2).min()
    assert lo <= hi + 1e-9 and 0.6 - 1e-9 <= hi and lo <= 1.4 + 1e-9
    assert abs(out.mean() - mean) < 0.5
    # hue: a rotation about the grey axis keeps each pixel's grey level and its distance from grey
    out = _pasted(mask, seed, hue_deg=30.0)
    assert np.abs(out.sum(1) - fg.sum(1)).max() <= 1.5
    chroma = np.linalg.norm(fg - fg.mean(1, keepdims=True), axis=1)
    assert np.abs(np.linalg.norm(out - out.mean(1, keepdims=True), axis=1) - chroma).max() <= 1.5
    # noise: zero-mean, its std at most noise_std
    out = _pasted(mask, seed, noise_std=6.0)
    assert abs((out - fg).mean()) < 0.3 and (out - fg).std() <= 6.0 * 1.05
    # seeded: the same generator state gives the same pixels, another one others
    every = dict(brightness=0.2, contrast=0.2, hue_deg=8.0, noise_std=4.0)
    assert np.array_equal(_pasted(mask, seed, **every), _pasted(mask, seed, **every))
    assert not np.array_equal(_pasted(mask, seed, **every), _pasted(mask, seed + 10, **every))


def _residual(f, src, dst, mask):
    """The discrete Poisson equations of poisson_blend's docstring at every inner pixel p:
    sum over the 4 neighbours q of (f_p - f_q) - v_pq, with v_pq = src_p - src_q when p or q is in the
    mask and dst_p - dst_q otherwise."""
    f, s, d = (a.astype(np.float64) for a in (f, src, dst))
    h, w = mask.shape
    res = np.zeros((h - 2, w - 2, 3))
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        P = (slice(1, h - 1), slice(1, w - 1))
        Q = (slice(1 + dy, h - 1 + dy), slice(1 + dx, w - 1 + dx))
        guide = np.where((mask[P] | mask[Q])[..., None], s[P] - s[Q], d[P] - d[Q])
        res += (f[P] - f[Q]) - guide
    return res


def test_poisson_blend_solves_its_equations_and_keeps_the_outer_ring():
    rng = np.random.default_rng(7)
    h, w = 13, 18                                   # h - 1 = 12 and w - 1 = 17: a prime factor, still exact
    src = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    dst = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    mask = _rect(3, 9, 4, 12, (h, w))
    mask[6, 12:15] = True
    f = poisson_blend(src, dst, mask)
    assert f.dtype == np.float32 and f.shape == (h, w, 3)
    assert np.abs(_residual(f, src, dst, mask)).max() < 1e-2
    ring = np.ones((h, w), bool)
    ring[1:-1, 1:-1] = False
    assert np.array_equal(f[ring], dst[ring].astype(np.float32))
    # no mask: the destination itself; a source that is the destination plus a constant: the destination
    assert np.array_equal(poisson_blend(src, dst, np.zeros((h, w), bool)), dst.astype(np.float32))
    assert np.allclose(poisson_blend(dst.astype(np.float32) - 55.0, dst, mask), dst, atol=1e-3)
    # linear in (src, dst): blending sums is summing blends
    src2 = rng.normal(0, 20, (h, w, 3)).astype(np.float32)
    both = poisson_blend(src.astype(np.float32) + src2, dst.astype(np.float32) * 2, mask)
    assert np.allclose(both, poisson_blend(src, dst, mask) + poisson_blend(src2, dst, mask), atol=1e-2)
