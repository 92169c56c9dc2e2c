"""datagen.fusion.source: the cut-out source of fusion. Which instances of a BOP split are usable (visible
enough, not truncated in their image; other objects are distractors), their decoded crops (the mask's box plus
a 2 px margin) and the byte-bounded LRU cache of them, on tiny splits written by ``bop_fixture``."""
import dataclasses
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from bop_fixture import box_corners, write_tiny_bop

from datagen.bop import format as bop
from datagen.config.pipeline import PipelineConfig, from_dict
from datagen.fusion.source import ComposeError, Cutout, SourceInstance, SourcePool, get_pool, source_split_dir

K = np.array([[143.1, 0.0, 81.3], [0.0, 143.4, 60.5], [0.0, 0.0, 1.0]])
SIZE = (120, 160)


def _split(root: Path, n=4, obj_ids=(1,), seed=0, distance_mm=(700.0, 900.0)) -> Path:
    write_tiny_bop(root, n_images=n, size=SIZE, obj_ids=obj_ids, split="train", seed=seed, K=K,
                   distance_mm=distance_mm)
    return root / "train"


def _hulls(root: Path) -> dict:
    info = bop.load_json(root / "models" / "models_info.json", keys_to_int=True)
    return {o: box_corners([e["size_x"] / 2, e["size_y"] / 2, e["size_z"] / 2]) for o, e in info.items()}


@pytest.fixture
def one(tmp_path):
    """(split, hulls): 4 images of object 1 alone (every instance whole)."""
    split = _split(tmp_path / "ds")
    return split, _hulls(tmp_path / "ds")


def test_the_sources_are_the_split_instances_with_their_poses(one):
    split, hulls = one
    pool = SourcePool(split, [1], 0.98, hulls=hulls)
    scene = split / "000000"
    gt = bop.load_scene_gt(scene / "scene_gt.json")
    cam = bop.load_scene_camera(scene / "scene_camera.json")
    assert pool.objects == [1] and pool.distractors == [] and len(pool) == 4
    assert [s.im_id for s in pool.sources[1]] == [0, 1, 2, 3]
    for s in pool.sources[1]:
        assert isinstance(s, SourceInstance)
        assert (s.obj_id, s.scene_id, s.inst, s.visib_fract) == (1, 0, 0, 1.0)
        assert s.rgb == scene / "rgb" / f"{s.im_id:06d}.jpg"
        assert s.mask_visib == scene / "mask_visib" / f"{s.im_id:06d}_000000.png"
        assert np.allclose(s.R_m2c, gt[s.im_id][0]["cam_R_m2c"]) and np.allclose(s.t_m2c, gt[s.im_id][0]["cam_t_m2c"])
        assert np.allclose(s.K, cam[s.im_id]["cam_K"]) and np.allclose(s.K, K)


def _crop_by_hand(s: SourceInstance):
    mask = cv2.imread(str(s.mask_visib), cv2.IMREAD_GRAYSCALE) > 127
    ys, xs = np.nonzero(mask)
    bx0, by0, bx1, by1 = xs.min(), ys.min(), xs.max(), ys.max()
    x0, y0 = max(bx0 - 2, 0), max(by0 - 2, 0)
    x1, y1 = min(bx1 + 3, mask.shape[1]), min(by1 + 3, mask.shape[0])
    rgb = cv2.imread(str(s.rgb))[y0:y1, x0:x1, ::-1]
    return rgb, mask[y0:y1, x0:x1], (x0, y0), (bx0, by0, bx1, by1)


def test_a_cutout_is_the_masks_box_with_a_two_pixel_margin(one):
    split, hulls = one
    # one mask reaches the image's left edge: its crop's margin is cut there
    s2 = split / "000000" / "mask_visib" / "000002_000000.png"
    m = cv2.imread(str(s2), cv2.IMREAD_GRAYSCALE)
    m[40, 0] = 255
    cv2.imwrite(str(s2), m)
    pool = SourcePool(split, [1], 0.98, hulls=hulls)
    for s in pool.sources[1]:
        c = pool.cutout(s)
        rgb, mask, (x0, y0), box = _crop_by_hand(s)
        assert isinstance(c, Cutout) and (c.x0, c.y0) == (x0, y0) and c.box == box
        assert np.array_equal(c.rgb, rgb) and c.rgb.dtype == np.uint8
        assert c.mask.dtype == np.uint8 and set(np.unique(c.mask)) == {0, 255}
        assert np.array_equal(c.mask == 255, mask)
        assert c.nbytes == c.rgb.nbytes + c.mask.nbytes
    assert pool.cutout(pool.sources[1][2]).x0 == 0 and pool.cutout(pool.sources[1][2]).box[0] == 0


