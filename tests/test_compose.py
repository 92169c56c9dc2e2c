"""Cut-and-paste fusion (datagen.fusion.compose): exact poses and masks, exact occlusion, the cut-out sources,
blending, determinism, and bad input.

Most tests fuse from a synthetic BOP split written here (disc-shaped cut-outs at known poses, no GL): the
geometry, the mask arithmetic and the bookkeeping do not need the renderer. The ``gl`` tests fuse from
rendered sources (the dataset's own train_render split made by ``generate``, and a rendered split written
"as if real") and compare every fused mask with a fresh render at the recorded pose.
"""
import dataclasses
import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
import trimesh

from datagen.bop import format as bop
from datagen.bop import writer
from datagen.config.pipeline import LINEMOD_K, ConfigError, FuseConfig, PipelineConfig, from_dict
from datagen.config.validation import BLEND_MODES, check_fuse_config
from datagen.frame import Frame, Instance
from datagen.fusion.blend import POISSON_MARGIN, poisson_blend
from datagen.fusion.compose import fuse, fused_frame
from datagen.fusion.placement import place_cutout
from datagen.fusion.source import ComposeError, SourcePool, get_pool
from datagen.geometry import bbox_obj, project_points
from datagen.render import context
from datagen.run.generate import generate
from datagen.run.shards import image_rng
from datagen.scene.backgrounds import ProceduralBackgrounds
from datagen.scene.poses import random_rotation_within

ROOT = Path(__file__).resolve().parents[1]
DEMO = sorted((ROOT / "assets" / "objects").glob("demo_0*.obj"))[:3]
K_LM = np.asarray(LINEMOD_K, np.float64)
K_REAL = np.array([[600.0, 0.0, 318.0], [0.0, 602.0, 236.5], [0.0, 0.0, 1.0]])   # a "real" camera != K_LM


