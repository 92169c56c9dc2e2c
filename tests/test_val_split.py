"""The val split: made like test (every object, rendered together, held-out backgrounds) from seeds of its own,
written as a BOP split that the trainer reads, counted by inspect, kept by --resume."""
import hashlib
import shutil

import cv2
import numpy as np
import pytest
import yaml
from gen_fixture import small_config, small_pipeline

from datagen.bop import format as bop
from datagen.bop.runlock import GenerationError
from datagen.cli import build_parser, load_config_with_flags
from datagen.config.splits import SPLITS
from datagen.render.context import build_context
from datagen.run.generate import generate
from datagen.run.shards import image_rng, plan_shards
from datagen.scene.backgrounds import FolderBackgrounds, ProceduralBackgrounds
from datagen.tools.inspection import inspect_dataset

K_SMALL = [[143.1, 0.0, 80.0], [0.0, 143.4, 60.0], [0.0, 0.0, 1.0]]
# 160x120 for speed; one light per image, so that an image's bytes do not depend on what this process rendered
# before it (pyrender sums several lights in the order of a set of nodes)
SMALL = {"camera": {"width": 160, "height": 120, "K": K_SMALL}, "poses": {"distance_mm": [300.0, 500.0]},
         "render": {"lighting": {"num_lights": [1, 1]}}}


def _files(root):
    return {p.relative_to(root).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "dataset.yaml"}


def test_val_has_its_own_split_code_and_image_seeds():
    codes = {name: split.code for name, split in SPLITS.items()}
    assert len(set(codes.values())) == len(codes)
    assert codes["val"] not in (codes["test"], codes["train_render"], codes["train_fuse"])
    for seed in (0, 5):
        states = {}
        for i in range(50):
            keys = [("val", 0), ("test", 0), ("train_fuse", 0)] + [("train_render", o) for o in (1, 2, 3)]
            for split, o in keys:
                st = image_rng(seed, o, split, i).bit_generator.state["state"]["state"]
                assert st not in states, (split, o, i, states.get(st))
                states[st] = (split, o, i)
        a, b = image_rng(seed, 0, "val", 3), image_rng(seed, 0, "test", 3)
        assert not np.array_equal(a.random(8), b.random(8))


def test_val_backgrounds_are_held_out_like_test(tmp_path):
    cfg = small_config(tmp_path, **SMALL)
    ctx = build_context(cfg)
    assert isinstance(ctx.val_backgrounds, ProceduralBackgrounds)
    seeds = {ctx.backgrounds.seed, ctx.test_backgrounds.seed, ctx.val_backgrounds.seed}
    assert seeds == {(5, 0), (5, 1), (5, 2)}                     # one procedural pool stream each
    rng = np.random.default_rng(0)
    (tmp_path / "bg").mkdir()
    for i in range(20):
        cv2.imwrite(str(tmp_path / "bg" / f"{i:02d}.png"), rng.integers(0, 255, (30, 40, 3), dtype=np.uint8))
    ctx = build_context(small_config(tmp_path, name="f.yaml", backgrounds={"source": str(tmp_path / "bg")},
                                     **SMALL))
    assert isinstance(ctx.val_backgrounds, FolderBackgrounds)
    assert ctx.val_backgrounds.files == ctx.test_backgrounds.files and len(ctx.val_backgrounds.files) == 2
    assert not set(ctx.val_backgrounds.files) & set(ctx.backgrounds.files)


def test_val_flag_config_and_plan(tmp_path):
    p = small_pipeline(tmp_path, rendered=2, test=2, val=0)
    args = build_parser().parse_args(["generate", str(p), "--val", "5"])
    cfg = load_config_with_flags(args)
    assert cfg.val.count == 5
    shards = [sh for sh in plan_shards(cfg) if sh.split == "val"]
    assert sum(sh.count for sh in shards) == 5 and all(sh.obj_id == 0 for sh in shards)
    assert [sh.split for sh in plan_shards(cfg)].count("test") == 1          # test's plan is unchanged
    with pytest.raises(SystemExit):
        build_parser().parse_args(["generate", str(p), "--val", "-1"])


@pytest.fixture(scope="module")
def val_dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("val")
    cfg = small_config(tmp, rendered=2, test=3, val=3, **SMALL)
    summary = generate(cfg, out=tmp / "out", progress=False)
    return tmp / "out", cfg, summary


@pytest.mark.gl
def test_val_split_is_written_like_test_with_other_images(val_dataset):
    root, cfg, summary = val_dataset
    assert summary["images"] == {"train_render": 4, "test": 3, "val": 3}
    assert [p.name for p in bop.list_scenes(root / "val")] == ["000000"]
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    assert meta["config"]["val"] == {"count": 3, "kind": "sampled"}
    val, test = bop.load_split(root / "val"), bop.load_split(root / "test")
    assert len(val) == len(test) == 3
    for v, t in zip(val, test):
        assert (v.scene_id, v.im_id) == (t.scene_id, t.im_id)
        assert sorted(i.obj_id for i in v.instances) == [1, 2]             # every object, rendered together
        masks = [cv2.imread(str(i.mask_visib), cv2.IMREAD_GRAYSCALE) > 0 for i in v.instances]
        assert not (masks[0] & masks[1]).any()
        assert v.rgb.read_bytes() != t.rgb.read_bytes()                     # same index, other image
        assert not np.allclose(v.instances[0].t_m2c, t.instances[0].t_m2c)


@pytest.mark.gl
def test_val_split_loads_in_pose_dataset_and_inspect(val_dataset, tmp_path):
    from innovcnn.data.dataset import PoseDataset
    root, _, _ = val_dataset
    ds = PoseDataset(root, splits=("val",), obj_id=1, out_hw=(48, 64), augment=None)
    assert len(ds) == 3 and {ds.info(i)["split"] for i in range(3)} == {"val"}
    s = ds[0]
    assert tuple(s["img"].shape) == (3, 48, 64) and tuple(s["vertex"].shape) == (18, 48, 64)
    assert int(s["mask"].sum()) > 0
    rep = inspect_dataset(root, sheet=tmp_path / "sheet.png", samples=4)
    assert rep["splits"]["val"]["images"] == 3 and rep["splits"]["val"]["instances"] == 6
    assert rep["splits"]["test"]["images"] == 3


@pytest.mark.gl
def test_resume_keeps_and_remakes_val(val_dataset, tmp_path):
    root, cfg, _ = val_dataset
    ref = _files(root)
    work = tmp_path / "ds"
    shutil.copytree(root, work)
    s = generate(cfg, out=work, resume=True, progress=False)                # finished: nothing to do
    assert s["written"] == 0 and s["already_done"] == 10
    cfg4 = small_config(tmp_path, rendered=2, test=3, val=4, name="q.yaml", **SMALL)
    with pytest.raises(GenerationError, match="val.count"):
        generate(cfg4, out=work, resume=True, progress=False)
    shutil.rmtree(work / "val" / "000000")                                 # as if killed before val finished
    s = generate(cfg, out=work, resume=True, progress=False)
    assert s["images"] == {"val": 3} and _files(work) == ref
    # a dataset made before the val split existed (no val key, no val/ folder) resumes and gets its val split
    meta = yaml.safe_load((work / "dataset.yaml").read_text())
    del meta["config"]["val"]
    (work / "dataset.yaml").write_text(yaml.safe_dump(meta, sort_keys=True))
    shutil.rmtree(work / "val")
    s = generate(cfg, out=work, resume=True, progress=False)
    assert s["images"] == {"val": 3} and _files(work) == ref
