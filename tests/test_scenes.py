"""The edge blend of a rendered object over its background, against a direct per-pixel formula."""
import cv2
import numpy as np

from datagen.geometry import mask_bbox
from datagen.render.scenes import blend_over


def reference_blend(fg, mask, bg, sigma):
    """alpha = min(1, 2 * blur(mask)) inside the mask, 0 outside, over the whole image."""
    a = np.minimum(2.0 * cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma), 1.0) * mask
    a = a[..., None].astype(np.float32)
    return np.clip(a * fg.astype(np.float32) + (1 - a) * bg.astype(np.float32) + 0.5, 0, 255).astype(np.uint8)


def test_blend_matches_reference_and_keeps_renderer_black_out():
    rng = np.random.default_rng(0)
    H, W = 120, 160
    for _ in range(30):
        fg = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        bg = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        mask = np.zeros((H, W), bool)
        cx, cy = rng.integers(-20, W + 20), rng.integers(-20, H + 20)   # may leave the image
        cv2.circle(mask.view(np.uint8), (int(cx), int(cy)), int(rng.integers(3, 60)), 1, -1)
        mask[rng.integers(0, H, 5), rng.integers(0, W, 5)] = True         # and a few lone pixels
        sigma = float(rng.uniform(0.5, 2.5))
        ref = reference_blend(fg, mask, bg, sigma)
        out = blend_over(fg, mask, bg, sigma)
        assert np.array_equal(blend_over(fg, mask, bg.copy(), sigma, in_place=True), out)
        # the blend is computed in a crop around the mask: blur support that the crop cuts changes alpha
        # by at most a rounding step
        assert np.abs(out.astype(int) - ref).max() <= 1
        assert np.array_equal(out[~mask], bg[~mask])                      # nothing of the renderer leaks
        inner = cv2.erode(mask.view(np.uint8), np.ones((9, 9), np.uint8), borderValue=1).astype(bool)
        assert np.array_equal(out[inner], fg[inner])                      # interior is the object
    empty = np.zeros((H, W), bool)
    assert np.array_equal(blend_over(fg, empty, bg, 1.0), bg)
    assert np.array_equal(blend_over(fg, mask, bg, 0.0)[mask], fg[mask])


def test_mask_bbox():
    m = np.zeros((30, 40), bool)
    assert mask_bbox(m) == [-1, -1, -1, -1]
    m[3, 5] = m[10, 2] = m[7, 39] = True
    assert mask_bbox(m) == [2, 3, 38, 8]