def test_the_cache_returns_the_decoded_crop_and_keeps_the_most_recently_used(one):
    split, hulls = one
    pool = SourcePool(split, [1], 0.98, hulls=hulls)
    a, b, c, _ = pool.sources[1]
    ca = pool.cutout(a)
    assert pool.cutout(a) is ca                                           # cached
    assert pool.cutout(dataclasses.replace(a, visib_fract=0.5)) is ca    # keyed by where it comes from
    fresh = SourcePool(split, [1], 0.98, hulls=hulls).cutout(a)          # a cached crop is a fresh one
    assert fresh is not ca and np.array_equal(fresh.rgb, ca.rgb) and np.array_equal(fresh.mask, ca.mask)
    assert (fresh.x0, fresh.y0, fresh.box) == (ca.x0, ca.y0, ca.box)
    # a bound one byte short of three crops: reading a again makes b the least recently used
    sizes = [pool.cutout(s).nbytes for s in (a, b, c)]
    small = SourcePool(split, [1], 0.98, hulls=hulls, cache_mb=(sum(sizes) - 1) / 2 ** 20)
    ca, cb = small.cutout(a), small.cutout(b)
    assert small.cutout(a) is ca
    cc = small.cutout(c)                                                  # evicts b
    assert small.cutout(a) is ca and small.cutout(c) is cc
    cb2 = small.cutout(b)
    assert cb2 is not cb and np.array_equal(cb2.rgb, cb.rgb)
    # no room at all: the latest crop is kept, nothing else
    none = SourcePool(split, [1], 0.98, hulls=hulls, cache_mb=0)
    ca, cb = none.cutout(a), none.cutout(b)
    assert none.cutout(b) is cb and none.cutout(a) is not ca


def test_visible_enough_instances_are_sources_and_other_objects_distractors(tmp_path):
    split = _split(tmp_path / "ds", n=6, obj_ids=(1, 2), seed=0, distance_mm=(350.0, 500.0))   # they overlap
    hulls = None                      # (the boxes are large here: scene_gt_info's bbox_obj, inside, decides)
    info = bop.load_scene_gt_info(split / "000000" / "scene_gt_info.json")
    gt = bop.load_scene_gt(split / "000000" / "scene_gt.json")
    vf = {(im, j): info[im][j]["visib_fract"] for im in info for j in range(len(info[im]))}
    oid = {(im, j): gt[im][j]["obj_id"] for im in gt for j in range(len(gt[im]))}
    lo = 0.9
    expect = {o: [k for k in sorted(vf) if oid[k] == o and vf[k] >= lo] for o in (1, 2)}
    assert 0 < len(expect[1]) + len(expect[2]) < len(vf)
    pool = SourcePool(split, [1, 2], lo, hulls=hulls)
    assert {o: [(s.im_id, s.inst) for s in v] for o, v in pool.sources.items()} == expect
    assert all(s.visib_fract == vf[(s.im_id, s.inst)] for v in pool.sources.values() for s in v)
    # object 2 outside the pipeline: its whole instances are distractors; in the pipeline but not fused: neither
    only1 = SourcePool(split, [1], lo, hulls=hulls)
    assert [(s.obj_id, s.im_id, s.inst) for s in only1.distractors] == [(2, *k) for k in expect[2]]
    assert SourcePool(split, [1], lo, known_objects=[1, 2], hulls=hulls).distractors == []
    # without scene_gt_info.json the visible fraction is counted from the masks: the same pool
    (split / "000000" / "scene_gt_info.json").unlink()
    again = SourcePool(split, [1, 2], lo, hulls=hulls)
    assert {o: [(s.im_id, s.inst) for s in v] for o, v in again.sources.items()} == expect
    with pytest.raises(ComposeError) as e:
        SourcePool(split, [1, 2], 1.01, hulls=hulls)
    assert str(split) in str(e.value) and "visib_fract >= 1.01 of object(s) [1, 2]" in str(e.value)


