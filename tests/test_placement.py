"""datagen.fusion.placement: where a cut-out goes. The camera rotation R that brings the model origin's ray onto the
chosen pixel (turned in-plane about that ray), the exact homography H = K_out R K_src^-1 of the crop, the new
pose (R @ R_m2c, R @ t_m2c), the warped mask, its truncation, and the far-to-near paste order with the visible
fractions it leaves (docs/design.md, "Splits": fusion is exact, cut-outs are never scaled).

The source is a box seen by one camera, its silhouette filled from the projected corners (the exact
silhouette of a convex body); the output camera is another one."""
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.fusion.placement import Placement, paste_order, place_cutout, visible_fractions, warp_rgb
from datagen.fusion.source import Cutout, SourceInstance

K_SRC = np.array([[300.0, 0.0, 80.3], [0.0, 305.0, 60.7], [0.0, 0.0, 1.0]])
SRC_W, SRC_H = 160, 120
K_OUT = np.array([[320.0, 0.0, 95.2], [0.0, 318.0, 70.1], [0.0, 0.0, 1.0]])
W, H = 192, 144
HALF = np.array([25.0, 15.0, 10.0])
CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * HALF
SHIFT = 4


def _project(pts, R, t, K):
    uv, _ = cv2.projectPoints(np.asarray(pts, np.float64).reshape(-1, 1, 3), cv2.Rodrigues(R)[0],
                              np.asarray(t, np.float64).reshape(3, 1), K, None)
    return uv.reshape(-1, 2)


def _silhouette(R, t, K, w, h, offset=(0, 0)) -> np.ndarray:
    """The box's silhouette (h, w) bool; ``offset`` (px) is added to the projections (a padded canvas)."""
    uv = _project(CORNERS, R, t, K) + offset
    hull = cv2.convexHull(np.round(uv * (1 << SHIFT)).astype(np.int32))
    m = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(m, hull, 255, lineType=cv2.LINE_8, shift=SHIFT)
    return m > 0


