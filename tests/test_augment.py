"""innovcnn.data.augment: the affine convention, keypoints following image content, mask/image alignment,
reduced-size decoding, crop visibility, photometric jitter."""

import cv2
import numpy as np
import pytest

from innovcnn.config import AugmentConfig
from innovcnn.data.augment import (
    augment,
    color_jitter,
    reduced_grid,
    resize_affine,
    sample_affine,
    transform_points,
    warp_image,
)

GEOM_ONLY = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, blur_prob=0.0)


def _ramp(h, w):
    """(h, w) uint8 image whose value is the column index (w <= 256)."""
    return np.tile(np.arange(w, dtype=np.uint8)[None, :], (h, 1))


def _blob_image(centres, hw=(480, 640), sigma=6.0, peak=250.0):
    """(H, W, 3) uint8: Gaussian blobs at ``centres`` (N, 2) px, pixel centres at integers."""
    H, W = hw
    img = np.zeros((H, W), np.float64)
    r = int(4 * sigma)
    for x, y in centres:
        x0, y0 = int(round(x)), int(round(y))
        ys, xs = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
        img[ys, xs] += peak * np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * sigma ** 2))
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return np.dstack([img, img, img])


def _centroid(gray, x, y, r=5):
    """Intensity-weighted centroid in a (2r+1)^2 window around (x, y)."""
    x0, y0 = int(round(x)), int(round(y))
    ys, xs = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
    w = gray[ys, xs].astype(np.float64)
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


# ---------------------------------------------------------------------------------------- convention


def test_transform_points_is_the_affine_map():
    """transform_points against explicit arithmetic: x' = a x + b y + c, y' = d x + e y + f, for 2x3 and 3x3."""
    M = np.array([[0.8, -0.3, 12.5], [0.25, 1.1, -4.0]])
    pts = np.array([[0.0, 0.0], [10.0, -2.0], [639.5, 479.5]])
    ref = np.array([[M[0, 0] * x + M[0, 1] * y + M[0, 2], M[1, 0] * x + M[1, 1] * y + M[1, 2]] for x, y in pts])
    np.testing.assert_allclose(transform_points(M, pts), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(transform_points(np.vstack([M, [0, 0, 1]]), pts), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ref, cv2.transform(pts.reshape(-1, 1, 2), M).reshape(-1, 2), atol=1e-9)


def test_resize_affine_is_extent_preserving_with_integer_centres():
    B = resize_affine((480, 640), (120, 160))
    np.testing.assert_allclose(B[:2], [[0.25, 0, -0.375], [0, 0.25, -0.375]])
    # the image corners (pixel edges) map onto the output corners
    np.testing.assert_allclose(transform_points(B, [[-0.5, -0.5], [639.5, 479.5]]), [[-0.5, -0.5], [159.5, 119.5]])
    # the centre of the source block 4u..4u+3 is the centre of output pixel u
    u, v = np.arange(160.0), np.arange(160.0) % 120
    np.testing.assert_allclose(transform_points(B, np.stack([4 * u + 1.5, 4 * v + 1.5], 1)), np.stack([u, v], 1))


def test_resize_only_shrink_area_averages_blocks():
    img = np.dstack([_ramp(64, 256)] * 3)
    out, _, _, M = augment(img, np.zeros((64, 256), np.uint8), np.zeros((0, 2)), np.random.default_rng(0),
                           (16, 64), None)
    u = np.arange(64)
    # output pixel u is the mean of source columns 4u..4u+3 = 4u + 1.5 (uint8 rounding)
    assert np.abs(out[..., 0].astype(float) - (4 * u + 1.5)[None]).max() <= 0.5
    np.testing.assert_array_equal(out, cv2.resize(img, (64, 16), interpolation=cv2.INTER_AREA))
    np.testing.assert_allclose(M, resize_affine((64, 256), (16, 64))[:2])


@pytest.mark.parametrize("out_w", [48, 96, 200])
def test_resize_only_non_integer_ratio_matches_cv2_resize_linear(out_w):
    # cv2.resize INTER_LINEAR uses the same half-pixel convention (no antialiasing above 1/2 scale)
    img = np.dstack([_ramp(32, 64)] * 3)
    out, _, _, M = augment(img, np.zeros((32, 64), np.uint8), np.zeros((0, 2)), np.random.default_rng(0),
                           (32, out_w), None)
    ref = cv2.resize(img, (out_w, 32), interpolation=cv2.INTER_LINEAR)
    inner = slice(2, out_w - 2)  # borders: warpAffine pads black, resize replicates
    assert np.abs(out[:, inner].astype(int) - ref[:, inner]).max() <= 1
    # and the ramp value at output x is the source coordinate M^-1 x
    x = np.arange(out_w)[inner]
    src_x = (x - M[0, 2]) / M[0, 0]
    assert np.abs(out[5, inner, 0] - src_x).max() <= 0.6


@pytest.mark.parametrize("f", [2, 4])
def test_reduced_jpeg_decode_grid(f):
    """OpenCV's IMREAD_REDUCED_*_f pixel u sits at source f*u + (f-1)/2 (what reduced_grid says)."""
    src = np.tile((np.arange(640) % 200 + 20).astype(np.uint8)[None], (48, 1))
    buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, 98])[1]
    red = cv2.imdecode(buf, {2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4}[f])
    assert red.shape == (48 // f, 640 // f)
    u = np.arange(red.shape[1])
    xs = transform_points(reduced_grid(f), np.stack([u, np.zeros_like(u)], 1))[:, 0]
    ok = (xs % 200 > f) & (xs % 200 < 200 - f)          # away from the ramp's wrap-around
    err = red[:, ok].astype(float) - (xs[ok] % 200 + 20)
    assert abs(err.mean()) < 0.1 and np.abs(err).max() <= 2
    # the wrong grid (reduced pixel u at source f*u) is off by (f-1)/2 grey levels
    assert abs((red[:, ok].astype(float) - ((f * u[ok]) % 200 + 20)).mean() - (f - 1) / 2) < 0.1


# ------------------------------------------------------------------------------------ geometric exactness


def _dot_sample():
    kp = np.array([[220.0, 170.0], [330.5, 175.25], [410.0, 260.0], [300.0, 330.75], [215.3, 290.0], [320.0, 250.0]])
    mask = np.zeros((480, 640), np.uint8)
    cv2.circle(mask, (315, 250), 130, 1, -1)
    return kp, mask, _blob_image(kp)


@pytest.mark.parametrize("decode", ["array", "jpeg_full", "jpeg_reduced"])
def test_keypoints_follow_image_content(decode):
    """Blobs drawn at the keypoints end up at the transformed keypoints after crop, scale and rotation."""
    kp, mask, img = _dot_sample()
    f = 1
    if decode != "array":
        buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
        f = 4 if decode == "jpeg_reduced" else 1
        img = cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_4 if f == 4 else cv2.IMREAD_COLOR)
    cfg = AugmentConfig(**GEOM_ONLY, min_visible=0.9)
    checked = 0
    for seed in range(6):
        out, _, kp_out, M = augment(img, mask, kp, np.random.default_rng(seed), (120, 160), cfg, reduction=f)
        # against OpenCV's own affine transform of the points (not transform_points, which augment uses)
        np.testing.assert_allclose(kp_out, cv2.transform(kp.reshape(-1, 1, 2), M).reshape(-1, 2), atol=1e-9)
        assert abs(np.linalg.det(M[:, :2])) != pytest.approx(1 / 16)  # an actual scale/rotation was drawn
        for (x, y) in kp_out:
            if 6 <= x <= 160 - 7 and 6 <= y <= 120 - 7:
                assert np.linalg.norm(_centroid(out[..., 0], x, y) - (x, y)) < 0.2
                checked += 1
    assert checked >= 20


