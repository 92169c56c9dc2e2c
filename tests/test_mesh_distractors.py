"""Distractor meshes pasted into fused images (datagen.fusion.mesh_cutouts, ``train_fuse.mesh_distractors``):
the pool is the same in every process, each entry is the render of its mesh at its pose, pasted distractors get
no ground-truth row and occlude exactly, a generated split is the same with 1 and 2 workers, and bad settings
are one-line errors."""
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from gen_fixture import file_tree, one_line_error, small_pipeline

from datagen.bop import format as bop
from datagen.config.pipeline import ConfigError, MeshDistractorConfig, load_pipeline
from datagen.config.splits import SPLITS
from datagen.fusion.compose import fuse
from datagen.fusion.mesh_cutouts import POOL_STREAM, mesh_distractor_pool
from datagen.fusion.placement import warp_rgb
from datagen.fusion.source import get_pool
from datagen.render import context
from datagen.run.generate import generate
from datagen.run.shards import image_rng
from datagen.scene.distractors import procedural_distractor

pytestmark = pytest.mark.gl


def _with(ctx, **md):
    """A copy of ``ctx`` (fresh cache) with mesh distractors of ``md`` on, hard pastes and no photometrics."""
    fc = dataclasses.replace(ctx.cfg.train_fuse, mesh_distractors=MeshDistractorConfig(**md), blending=["none"],
                             brightness=0.0, contrast=0.0, hue_deg=0.0, noise_std=0.0)
    return dataclasses.replace(ctx, cfg=dataclasses.replace(ctx.cfg, train_fuse=fc), cache={})


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A context over a generated dataset of two objects (its train_render is the fusion source)."""
    tmp = tmp_path_factory.mktemp("meshdis")
    cfg = load_pipeline(small_pipeline(tmp, rendered=8, fused=0, test=0))
    generate(cfg, out=cfg.output, progress=False)
    return context.build_context(cfg)


def _full(p, shape=(480, 640)):
    m = np.zeros(shape, bool)
    m[p.y0:p.y0 + p.mask.shape[0], p.x0:p.x0 + p.mask.shape[1]] = p.mask
    return m


def test_pool_is_the_same_in_every_process_and_each_entry_is_its_render(rendered):
    """Two fresh contexts render the same pool (crops and poses); each entry's mask is the renderer's own
    silhouette of a procedural shape at the entry's pose, inside the image; object id 0 (no pipeline object)."""
    a = _with(rendered, count=[1, 2], pool=6, size_mm=[40.0, 120.0])
    b = dataclasses.replace(a, cache={})
    pa, pb = get_pool(a), get_pool(b)
    ea, eb = mesh_distractor_pool(a, pa), mesh_distractor_pool(b, pb)
    assert len(ea) == len(eb) >= 4 and {s.obj_id for s in ea} == {0}
    for sa, sb in zip(ea, eb):
        ca, cb = pa.cutout(sa), pb.cutout(sb)
        assert np.array_equal(ca.rgb, cb.rgb) and np.array_equal(ca.mask, cb.mask)
        assert np.array_equal(sa.R_m2c, sb.R_m2c) and np.array_equal(sa.t_m2c, sb.t_m2c)
        bx0, by0, bx1, by1 = ca.box
        assert ca.mask.any() and bx0 > 0 and by0 > 0 and bx1 < 639 and by1 < 479
    # entry k's mask is a render of the shape its own stream draws, at the entry's pose
    for src in ea[:3]:
        rng = np.random.default_rng([a.cfg.seed, 0, SPLITS["train_fuse"].code, POOL_STREAM, src.im_id])
        a.renderer.add_object(-2000, procedural_distractor(rng, (40.0, 120.0)))
        fresh = a.renderer.render([(-2000, src.R_m2c, src.t_m2c)], a.K, need_color=False).masks[0]
        c = pa.cutout(src)
        crop = fresh[c.y0:c.y0 + c.mask.shape[0], c.x0:c.x0 + c.mask.shape[1]]
        assert np.array_equal(crop, c.mask > 127) and fresh.sum() == (c.mask > 127).sum()