def _source(seed=0):
    """(SourceInstance, Cutout, full source rgb, full source mask) of the box at (70.4, 55.2) px, 400 mm."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = np.linalg.inv(K_SRC) @ np.array([70.4, 55.2, 1.0]) * 400.0
    mask = _silhouette(R, t, K_SRC, SRC_W, SRC_H)
    rgb = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (SRC_W, SRC_H),
                     interpolation=cv2.INTER_CUBIC)
    ys, xs = np.nonzero(mask)
    box = (int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max()))
    x0, y0 = box[0] - 2, box[1] - 2
    x1, y1 = box[2] + 3, box[3] + 3
    cut = Cutout(rgb=rgb[y0:y1, x0:x1].copy(), mask=np.where(mask[y0:y1, x0:x1], 255, 0).astype(np.uint8),
                 x0=x0, y0=y0, box=box)
    src = SourceInstance(obj_id=1, rgb=Path("unused.jpg"), mask_visib=Path("unused.png"), R_m2c=R, t_m2c=t,
                         K=K_SRC, visib_fract=1.0, scene_id=0, im_id=0, inst=0)
    return src, cut, rgb, mask


def _full(p: Placement, w=W, h=H) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[p.y0:p.y0 + p.mask.shape[0], p.x0:p.x0 + p.mask.shape[1]] = p.mask
    return m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_move_is_exact_pose_homography_and_target_pixel(seed):
    src, cut, _, _ = _source(seed)
    rng = np.random.default_rng(10 + seed)
    pts = rng.uniform(-HALF, HALF, (40, 3))
    for uv_to, angle in [((96.0, 72.0), 0.0), ((40.5, 100.25), 0.7), ((150.0, 30.0), -2.5)]:
        p = place_cutout(src, cut, K_OUT, W, H, uv_to, angle)
        assert p is not None and p.src is src and p.annotated
        assert np.allclose(p.R @ p.R.T, np.eye(3), atol=1e-12) and np.linalg.det(p.R) == pytest.approx(1.0)
        assert np.allclose(p.R_m2c, p.R @ src.R_m2c, atol=1e-12) and np.allclose(p.t_m2c, p.R @ src.t_m2c)
        assert np.linalg.norm(p.t_m2c) == pytest.approx(np.linalg.norm(src.t_m2c))     # never scaled
        assert p.z == pytest.approx(p.t_m2c[2])
        assert np.allclose(_project([[0, 0, 0]], p.R_m2c, p.t_m2c, K_OUT), uv_to, atol=1e-7)
        assert np.allclose(p.H, K_OUT @ p.R @ np.linalg.inv(K_SRC), atol=1e-12)
        # every model point's source pixel goes by H to its pixel at the new pose in the output camera
        q = np.c_[_project(pts, src.R_m2c, src.t_m2c, K_SRC), np.ones(len(pts))] @ p.H.T
        assert np.allclose(q[:, :2] / q[:, 2:], _project(pts, p.R_m2c, p.t_m2c, K_OUT), atol=1e-7)


def test_the_in_plane_angle_turns_the_image_clockwise_about_the_target_pixel():
    src, cut, _, _ = _source(0)
    pp = K_OUT[:2, 2]                            # at the principal point: a rotation about the optical axis
    pts = np.array([[20.0, 0.0, 0.0], [0.0, 12.0, 5.0], [-15.0, -9.0, 8.0]])
    a = place_cutout(src, cut, K_OUT, W, H, pp, 0.0)
    b = place_cutout(src, cut, K_OUT, W, H, pp, 0.4)
    f = K_OUT[[0, 1], [0, 1]]                    # in normalised image coordinates (fx != fy here)
    da = (_project(pts, a.R_m2c, a.t_m2c, K_OUT) - pp) / f
    db = (_project(pts, b.R_m2c, b.t_m2c, K_OUT) - pp) / f
    turn = np.arctan2(db[:, 1], db[:, 0]) - np.arctan2(da[:, 1], da[:, 0])
    assert np.allclose(np.angle(np.exp(1j * turn)), 0.4, atol=1e-9)          # x towards y (down): clockwise
    assert np.allclose(np.linalg.norm(db, axis=1), np.linalg.norm(da, axis=1))
    assert np.allclose(b.R @ a.R.T @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0])        # about the optical axis


def test_the_identity_move_gives_back_the_source_mask_and_crop():
    src, cut, rgb, mask = _source(1)
    uv0 = (K_SRC @ src.t_m2c)[:2] / src.t_m2c[2]
    p = place_cutout(src, cut, K_SRC, SRC_W, SRC_H, uv0, 0.0)
    assert np.allclose(p.R, np.eye(3), atol=1e-12)
    assert np.array_equal(_full(p, SRC_W, SRC_H), mask) and p.truncation == 0.0
    assert p.n_in == p.n_total == int(mask.sum())
    h, w = cut.mask.shape
    assert np.array_equal(warp_rgb(p, cut, cut.x0, cut.y0, w, h), cut.rgb)
    inner = warp_rgb(p, cut, cut.x0 + 2, cut.y0 + 3, 5, 4)                      # any rect, same pixels
    assert np.array_equal(inner, rgb[cut.y0 + 3:cut.y0 + 7, cut.x0 + 2:cut.x0 + 7])


def test_the_warped_mask_is_the_silhouette_at_the_new_pose():
    src, cut, rgb, _ = _source(2)
    for uv_to, angle in [((96.0, 72.0), 0.3), ((60.0, 40.0), -1.2), ((130.7, 95.1), 2.0)]:
        p = place_cutout(src, cut, K_OUT, W, H, uv_to, angle)
        ref = _silhouette(p.R_m2c, p.t_m2c, K_OUT, W, H)
        got = _full(p)
        ring = cv2.dilate(ref.astype(np.uint8), np.ones((3, 3))) & ~cv2.erode(ref.astype(np.uint8), np.ones((3, 3)))
        assert not np.any((got ^ ref) & ~ring.astype(bool))                       # differences only at the edge
        assert np.count_nonzero(got & ref) / np.count_nonzero(got | ref) > 0.9
        assert p.truncation == 0.0 and p.n_in == p.n_total == np.count_nonzero(got)
        # the warped crop is the source image moved by H (linear interpolation; compared inside the mask)
        ref_rgb = cv2.warpPerspective(rgb, p.H, (W, H), flags=cv2.INTER_LINEAR)
        h, w = p.mask.shape
        warped = warp_rgb(p, cut, p.x0, p.y0, w, h)
        inside = cv2.erode(p.mask.astype(np.uint8), np.ones((3, 3))).astype(bool)
        diff = np.abs(warped.astype(int) - ref_rgb[p.y0:p.y0 + h, p.x0:p.x0 + w])[inside]
        assert diff.max() <= 1


def test_truncation_at_the_image_corner():
    src, cut, _, _ = _source(0)
    p = place_cutout(src, cut, K_OUT, W, H, (2.0, 3.0), 0.5)
    assert p.x0 == 0 and p.y0 == 0 and p.n_in == int(p.mask.sum()) < p.n_total
    assert p.truncation == pytest.approx(1.0 - p.n_in / p.n_total)
    pad = 100
    ref = _silhouette(p.R_m2c, p.t_m2c, K_OUT, W + 2 * pad, H + 2 * pad, offset=(pad, pad))
    inside = ref[pad:pad + H, pad:pad + W]
    assert abs(p.n_total - ref.sum()) <= 0.05 * ref.sum()
    assert abs(p.truncation - (1.0 - inside.sum() / ref.sum())) < 0.02
    assert 0.4 < p.truncation < 0.95                                  # most of it is off the image
    # at the opposite corner the clipped mask ends at the image's last row and column
    q = place_cutout(src, cut, K_OUT, W, H, (W - 2.0, H - 3.0), 0.5)
    assert q.x0 + q.mask.shape[1] == W and q.y0 + q.mask.shape[0] == H and q.mask[-1, -1]
    ref = _silhouette(q.R_m2c, q.t_m2c, K_OUT, W + 2 * pad, H + 2 * pad, offset=(pad, pad))
    assert abs(q.truncation - (1.0 - ref[pad:pad + H, pad:pad + W].sum() / ref.sum())) < 0.02
    assert np.count_nonzero(_full(q) ^ ref[pad:pad + H, pad:pad + W]) < 0.1 * q.n_in


def test_no_placement_when_nothing_lands_in_the_image_or_the_crop_goes_behind():
    src, cut, _, _ = _source(0)
    assert place_cutout(src, cut, K_OUT, W, H, (-400.0, -300.0), 0.0) is None
    assert place_cutout(src, cut, K_OUT, W, H, (W + 300.0, 50.0), 1.0) is None
    assert place_cutout(src, cut, K_OUT, W, H, (1e9, 70.0), 0.0) is None      # a quarter turn: behind the camera


def test_paste_order_is_far_to_near_with_ties_by_index():
    zs = [500.0, 900.0, 500.0, 700.0, 900.0]
    assert paste_order([SimpleNamespace(z=z) for z in zs]) == [1, 4, 3, 0, 2]
    assert paste_order([]) == []


def _placed(x0, y0, mask, z, annotated=True, n_total=None) -> Placement:
    mask = np.asarray(mask, bool)
    n_total = int(mask.sum()) if n_total is None else n_total
    return Placement(src=None, annotated=annotated, R=np.eye(3), H=np.eye(3), R_m2c=np.eye(3),
                     t_m2c=np.array([0.0, 0.0, z]), x0=x0, y0=y0, mask=mask, n_total=n_total,
                     truncation=1.0 - mask.sum() / n_total)


def test_visible_fractions_are_what_the_nearer_masks_leave():
    """Of the pixels in the image (a truncated instance's part outside does not count)."""
    square = np.ones((10, 10), bool)
    dot = np.zeros((5, 5), bool)
    dot[0, 0] = True
    ps = [_placed(0, 0, square, 900.0),                         # far: hidden by B (25 px) and by D's one pixel
          _placed(5, 5, square, 500.0, n_total=150),            # hidden by C (16 px), not by A; truncated
          _placed(10, 10, np.ones((4, 4)), 300.0, annotated=False),   # a distractor: occludes, is not listed
          _placed(0, 0, dot, 100.0),                            # nearest; its ROI covers A but its mask one pixel
          _placed(50, 50, square, 50.0)]                        # far from the others
    assert visible_fractions(ps) == {0: 0.74, 1: 0.84, 3: 1.0, 4: 1.0}
    assert visible_fractions(list(reversed(ps))) == {4: 0.74, 3: 0.84, 1: 1.0, 0: 1.0}   # by depth, not order