def _trimesh_objects(folder: Path) -> list:
    """Three asymmetric vertex-coloured meshes (mm) as PLY, for when the demo objects are absent."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in (1, 2, 3):
        a = trimesh.creation.box((130 + 15 * i, 80, 50))
        b = trimesh.creation.box((50, 40, 60))
        b.apply_translation((45, 30 + 5 * i, 40))
        c = trimesh.creation.cylinder(radius=18, height=70)
        c.apply_translation((-40, -15, 45))
        m = trimesh.util.concatenate([a, b, c]).subdivide().subdivide()
        col = (np.abs(np.sin(m.vertices / (15 + 3 * i))) * 255).astype(np.uint8)
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.c_[col, np.full(len(col), 255, np.uint8)])
        p = folder / f"obj{i}.ply"
        m.export(p)
        out.append({"id": i, "mesh": str(p), "units": "mm"})
    return out


def _objects(folder: Path) -> list:
    if len(DEMO) == 3:
        return [{"id": i + 1, "mesh": str(p), "units": "mm"} for i, p in enumerate(DEMO)]
    return _trimesh_objects(folder)


def _config(objects: list, output: Path, **fuse) -> PipelineConfig:
    d = {"objects": objects, "output": str(output), "camera": {"width": 640, "height": 480, "K": LINEMOD_K},
         "poses": {"distance_mm": [450.0, 800.0]}, "train_render": {"count": 20},
         "train_fuse": {"count": 10, **fuse}, "test": {"count": 0}, "val": {"count": 0},
         "generate": {"workers": 1, "scene_size": 20, "shard_size": 10}}
    return from_dict(PipelineConfig, d)


def _with(ctx, **fuse):
    """A copy of ``ctx`` (same meshes, fresh cache) whose train_fuse settings are changed by ``fuse``."""
    cfg = dataclasses.replace(ctx.cfg, train_fuse=dataclasses.replace(ctx.cfg.train_fuse, **fuse))
    return dataclasses.replace(ctx, cfg=cfg, cache={})


# ------------------------------------------------------------------------------------- synthetic split


def _disc(u, v, r, shape=(480, 640)):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    return (xx - u) ** 2 + (yy - v) ** 2 <= r * r


def _write_split(split_dir: Path, images: list, K: np.ndarray = K_REAL, seed: int = 0, info: bool = True):
    """A BOP split of one scene: ``images`` is a list of lists of (obj_id, R, t, radius_px, visib); each
    instance is a disc of that radius around its origin's projection; a visib below 1 hides the disc's left
    part in mask_visib."""
    scene = split_dir / "000000"
    writer.make_scene_dirs(scene)
    rng = np.random.default_rng(seed)
    entries = {}
    for im_id, insts in enumerate(images):
        rgb = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (640, 480),
                         interpolation=cv2.INTER_CUBIC)
        rgb = np.clip(rgb + rng.normal(0, 12, rgb.shape), 0, 255).astype(np.uint8)
        objs = []
        for oid, R, t, r, visib in insts:
            u, v = (K @ t)[:2] / t[2]
            full = _disc(u, v, r)
            vis = full & (np.arange(640)[None, :] >= u - r + 2 * r * (1 - visib))
            objs.append(Instance(obj_id=oid, R_m2c=R, t_m2c=t, mask=full, mask_visib=vis,
                                        kpts_2d=np.zeros((9, 2)),
                                        bbox_obj=[int(u - r), int(v - r), int(2 * r + 1), int(2 * r + 1)]))
        entries[im_id] = writer.write_frame(scene, im_id, Frame(rgb=rgb, K=K, instances=objs))
    writer.write_scene_json(scene, entries)
    if not info:
        (scene / "scene_gt_info.json").unlink()
    return split_dir


def _pose(rng, u, v, z, K=K_REAL):
    """A random rotation and the translation putting the model origin at pixel (u, v), depth z mm."""
    t = np.linalg.inv(K) @ np.array([u, v, 1.0]) * z
    return random_rotation_within(rng, np.pi), t


def _standard_images(seed=1):
    """8 images: two whole instances of each object 1..3 (one also with an occluded one), a truncated
    object-2 instance, a half-hidden object-1 instance and a whole distractor (object 9)."""
    rng = np.random.default_rng(seed)
    ims = []
    for k in range(2):
        for oid in (1, 2, 3):
            ims.append([(oid, *_pose(rng, 320 + 30 * k, 240 - 20 * k, 900.0), 50 + 5 * oid, 1.0)])
    ims.append([(2, *_pose(rng, 25, 240, 900.0), 55, 1.0), (1, *_pose(rng, 400, 200, 900.0), 50, 0.6)])
    ims.append([(9, *_pose(rng, 330, 250, 900.0), 45, 1.0)])
    return ims


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """(ctx, real split dir): a context over the three objects whose fusion source is a synthetic split."""
    tmp = tmp_path_factory.mktemp("compose")
    split = _write_split(tmp / "real" / "train", _standard_images())
    cfg = _config(_objects(tmp / "meshes"), tmp / "out", source=str(split))
    return context.build_context(cfg), split


# --------------------------------------------------------------------------------------------- config


def test_unknown_blending_mode_lists_the_valid_ones():
    with pytest.raises(ConfigError) as e:
        check_fuse_config(FuseConfig(blending=["gaussian", "alpha"]))
    msg = str(e.value)
    assert "alpha" in msg and "train_fuse.blending" in msg and all(m in msg for m in BLEND_MODES)
    assert "\n" not in msg


@pytest.mark.parametrize("field,value,key", [
    ("blending", [], "blending"), ("on_low_visibility", "skip", "on_low_visibility"),
    ("instances_per_image", [3, 1], "instances_per_image"), ("instances_per_image", [0, 2], "instances_per_image"),
    ("max_truncation", 1.5, "max_truncation"), ("distractors", -1, "distractors"),
    ("min_visible_fraction", -0.1, "min_visible_fraction"), ("source_objects", ["a"], "source_objects")])
def test_bad_fuse_settings_name_the_key(field, value, key):
    with pytest.raises(ConfigError, match=key):
        check_fuse_config(FuseConfig(**{field: value}))


# ----------------------------------------------------------------------------------------------- pool


def test_pool_keeps_whole_untruncated_instances_only(base, tmp_path):
    ctx, split = base
    pool = get_pool(ctx)
    ims = _standard_images()
    # objects 1..3: the two whole ones each; not the truncated object 2 (image 6), not the 0.6-visible one
    assert {o: [(s.im_id, s.inst) for s in v] for o, v in pool.sources.items()} == {
        1: [(0, 0), (3, 0)], 2: [(1, 0), (4, 0)], 3: [(2, 0), (5, 0)]}
    assert [(s.obj_id, s.im_id) for s in pool.distractors] == [(9, 7)]
    s = pool.sources[2][1]
    assert np.allclose(s.R_m2c, ims[4][0][1]) and np.allclose(s.t_m2c, ims[4][0][2]) and np.allclose(s.K, K_REAL)
    # without scene_gt_info.json the visible fraction comes from the mask pixel counts: same pool
    split2 = _write_split(tmp_path / "noinfo" / "train", ims, info=False)
    pool2 = SourcePool(split2, [1, 2, 3], 0.98, hulls=ctx.hull)
    assert [[(s.im_id, s.inst) for s in v] for v in pool2.sources.values()] == \
        [[(s.im_id, s.inst) for s in v] for v in pool.sources.values()]
    assert pool2.distractors[0].visib_fract == 1.0
    # source_objects restricts the annotated objects; the others are neither annotated nor distractors
    p3 = get_pool(_with(ctx, source_objects=[2]))
    assert p3.objects == [2] and [s.obj_id for s in p3.distractors] == [9]
    with pytest.raises(ComposeError, match=r"source_objects.*\[7\] are not in the pipeline"):
        get_pool(_with(ctx, source_objects=[2, 7]))


def test_missing_source_split_is_named(base, tmp_path):
    ctx, _ = base
    missing = tmp_path / "nowhere" / "train"
    with pytest.raises(ComposeError, match="source split not found") as e:
        fused_frame(_with(ctx, source=str(missing)), image_rng(0, 0, "train_fuse", 0))
    assert str(missing) in str(e.value)


def test_no_instance_above_threshold(base, tmp_path):
    ctx, _ = base
    rng = np.random.default_rng(3)
    split = _write_split(tmp_path / "occl" / "train",
                         [[(o, *_pose(rng, 320, 240, 900.0), 50, 0.7)] for o in (1, 2, 3)])  # visib 0.75
    with pytest.raises(ComposeError) as e:
        get_pool(_with(ctx, source=str(split), source_min_visib_fract=0.95))
    msg = str(e.value)
    assert str(split) in msg and "0.95" in msg and "[1, 2, 3]" in msg
    assert len(get_pool(_with(ctx, source=str(split), source_min_visib_fract=0.7))) == 3


def test_distractors_need_foreign_objects(base, tmp_path):
    ctx, _ = base
    rng = np.random.default_rng(4)
    split = _write_split(tmp_path / "nodis" / "train",
                         [[(o, *_pose(rng, 320, 240, 900.0), 50, 1.0)] for o in (1, 2, 3)])
    with pytest.raises(ComposeError, match="distractors"):
        get_pool(_with(ctx, source=str(split), distractors=2))


def test_incomplete_rendered_split_is_refused(base, tmp_path):
    """The dataset's own train_render must be complete, or fused images would depend on timing."""
    ctx, _ = base
    rng = np.random.default_rng(5)
    _write_split(tmp_path / "ds" / "train_render", [[(o, *_pose(rng, 320, 240, 900.0), 50, 1.0)] for o in (1, 2, 3)])
    c = _with(ctx, source="train_render")
    c.cfg.output = str(tmp_path / "ds")
    with pytest.raises(ComposeError, match="incomplete.*1 has 1 of 20 images"):
        get_pool(c)
    with pytest.raises(ComposeError, match="elsewhere"):                # the root passed in wins
        get_pool(c, tmp_path / "elsewhere")