def test_mask_and_image_stay_aligned():
    rng = np.random.default_rng(3)
    img = np.dstack([rng.integers(0, 256, (480, 640)), rng.integers(0, 90, (480, 640)),
                     rng.integers(0, 256, (480, 640))]).astype(np.uint8)
    mask = np.zeros((480, 640), np.uint8)
    cv2.fillConvexPoly(mask, np.array([[250, 150], [420, 190], [390, 330], [270, 300]]), 1)
    cv2.ellipse(mask, (260, 260), (60, 35), 25, 0, 360, 1, -1)
    img[mask > 0] = (20, 255, 20)
    cfg = AugmentConfig(**GEOM_ONLY)
    k3 = np.ones((3, 3), np.uint8)
    for seed in range(5):
        out, m, _, _ = augment(img, mask, np.zeros((1, 2)), np.random.default_rng(seed), (120, 160), cfg)
        assert m.sum() > 100
        inside = cv2.erode(m, k3).astype(bool)
        outside = ~cv2.dilate(m, k3).astype(bool)
        g = out[..., 1].astype(int)
        assert (g[inside] > 200).all() and (out[..., 0][inside] < 60).all()
        assert (g[outside] < 130).all()


def test_crop_keeps_min_visible_fraction_of_the_mask():
    mask = np.zeros((480, 640), np.uint8)
    cv2.circle(mask, (500, 120), 70, 1, -1)
    n_src = int(mask.sum())
    cfg = AugmentConfig(**GEOM_ONLY, min_visible=0.8)
    centres = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        M = sample_affine(mask, (120, 160), rng, cfg)
        _, m, _, M2 = augment(np.zeros((480, 640, 3), np.uint8), mask, np.zeros((1, 2)),
                              np.random.default_rng(seed), (120, 160), cfg)
        np.testing.assert_allclose(M[:2], M2)  # augment draws the geometry first, from the same stream
        expected_area = n_src * abs(np.linalg.det(M[:2, :2]))
        assert m.sum() >= 0.8 * expected_area * 0.95
        centres.append(transform_points(M, [[500.0, 120.0]])[0])
    centres = np.array(centres)
    # the crop moves the object around (not always the same place)
    assert centres[:, 0].std() > 10 and centres[:, 1].std() > 8