def test_an_instance_truncated_in_its_image_is_not_a_source(one, tmp_path):
    split, hulls = one
    big = {1: hulls[1] * 30.0}                                  # its projection leaves every image
    with pytest.raises(ComposeError, match="no whole, untruncated instance"):
        SourcePool(split, [1], 0.98, hulls=big)
    # without a hull, scene_gt_info's bbox_obj decides
    path = split / "000000" / "scene_gt_info.json"
    info = bop.load_json(path)
    info["1"][0]["bbox_obj"] = [150, 10, 20, 20]                 # x + w = 170 > 160
    info["3"][0]["bbox_obj"] = [-1, 10, 20, 20]
    bop.write_json_atomic(path, info)
    assert [s.im_id for s in SourcePool(split, [1], 0.98).sources[1]] == [0, 2]
    assert [s.im_id for s in SourcePool(split, [1], 0.98, hulls=hulls).sources[1]] == [0, 1, 2, 3]   # hull wins
    # an instance behind the camera is never a source
    gt_path = split / "000000" / "scene_gt.json"
    gt = bop.load_json(gt_path)
    gt["0"][0]["cam_t_m2c"][2] = -800.0
    bop.write_json_atomic(gt_path, gt)
    assert [s.im_id for s in SourcePool(split, [1], 0.98, hulls=hulls).sources[1]] == [1, 2, 3]


def test_bad_source_splits_are_named(one, tmp_path):
    split, hulls = one
    with pytest.raises(ComposeError, match="incomplete: object\\(s\\) 1 has 4 of 5 images"):
        SourcePool(split, [1], 0.98, hulls=hulls, expected_counts={1: 5})
    assert len(SourcePool(split, [1], 0.98, hulls=hulls, expected_counts={1: 4})) == 4
    with pytest.raises(ComposeError, match="no objects to fuse"):
        SourcePool(split, [], 0.98)
    missing = tmp_path / "nowhere" / "train"
    with pytest.raises(ComposeError, match=f"fusion source split not found: {missing}"):
        SourcePool(missing, [1])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ComposeError, match="has no finished scene folders"):
        SourcePool(tmp_path / "empty", [1])
    pool = SourcePool(split, [1], 0.98, hulls=hulls)
    s0, s1 = pool.sources[1][:2]
    s0.rgb.unlink()
    with pytest.raises(ComposeError, match=f"{s0.rgb}: source image missing or unreadable"):
        pool.cutout(s0)
    cv2.imwrite(str(s1.mask_visib), np.zeros((10, 10), np.uint8))
    with pytest.raises(ComposeError, match="mask size \\(10, 10\\) differs from its image"):
        pool.cutout(s1)
    s1.mask_visib.unlink()
    with pytest.raises(ComposeError, match="mask_visib file of a source instance is missing"):
        SourcePool(split, [1], 0.98, hulls=hulls)


def _ctx(tmp_path, hulls, **fuse) -> SimpleNamespace:
    cfg = from_dict(PipelineConfig, {"objects": [{"id": 1, "mesh": "m.ply"}], "output": str(tmp_path / "out"),
                                     "train_render": {"count": 4}, "train_fuse": {"count": 3, **fuse}})
    cfg.base_dir = str(tmp_path)
    return SimpleNamespace(cfg=cfg, meshes={1: None}, hull=hulls, cache={})


def test_source_split_dir_and_one_pool_per_source_folder(one, tmp_path):
    split, hulls = one
    ctx = _ctx(tmp_path, hulls)                                        # source: train_render (the default)
    assert source_split_dir(ctx) == tmp_path / "out" / "train_render"
    assert source_split_dir(ctx, tmp_path / "other") == tmp_path / "other" / "train_render"
    rel = _ctx(tmp_path, hulls, source="ds/train")                     # relative to the pipeline file
    assert source_split_dir(rel) == split
    pool = get_pool(rel)
    assert isinstance(pool, SourcePool) and len(pool) == 4 and get_pool(rel) is pool
    # the dataset's own rendered split must be complete: 4 images of each object here
    (split.parent / "train").rename(split.parent / "train_render")
    assert len(get_pool(ctx, split.parent)) == 4
    ctx.cfg.train_render.count = 5                                     # a fresh process (cache) sees 4 of 5
    with pytest.raises(ComposeError, match="incomplete: object\\(s\\) 1 has 4 of 5 images"):
        get_pool(SimpleNamespace(**{**vars(ctx), "cache": {}}), split.parent)
    with pytest.raises(ComposeError, match=r"source_objects.*\[7\] are not in the pipeline"):
        get_pool(_ctx(tmp_path, hulls, source="ds/train_render", source_objects=[1, 7]))
    with pytest.raises(ComposeError, match="distractors"):
        get_pool(_ctx(tmp_path, hulls, source="ds/train_render", distractors=1))