# ------------------------------------------------------------------------------------------- geometry


def test_homography_and_new_pose_are_exact(base):
    """H maps every source projection of a model point onto its projection with the new pose and K_out;
    the origin lands on the target pixel; nothing is scaled (|t| is kept)."""
    ctx, _ = base
    pool = get_pool(ctx)
    rng = np.random.default_rng(6)
    pts = rng.uniform(-80, 80, (50, 3))
    for src in [s for v in pool.sources.values() for s in v]:
        cut = pool.cutout(src)
        for _ in range(5):
            uv = rng.uniform([0, 0], [640, 480])
            p = place_cutout(src, cut, K_LM, 640, 480, uv, rng.uniform(-np.pi, np.pi))
            if p is None:
                continue
            assert np.allclose(p.R @ p.R.T, np.eye(3), atol=1e-12) and np.linalg.det(p.R) > 0
            assert np.allclose(p.R_m2c, p.R @ src.R_m2c) and np.isclose(np.linalg.norm(p.t_m2c),
                                                                      np.linalg.norm(src.t_m2c))
            rvec, _ = cv2.Rodrigues(p.R_m2c)
            origin, _ = cv2.projectPoints(np.zeros((1, 3)), rvec, p.t_m2c, K_LM, None)
            assert np.allclose(origin.reshape(2), uv, atol=1e-6)
            ps = project_points(pts, src.R_m2c, src.t_m2c, src.K)
            q = np.c_[ps, np.ones(len(ps))] @ p.H.T
            pn, _ = cv2.projectPoints(pts, rvec, p.t_m2c, K_LM, None)
            assert np.allclose(q[:, :2] / q[:, 2:], pn.reshape(-1, 2), atol=1e-6)