def test_empty_mask_is_resized_only():
    img = np.random.default_rng(0).integers(0, 256, (480, 640, 3)).astype(np.uint8)
    _, m, kp, M = augment(img, np.zeros((480, 640), np.uint8), np.array([[100.0, 100.0]]),
                          np.random.default_rng(0), (120, 160), AugmentConfig(**GEOM_ONLY))
    np.testing.assert_allclose(M, resize_affine((480, 640), (120, 160))[:2])
    assert m.sum() == 0
    np.testing.assert_allclose(kp, [[24.625, 24.625]])


def test_same_rng_same_sample_and_off_means_resize():
    kp, mask, img = _dot_sample()
    cfg = AugmentConfig()
    a = augment(img, mask, kp, np.random.default_rng(7), (120, 160), cfg)
    b = augment(img, mask, kp, np.random.default_rng(7), (120, 160), cfg)
    c = augment(img, mask, kp, np.random.default_rng(8), (120, 160), cfg)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[3], c[3])
    off = augment(img, mask, kp, np.random.default_rng(7), (120, 160), AugmentConfig(enable=False))
    np.testing.assert_allclose(off[3], resize_affine((480, 640), (120, 160))[:2])
    np.testing.assert_array_equal(off[0], cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA))


def test_image_size_must_match_reduction():
    with pytest.raises(ValueError, match="expected 160x120"):
        augment(np.zeros((240, 320, 3), np.uint8), np.zeros((480, 640), np.uint8), np.zeros((1, 2)),
                np.random.default_rng(0), (120, 160), None, reduction=4)


def test_warp_image_prefilter_matches_reduced_grid():
    """Shrinking a full-size image by 4 gives the same result as area-reducing it first (same grid)."""
    img = np.random.default_rng(1).integers(0, 256, (480, 640, 3)).astype(np.uint8)
    M = resize_affine((480, 640), (120, 160))
    small = cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(warp_image(img, M, (120, 160)), warp_image(small, M, (120, 160), reduction=4))


# ------------------------------------------------------------------------------------------ photometric


def test_color_jitter_brightness_only_scales():
    img = np.random.default_rng(0).integers(20, 160, (30, 40, 3)).astype(np.uint8)
    cfg = AugmentConfig(brightness=0.5, contrast=0.0, saturation=0.0, hue=0.0)
    out = color_jitter(img, np.random.default_rng(2), cfg).astype(float)
    ratio = out.sum() / img.astype(float).sum()
    assert 0.5 <= ratio <= 1.5 and abs(ratio - 1) > 1e-3
    np.testing.assert_allclose(out, np.clip(img * ratio, 0, 255), atol=1.01)


def test_color_jitter_contrast_keeps_mean_gray_and_saturation_zero_is_gray():
    img = np.random.default_rng(0).integers(60, 200, (30, 40, 3)).astype(np.uint8)
    gray = img.astype(float) @ [0.299, 0.587, 0.114]
    out = color_jitter(img, np.random.default_rng(4), AugmentConfig(brightness=0, contrast=0.3, saturation=0,
                                                                     hue=0)).astype(float)
    assert abs((out @ [0.299, 0.587, 0.114]).mean() - gray.mean()) < 0.6
    assert abs(out.std() - img.std()) > 0.5
    out = color_jitter(img, np.random.default_rng(4), AugmentConfig(brightness=0, contrast=0, saturation=1.0,
                                                                     hue=0))
    # one factor s for all pixels: out - gray = s * (img - gray)
    a, b = (img - gray[..., None]).ravel(), (out - gray[..., None]).ravel()
    s = (a @ b) / (a @ a)
    assert 0.0 <= s <= 2.0 and abs(s - 1) > 1e-3
    np.testing.assert_allclose(out, np.clip(gray[..., None] + (img - gray[..., None]) * s, 0, 255), atol=1.01)


def test_color_jitter_hue_rotates_hue_only():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (20, 30, 3)).astype(np.uint8)
    out = color_jitter(img, np.random.default_rng(5), AugmentConfig(brightness=0, contrast=0, saturation=0,
                                                                     hue=0.3))
    hsv_in = cv2.cvtColor(img.astype(np.float32) / 255, cv2.COLOR_RGB2HSV)
    hsv_out = cv2.cvtColor(out.astype(np.float32) / 255, cv2.COLOR_RGB2HSV)
    np.testing.assert_allclose(hsv_out[..., 2], hsv_in[..., 2], atol=1.01 / 255)   # value kept
    sat = hsv_in[..., 1] > 0.3
    d = np.mod(hsv_out[..., 0] - hsv_in[..., 0] + 180, 360) - 180
    assert np.ptp(d[sat]) < 6 and abs(np.median(d[sat])) > 1


def test_config_validation_names_the_key():
    with pytest.raises(ValueError, match="augment.scale"):
        AugmentConfig(scale=[1.2, 0.8])
    with pytest.raises(ValueError, match="augment.min_visible"):
        AugmentConfig(min_visible=1.5)
    with pytest.raises(ValueError, match="augment.hue"):
        AugmentConfig(hue=0.7)
    with pytest.raises(ValueError, match="augment.blur_sigma"):
        AugmentConfig(blur_sigma=[0.0, 1.0])