def test_pasted_distractors_occlude_exactly_and_have_no_rows(rendered):
    """Fused frames with 3 mesh distractors each: no instance row of object 0; every annotated visible mask is
    its full mask less the nearer placements' (distractors included), and a distractor does hide part of an
    object; the pasted pixels of a distractor on top are its pool render warped by the placement's H."""
    c = _with(rendered, count=[3, 3], pool=8, size_mm=[80.0, 160.0])
    n_hidden = n_checked = 0
    for i in range(8):
        fi = fuse(c, image_rng(0, 0, "train_fuse", i))
        ids = [inst.obj_id for inst in fi.frame.instances]
        assert 0 not in ids and ids == sorted(ids)
        assert 1 <= sum(not p.annotated for p in fi.placements) <= 3
        by_id = {p.src.obj_id: k for k, p in enumerate(fi.placements) if p.annotated}
        for inst in fi.frame.instances:
            k = by_id[inst.obj_id]
            nearer = np.zeros((480, 640), bool)
            for q in fi.placements[k + 1:]:
                nearer |= _full(q)
            assert np.array_equal(inst.mask_visib, inst.mask & ~nearer)
            by_distractor = np.zeros((480, 640), bool)
            for q in fi.placements[k + 1:]:
                if not q.annotated:
                    by_distractor |= _full(q)
            if (inst.mask & by_distractor).any():
                assert inst.mask_visib.sum() < inst.mask.sum()
                n_hidden += 1
        pool = get_pool(c)
        for k, p in enumerate(fi.placements):
            if p.annotated:
                continue
            top = _full(p)
            for q in fi.placements[k + 1:]:
                top &= ~_full(q)
            top = cv2.erode(top.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            ref = warp_rgb(p, pool.cutout(p.src), 0, 0, 640, 480)
            diff = np.abs(fi.frame.rgb.astype(int) - ref)[top]
            assert diff.size and diff.max() <= 1
            n_checked += 1
    assert n_hidden >= 1 and n_checked >= 8


def test_off_by_default_and_the_count_range_is_drawn(rendered):
    """count [0, 0] pastes none; [0, 2] pastes 0 to 2."""
    off = _with(rendered, count=[0, 0])
    for i in range(3):
        assert all(p.annotated for p in fuse(off, image_rng(0, 0, "train_fuse", i)).placements)
    some = _with(rendered, count=[0, 2], pool=4)
    counts = {sum(not p.annotated for p in fuse(some, image_rng(3, 0, "train_fuse", i)).placements) for i in range(12)}
    assert counts <= {0, 1, 2} and len(counts) >= 2


def test_generated_split_same_with_one_and_two_workers_and_a_folder_source(tmp_path):
    """A fused split with mesh distractors from a folder of meshes: the same bytes with 1 and 2 workers,
    scene_gt rows for pipeline objects only, and some visible mask smaller than its full mask."""
    folder = tmp_path / "clutter"
    folder.mkdir()
    trimesh.creation.box(extents=(90.0, 60.0, 40.0)).export(folder / "box.ply")
    trimesh.creation.icosphere(subdivisions=2, radius=45.0).export(folder / "ball.obj")
    trees = []
    for w in (1, 2):
        (tmp_path / f"w{w}").mkdir()
        p = small_pipeline(tmp_path / f"w{w}", rendered=6, fused=6, test=0,
                           train_fuse={"mesh_distractors": {"count": [2, 3], "source": str(folder), "pool": 6}},
                           generate={"workers": w, "scene_size": 4, "shard_size": 2})
        cfg = load_pipeline(p)
        generate(cfg, out=cfg.output, progress=False)
        out = Path(cfg.output)
        trees.append(file_tree(out))
        smaller = 0
        for rec in bop.iter_split(out / "train_fuse"):
            assert {ins.obj_id for ins in rec.instances} <= {1, 2}
            for ins in rec.instances:
                full = cv2.imread(str(ins.mask), cv2.IMREAD_GRAYSCALE) > 127
                vis = cv2.imread(str(ins.mask_visib), cv2.IMREAD_GRAYSCALE) > 127
                assert not (vis & ~full).any()
                smaller += int(vis.sum() < full.sum())
        assert smaller >= 1
    assert trees[0].keys() == trees[1].keys() and all(trees[0][k] == trees[1][k] for k in trees[0])


@pytest.mark.parametrize("md,needle", [
    ({"count": [-1, 2]}, "train_fuse.mesh_distractors.count"),
    ({"count": [3, 1]}, "train_fuse.mesh_distractors.count"),
    ({"pool": 0}, "train_fuse.mesh_distractors.pool"),
    ({"size_mm": [0.0, 50.0]}, "train_fuse.mesh_distractors.size_mm"),
    ({"source": ""}, "train_fuse.mesh_distractors.source")])
def test_bad_settings_are_one_line_errors_at_load(tmp_path, md, needle):
    p = small_pipeline(tmp_path, fused=2, train_fuse={"mesh_distractors": {"count": [1, 2], **md}})
    with pytest.raises(ConfigError) as e:
        load_pipeline(p)
    assert needle in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_missing_folder_is_a_one_line_error_before_anything_is_written(tmp_path, run):
    p = small_pipeline(tmp_path, fused=2, train_fuse={"mesh_distractors": {"count": [1, 2],
                                                                            "source": str(tmp_path / "none")}})
    one_line_error(run("generate", p), "train_fuse.mesh_distractors.source", "folder not found")
    assert not (tmp_path / "out").exists()