def test_identity_move_reproduces_the_mask_and_corner_move_truncates(base):
    ctx, _ = base
    pool = get_pool(ctx)
    src = pool.sources[1][0]
    cut = pool.cutout(src)
    m_src = cv2.imread(str(src.mask_visib), cv2.IMREAD_GRAYSCALE) > 127
    uv0 = (src.K @ src.t_m2c)[:2] / src.t_m2c[2]
    p = place_cutout(src, cut, src.K, 640, 480, uv0, 0.0)
    full = np.zeros((480, 640), bool)
    full[p.y0:p.y0 + p.mask.shape[0], p.x0:p.x0 + p.mask.shape[1]] = p.mask
    assert np.array_equal(full, m_src) and p.truncation == 0.0
    # the disc's centre on the image corner: about three quarters of it fall outside
    p = place_cutout(src, cut, src.K, 640, 480, (0.0, 0.0), 0.3)
    assert p.x0 == 0 and p.y0 == 0 and abs(p.truncation - 0.75) < 0.03
    assert p.n_in == int(p.mask.sum()) < p.n_total


# ------------------------------------------------------------------------------------------- blending


def _poisson_reference(src, dst, mask):
    """Direct sparse solve of the discrete equations of poisson_blend, pixel by pixel."""
    h, w = mask.shape
    idx = -np.ones((h, w), int)
    inner = [(i, j) for i in range(1, h - 1) for j in range(1, w - 1)]
    for n, (i, j) in enumerate(inner):
        idx[i, j] = n
    A = scipy.sparse.lil_matrix((len(inner), len(inner)))
    b = np.zeros((len(inner), 3))
    s, d = src.astype(float), dst.astype(float)
    for n, (i, j) in enumerate(inner):
        A[n, n] = 4
        for qi, qj in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
            g = s if (mask[i, j] or mask[qi, qj]) else d
            b[n] += g[i, j] - g[qi, qj]
            if idx[qi, qj] >= 0:
                A[n, idx[qi, qj]] = -1
            else:
                b[n] += d[qi, qj]
    x = scipy.sparse.linalg.spsolve(A.tocsc(), b)
    out = d.copy()
    for n, (i, j) in enumerate(inner):
        out[i, j] = x[n]
    return out


def test_poisson_blend_matches_a_direct_solve():
    rng = np.random.default_rng(7)
    h, w = 17, 22
    src = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    dst = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    mask = _disc(10, 8, 6, (h, w))
    mask[3, 15:19] = True
    f = poisson_blend(src, dst, mask)
    assert f.dtype == np.float32 and f.shape == (h, w, 3)
    assert np.abs(f - _poisson_reference(src, dst, mask)).max() < 1e-2
    # a source that differs from the destination by a constant comes out as the destination
    assert np.allclose(poisson_blend(dst.astype(np.float32) + 37.0, dst, mask), dst, atol=1e-3)


