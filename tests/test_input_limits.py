"""A mesh with too few vertices for its keypoints, and counts whose shard plan is too large, are refused with
one line naming the file, the key and the numbers, before anything is written (issue 23, items 11 and 16)."""
import dataclasses
import time
from pathlib import Path

import pytest
from gen_fixture import OBJECTS, SMALL_CAM, one_line_error, small_pipeline

from datagen.config.pipeline import ConfigError, load_pipeline
from datagen.config.validation import MAX_SHARDS
from datagen.run.generate import generate

TINY = dict(rendered=2, test=0, objects=OBJECTS[:1], camera=SMALL_CAM, poses={"distance_mm": [250.0, 400.0]},
            generate={"workers": 1, "scene_size": 2, "shard_size": 1})




def pipeline(tmp_path: Path, name: str = "p.yaml", **kw) -> Path:
    return small_pipeline(tmp_path, name=name, **{**TINY, **kw})


# ------------------------------------------------------------- item 11: too few vertices for the keypoints

TRIANGLE = "v 0 0 0\nv 100 0 0\nv 0 100 0\nf 1 2 3\n"
SEVEN = ("v 0 0 0\nv 100 0 0\nv 0 100 0\nv 0 0 100\nv 100 100 0\nv 100 0 100\nv 0 100 100\n"
         "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 5 3\nf 2 6 4\nf 3 7 4\n")


@pytest.mark.parametrize("text, n_vertices", [(TRIANGLE, 3), (SEVEN, 7)], ids=["one_triangle", "seven_vertices"])
def test_a_mesh_with_too_few_vertices_for_the_keypoints_is_one_line(tmp_path, run, text, n_vertices):
    mesh = tmp_path / "small.obj"
    mesh.write_text(text)
    needles = (str(mesh), f"{n_vertices} vertices", "8 FPS keypoints")
    one_line_error(run("keypoints", str(mesh), "--units", "mm", "--json"), *needles, "--num-fps")
    one_line_error(run("keypoints", str(mesh), "--units", "mm", "--out", tmp_path / "kp.json"), *needles)
    assert not (tmp_path / "kp.json").exists() and not (tmp_path / "kp.json.tmp").exists()
    p = pipeline(tmp_path, objects=[{"id": 1, "name": "small", "mesh": str(mesh), "units": "mm"}])
    one_line_error(run("generate", p, "--out", tmp_path / "o"), *needles, "'keypoints.num_fps'")
    assert not (tmp_path / "o").exists()
    rc, out, err = run("keypoints", str(mesh), "--units", "mm", "--num-fps", "3", "--json")   # fewer are fine
    assert rc == 0 and '"fps"' in out, err


# ---------------------------------------------------------------- item 16: a shard plan too large to hold


def test_a_count_whose_shard_plan_exceeds_the_limit_is_refused_at_once(tmp_path, run):
    t0 = time.perf_counter()
    gen = {"workers": 1, "scene_size": 1000, "shard_size": 250}
    p = pipeline(tmp_path, test=1_000_000_000, generate=gen)
    needles = ("'test.count' 1000000000", "4000000 shards", f"at most {MAX_SHARDS}", "generate.shard_size")
    with pytest.raises(ConfigError, match=str(p)) as err:
        load_pipeline(p)
    for n in needles:
        assert n in str(err.value)
    out = tmp_path / "o"
    one_line_error(run("generate", p, "--out", out), str(p), *needles)
    assert not out.exists()
    small = pipeline(tmp_path, name="small.yaml", generate=gen)           # the count given on the command line
    one_line_error(run("generate", small, "--out", out, "--test", "1000000000"), *needles)
    assert not out.exists()
    cfg = load_pipeline(small)                                            # built in code: generate() refuses it
    cfg = dataclasses.replace(cfg, test=dataclasses.replace(cfg.test, count=1_000_000_000))
    with pytest.raises(ConfigError, match="'test.count' 1000000000"):
        generate(cfg, out=out, progress=False)
    assert not out.exists()
    # the limit counts every split and object; a plan of exactly MAX_SHARDS shards is accepted
    two = [OBJECTS[0], OBJECTS[1]]
    load_pipeline(pipeline(tmp_path, name="at.yaml", objects=two, rendered=250_000, test=(MAX_SHARDS - 2000) * 250,
                           generate=gen))
    with pytest.raises(ConfigError, match=rf"'test.count' \d+ gives \d+ shards .*\({MAX_SHARDS + 1} shards in all\)"):
        load_pipeline(pipeline(tmp_path, name="over.yaml", objects=two, rendered=250_000,
                               test=(MAX_SHARDS - 2000) * 250 + 1, generate=gen))
    assert time.perf_counter() - t0 < 30