def _union_after(placements, k, shape=(480, 640)):
    occ = np.zeros(shape, bool)
    for q in placements[k + 1:]:
        occ[q.y0:q.y0 + q.mask.shape[0], q.x0:q.x0 + q.mask.shape[1]] |= q.mask
    return occ


def _full(p, shape=(480, 640)):
    m = np.zeros(shape, bool)
    m[p.y0:p.y0 + p.mask.shape[0], p.x0:p.x0 + p.mask.shape[1]] = p.mask
    return m


@pytest.mark.parametrize("mode", BLEND_MODES)
def test_each_blending_mode_changes_only_the_pasted_pixels(base, mode):
    """Pixels outside every full mask keep the background (motion: within its kernel of the masks); with
    photometrics off and no blending, the pasted pixels are the source image warped by H."""
    ctx, _ = base
    plain = dict(brightness=0.0, contrast=0.0, hue_deg=0.0, noise_std=0.0)
    c = _with(ctx, blending=[mode], distractors=1, **plain)
    used = set()
    for i in range(6):
        fi = fuse(c, image_rng(0, 0, "train_fuse", i))
        bg = c.backgrounds.sample(image_rng(0, 0, "train_fuse", i))     # the background is the first draw
        union = np.zeros((480, 640), bool)
        for p in fi.placements:
            union |= _full(p)
        grown = cv2.dilate(union.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
        outside = ~grown if mode == "motion" else ~union
        assert np.array_equal(fi.frame.rgb[outside], bg[outside])
        used |= set(fi.modes)
        if mode == "none":
            for k, p in enumerate(fi.placements):
                img = cv2.cvtColor(cv2.imread(str(p.src.rgb)), cv2.COLOR_BGR2RGB)
                ref = cv2.warpPerspective(img, p.H, (640, 480), flags=cv2.INTER_LINEAR)
                top = _full(p) & ~_union_after(fi.placements, k)
                top = cv2.erode(top.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
                diff = np.abs(fi.frame.rgb.astype(int) - ref)[top]
                assert diff.max() <= 1 and diff.mean() < 0.05
        if mode == "poisson" and "poisson" in fi.modes:
            k = fi.modes.index("poisson")
            inside = _full(fi.placements[k]) & ~_union_after(fi.placements, k)
            hard = fuse(_with(ctx, blending=["none"], distractors=1, **plain), image_rng(0, 0, "train_fuse", i))
            assert np.abs(fi.frame.rgb[inside].astype(int) - hard.frame.rgb[inside]).mean() > 1.0
    assert mode in used
    assert used <= {mode, "gaussian"}


def test_poisson_falls_back_to_gaussian_at_the_border(base):
    ctx, _ = base
    c = _with(ctx, blending=["poisson"], max_truncation=0.5)
    seen = False
    for i in range(20):
        fi = fuse(c, image_rng(1, 0, "train_fuse", i))
        for p, m in zip(fi.placements, fi.modes):
            touches = p.x0 < POISSON_MARGIN or p.y0 < POISSON_MARGIN or \
                p.x0 + p.mask.shape[1] > 640 - POISSON_MARGIN or \
                p.y0 + p.mask.shape[0] > 480 - POISSON_MARGIN
            if p.truncation > 0:
                assert m == "gaussian"
                seen = True
            elif not touches:
                assert m == "poisson"
    assert seen


# ---------------------------------------------------------------------------------------------- frames


def _check_frame_against_placements(ctx, fi, fc):
    """Masks, occlusion, keypoints and order of one fused image, recomputed from its placements."""
    frame = fi.frame
    assert frame.depth is None and frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    zs = [p.z for p in fi.placements]
    assert zs == sorted(zs, reverse=True)                                    # pasted far to near
    ids = [inst.obj_id for inst in frame.instances]
    assert ids == sorted(set(ids))
    by_id = {p.src.obj_id: (k, p) for k, p in enumerate(fi.placements) if p.annotated}
    assert set(by_id) == set(ids)
    for inst in frame.instances:
        k, p = by_id[inst.obj_id]
        full = _full(p)
        assert np.array_equal(inst.mask, full)
        assert np.array_equal(inst.mask_visib, full & ~_union_after(fi.placements, k))    # exact occlusion
        assert inst.mask_visib.sum() >= fc.min_visible_fraction * inst.mask.sum()
        assert p.truncation <= fc.max_truncation
        rvec, _ = cv2.Rodrigues(inst.R_m2c)
        ref, _ = cv2.projectPoints(ctx.kpts_3d[inst.obj_id], rvec, inst.t_m2c, ctx.K, None)
        assert np.allclose(inst.kpts_2d, ref.reshape(-1, 2), atol=1e-6)
        assert inst.bbox_obj == bbox_obj(ctx.hull[inst.obj_id], inst.R_m2c, inst.t_m2c, ctx.K)


def test_fused_frames_masks_occlusion_and_keypoints(base):
    ctx, _ = base
    c = _with(ctx, distractors=2)
    fc = c.cfg.train_fuse
    n_occluded = n_distractor_occl = 0
    for i in range(25):
        fi = fuse(c, image_rng(0, 0, "train_fuse", i))
        _check_frame_against_placements(c, fi, fc)
        assert sum(not p.annotated for p in fi.placements) <= 2
        for k, p in enumerate(fi.placements):
            if p.annotated and _union_after(fi.placements, k)[_full(p)].any():
                n_occluded += 1
                if any(not q.annotated and (_full(q) & _full(p)).any() for q in fi.placements[k + 1:]):
                    n_distractor_occl += 1
    assert n_occluded >= 5 and n_distractor_occl >= 1


def test_redraw_keeps_more_instances_than_drop(base):
    ctx, _ = base
    counts = {}
    for policy in ("redraw", "drop"):
        c = _with(ctx, on_low_visibility=policy, min_visible_fraction=0.9, max_truncation=0.05)
        counts[policy] = 0
        for i in range(30):
            fi = fuse(c, image_rng(0, 0, "train_fuse", i))
            _check_frame_against_placements(c, fi, c.cfg.train_fuse)
            counts[policy] += len(fi.frame.instances)
    assert counts["redraw"] >= 88 and counts["drop"] < counts["redraw"]


def test_instances_per_image_range(base):
    ctx, _ = base
    c = _with(ctx, instances_per_image=[1, 2])
    sizes = set()
    for i in range(30):
        ids = [inst.obj_id for inst in fused_frame(c, image_rng(0, 0, "train_fuse", i)).instances]
        assert 1 <= len(ids) <= 2 and len(set(ids)) == len(ids)
        sizes.add(len(ids))
    assert sizes == {1, 2}


def _digest(frame) -> str:
    h = hashlib.sha1(frame.rgb.tobytes())
    for inst in frame.instances:
        for a in (inst.R_m2c, inst.t_m2c, inst.mask, inst.mask_visib, inst.kpts_2d):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_same_seed_gives_identical_frames(base):
    """Byte-identical for the same seed, whatever was made before and whatever the cache holds."""
    ctx, _ = base
    c1 = _with(ctx, distractors=1)
    first = [_digest(fused_frame(c1, image_rng(3, 0, "train_fuse", i))) for i in range(8)]
    again = [_digest(fused_frame(c1, image_rng(3, 0, "train_fuse", i))) for i in reversed(range(8))][::-1]
    fresh = [_digest(fused_frame(_with(ctx, distractors=1), image_rng(3, 0, "train_fuse", i))) for i in range(8)]
    assert first == again == fresh
    assert len(set(first)) == 8


def test_no_two_of_2000_fused_images_are_identical(base):
    """2,000 images from a pool of 2 cut-outs per object. Output camera 320x240 (K halved, cut-outs under
    it half as large) to keep the test short: at 640x480 the 2,000 images take about 20 s of CPU."""
    ctx, _ = base
    s = 0.5
    K = np.array([[K_LM[0, 0] * s, 0, (K_LM[0, 2] + 0.5) * s - 0.5], [0, K_LM[1, 1] * s, (K_LM[1, 2] + 0.5) * s - 0.5],
                  [0, 0, 1]])
    cfg = dataclasses.replace(ctx.cfg, camera=dataclasses.replace(ctx.cfg.camera, width=320, height=240,
                                                                  K=K.tolist()))
    c = dataclasses.replace(ctx, cfg=cfg, K=K, backgrounds=ProceduralBackgrounds(320, 240), cache={})
    hashes = {hashlib.sha1(fused_frame(c, image_rng(0, 0, "train_fuse", i)).rgb.tobytes()).hexdigest()
              for i in range(2000)}
    assert len(hashes) == 2000


# ------------------------------------------------------------------------------------------ rendered (gl)


def _fresh_mask(ctx, obj_id, R, t):
    return ctx.renderer.render([(obj_id, R, t)], ctx.K, need_color=False).masks[0]


def _assert_matches_render(fresh, mask):
    """IoU >= 0.98 and every differing pixel within one pixel of the fresh silhouette's edge (the image
    border excluded: the object goes on outside it)."""
    iou = (fresh & mask).sum() / (fresh | mask).sum()
    assert iou >= 0.98, iou
    k = np.ones((3, 3), np.uint8)
    grown = cv2.dilate(fresh.astype(np.uint8), k).astype(bool)
    shrunk = cv2.erode(fresh.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    assert not (mask & ~grown).any() and not (shrunk & ~mask).any()


@pytest.fixture(scope="module")
def fused_dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuseds")
    cfg = _config(_objects(tmp / "meshes"), tmp / "ds")
    summary = generate(cfg, out=tmp / "ds", progress=False)
    return tmp / "ds", cfg, summary


@pytest.mark.gl
def test_generated_fused_split_is_exact(fused_dataset):
    """Fused images cut from the dataset's own rendered split: every pasted mask is the fresh render at the
    recorded pose; stored keypoints are projections of keypoints.json; mask_visib is the full mask minus
    the full masks of the nearer instances, exactly (read back from the PNGs)."""
    root, cfg, summary = fused_dataset
    assert summary["images"]["train_fuse"] == 10
    ctx = context.build_context(cfg)
    kp3 = bop.load_keypoints(root / "keypoints.json")
    scenes = bop.list_scenes(root / "train_fuse")
    kpts = bop.load_scene_kpts(scenes[0] / "scene_kpts.json")
    n = 0
    for rec in bop.iter_split(root / "train_fuse"):
        assert not rec.depth.exists() and np.allclose(rec.K, K_LM)
        ids = [ins.obj_id for ins in rec.instances]
        assert ids == sorted(set(ids)) and len(ids) >= 2
        masks = [cv2.imread(str(ins.mask), cv2.IMREAD_GRAYSCALE) > 127 for ins in rec.instances]
        for j, ins in enumerate(rec.instances):
            _assert_matches_render(_fresh_mask(ctx, ins.obj_id, ins.R_m2c, ins.t_m2c), masks[j])
            rvec, _ = cv2.Rodrigues(ins.R_m2c)
            ref, _ = cv2.projectPoints(kp3[ins.obj_id], rvec, ins.t_m2c, K_LM, None)
            # measured 3e-13 px; 1e-6 px as for the other keypoint checks here (0.5 px let a half-pixel bug by)
            assert np.abs(kpts[rec.im_id][j]["kpts_2d"] - ref.reshape(-1, 2)).max() < 1e-6
            nearer = np.zeros_like(masks[j])
            for k, other in enumerate(rec.instances):
                if other.t_m2c[2] < ins.t_m2c[2]:
                    nearer |= masks[k]
            vis = cv2.imread(str(ins.mask_visib), cv2.IMREAD_GRAYSCALE) > 127
            assert np.array_equal(vis, masks[j] & ~nearer)
            assert ins.info["visib_fract"] >= cfg.train_fuse.min_visible_fraction
            n += 1
    assert n >= 25


def _render_real_split(ctx, split_dir: Path, distractor_mesh) -> None:
    """Six images rendered with the project's renderer under another camera (K_REAL), two objects each
    (object 4 is not in the pipeline), written with the BOP writer as a real training split would be."""
    rend = ctx.renderer
    rend.add_object(4, distractor_mesh)
    hull4 = np.asarray(distractor_mesh.vertices)
    rng = np.random.default_rng(11)
    pairs = [(1, 4), (2, 3), (3, 1), (4, 2), (1, 2), (3, 4)]
    scene = split_dir / "000001"
    writer.make_scene_dirs(scene)
    entries = {}
    for im_id, pair in enumerate(pairs):
        poses = [(oid, *_pose(rng, u, 240, 850.0)) for oid, u in zip(pair, (175, 465))]
        out = rend.render(poses, K_REAL)
        bg = cv2.resize(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), (640, 480))
        rgb = np.where(out.masks_visib.any(0)[..., None], out.color, bg)
        insts = [Instance(obj_id=oid, R_m2c=R, t_m2c=t, mask=out.masks[j], mask_visib=out.masks_visib[j],
                                 kpts_2d=np.zeros((9, 2)),
                                 bbox_obj=bbox_obj(ctx.hull[oid] if oid in ctx.hull else hull4, R, t, K_REAL))
                 for j, (oid, R, t) in enumerate(poses)]
        entries[im_id] = writer.write_frame(scene, im_id, Frame(rgb=rgb, K=K_REAL, instances=insts,
                                                                       depth=out.depth))
    writer.write_scene_json(scene, entries)


@pytest.mark.gl
def test_real_bop_split_as_source(fused_dataset, tmp_path):
    """Cut-outs from a BOP split under another camera, with a distractor object: every pasted mask (the
    distractor's too) is the fresh render at the new pose with the output camera; visible masks subtract
    the distractor as well; the written frames read back with the same poses and masks."""
    _, cfg0, _ = fused_dataset
    split = tmp_path / "real" / "train"
    distractor = trimesh.creation.box((120, 70, 40))
    cfg = dataclasses.replace(cfg0, train_fuse=dataclasses.replace(cfg0.train_fuse, source=str(split),
                                                                   distractors=1))
    ctx = context.build_context(cfg)
    _render_real_split(ctx, split, distractor)
    pool = get_pool(ctx)
    assert sorted(pool.sources) == [1, 2, 3] and {s.obj_id for s in pool.distractors} == {4}
    assert all(np.allclose(s.K, K_REAL) for v in pool.sources.values() for s in v)
    scene = tmp_path / "fused" / "000000"
    writer.make_scene_dirs(scene)
    entries, made = {}, {}
    for i in range(6):
        fi = fuse(ctx, image_rng(0, 0, "train_fuse", i))
        _check_frame_against_placements(ctx, fi, cfg.train_fuse)
        for p in fi.placements:
            _assert_matches_render(_fresh_mask(ctx, p.src.obj_id, p.R_m2c, p.t_m2c), _full(p))
        entries[i] = writer.write_frame(scene, i, fi.frame)
        made[i] = fi.frame
    writer.write_scene_json(scene, entries)
    for rec in bop.iter_split(tmp_path / "fused"):
        frame = made[rec.im_id]
        assert [ins.obj_id for ins in rec.instances] == [inst.obj_id for inst in frame.instances]
        for ins, inst in zip(rec.instances, frame.instances):
            assert np.allclose(ins.R_m2c, inst.R_m2c, atol=1e-12) and np.allclose(ins.t_m2c, inst.t_m2c)
            assert np.array_equal(cv2.imread(str(ins.mask_visib), cv2.IMREAD_GRAYSCALE) > 127, inst.mask_visib)


def test_bad_fuse_settings_fail_when_the_pipeline_loads(tmp_path):
    """The fusion settings are checked with the rest of the file, before anything is generated, naming it."""
    from gen_fixture import small_pipeline

    from datagen.config.pipeline import load_pipeline
    p = small_pipeline(tmp_path, fused=4, train_fuse={"blending": ["feather"]})
    with pytest.raises(ConfigError, match=rf"{p}: 'train_fuse.blending': unknown blending mode\(s\) \['feather'\]"):
        load_pipeline(p)
