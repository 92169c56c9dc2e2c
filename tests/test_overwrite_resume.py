"""--overwrite deletes only a dataset of ours; --resume compares the inputs and redoes damaged images
(issue 13, items 2 and 3)."""
import logging
import shutil
from pathlib import Path

import pytest
import yaml
from gen_fixture import OBJECTS, SMALL_CAM, file_tree, one_line_error, small_pipeline

from datagen.bop.runlock import GenerationError
from datagen.config.pipeline import load_pipeline
from datagen.run.generate import generate

pytestmark = pytest.mark.gl

CAM = SMALL_CAM
SMALL = dict(rendered=4, test=2, camera=CAM, poses={"distance_mm": [250.0, 400.0]},
             generate={"workers": 1, "scene_size": 4, "shard_size": 2})






@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A small dataset over copies of the demo mesh files (so that tests can change them)."""
    tmp = tmp_path_factory.mktemp("resume")
    src = Path(OBJECTS[0]["mesh"])
    for suffix in (".obj", ".mtl", ".png"):
        shutil.copy(src.with_suffix(suffix), tmp / src.with_suffix(suffix).name)
    objs = [{**OBJECTS[0], "mesh": str(tmp / src.name)}]
    p = small_pipeline(tmp, objects=objs, **SMALL)
    generate(load_pipeline(p), out=tmp / "ref", progress=False)
    return tmp, p, tmp / src.name


def _copy(made, name: str) -> Path:
    tmp, _, _ = made
    shutil.copytree(tmp / "ref", tmp / name)
    return tmp / name


# ------------------------------------------------------------------------------------------- --overwrite


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(made, run):
    tmp, p, _ = made
    out = tmp / "user"
    (out / "sub").mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    (out / "sub" / "data.bin").write_bytes(b"\0" * 10)
    one_line_error(run("generate", p, "--out", out, "--overwrite"), str(out), "--overwrite refused")
    assert sorted(q.relative_to(out).as_posix() for q in out.rglob("*")) == ["notes.txt", "sub", "sub/data.bin"]
    # a dataset.yaml that is not ours does not make it ours
    (out / "dataset.yaml").write_text("just: a file\n")
    one_line_error(run("generate", p, "--out", out, "--overwrite"), "--overwrite refused")
    assert (out / "notes.txt").read_text() == "mine"


def test_overwrite_replaces_our_dataset_and_keeps_what_is_not_ours(made, run, caplog):
    tmp, p, _ = made
    out = _copy(made, "over")
    (out / "notes.txt").write_text("mine")
    (out / "train_render" / "001000" / "rgb" / "000000.jpg").write_bytes(b"junk")
    with caplog.at_level(logging.WARNING, logger="datagen"):
        rc, _, err = run("generate", p, "--out", out, "--overwrite")
    assert rc == 0, err
    assert "kept 1 entry datagen did not write: notes.txt" in caplog.text
    assert (out / "notes.txt").read_text() == "mine"
    tree = file_tree(out)
    tree.pop("notes.txt")
    assert tree == file_tree(tmp / "ref")


def test_overwrite_with_resume_is_an_error(made, run):
    tmp, p, _ = made
    out = _copy(made, "both")
    before = file_tree(out)
    one_line_error(run("generate", p, "--out", out, "--overwrite", "--resume"), "--resume and --overwrite")
    assert file_tree(out) == before
    with pytest.raises(GenerationError, match="exclude each other"):
        generate(load_pipeline(p), out=out, resume=True, overwrite=True, progress=False)


# --------------------------------------------------------------------------------------------- --resume


def test_resume_refuses_changed_inputs_naming_them(made, tmp_path, run):
    tmp, p, mesh = made
    out = _copy(made, "changed")
    before = file_tree(out)
    original = mesh.read_bytes()
    try:
        mesh.write_bytes(original + b"\n# edited\n")
        line = one_line_error(run("generate", p, "--out", out, "--resume"), "--resume refused", "input files changed",
                               f"object 1 mesh {mesh} (changed)")
        assert "texture" not in line
    finally:
        mesh.write_bytes(original)
    tex = mesh.with_suffix(".png")
    original_tex = tex.read_bytes()
    try:
        tex.write_bytes(original_tex + b"\0")
        one_line_error(run("generate", p, "--out", out, "--resume"), f"object 1 texture {tex} (changed)")
    finally:
        tex.write_bytes(original_tex)
    assert file_tree(out) == before
    rc, stdout, err = run("generate", p, "--out", out, "--resume")     # inputs restored: nothing to do
    assert rc == 0 and '"written": 0' in stdout, err


def test_resume_refuses_a_changed_background_list(tmp_path):
    bg = tmp_path / "bg"
    bg.mkdir()
    import cv2
    import numpy as np
    for i in range(3):
        cv2.imwrite(str(bg / f"{i}.png"), np.full((40, 50, 3), 60 * i, np.uint8))
    p = small_pipeline(tmp_path, objects=OBJECTS[:1], backgrounds={"source": str(bg)},
                       **{**SMALL, "rendered": 2, "test": 0})
    generate(load_pipeline(p), out=tmp_path / "o", progress=False)
    cv2.imwrite(str(bg / "3.png"), np.zeros((40, 50, 3), np.uint8))
    with pytest.raises(GenerationError, match=r"input files changed since the dataset was made: "
                                              r"backgrounds.source .*bg \(changed\)"):
        generate(load_pipeline(p), out=tmp_path / "o", resume=True, progress=False)


def test_resume_redoes_images_whose_files_are_missing_or_truncated(made):
    tmp, p, _ = made
    out = _copy(made, "damaged")
    ref = file_tree(tmp / "ref")
    scene = out / "train_render" / "001000"
    (scene / "rgb" / "000001.jpg").unlink()                                  # deleted
    d = scene / "depth" / "000002.png"
    d.write_bytes(d.read_bytes()[:-40])                                      # truncated
    (out / "test" / "000000" / "mask_visib" / "000001_000000.png").write_bytes(b"")   # zero bytes
    s = generate(load_pipeline(p), out=out, resume=True, progress=False)
    assert file_tree(out) == ref
    assert s["repaired"] == {"train_render/001000": 2, "test/000000": 1}
    assert s["written"] == 4 + 2, s             # the shards holding them: two of scene 1000, one of the test scene
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".done_*"))


def test_resume_redoes_a_scene_whose_json_is_broken(made):
    tmp, p, _ = made
    out = _copy(made, "badjson")
    gt = out / "train_render" / "001000" / "scene_gt.json"
    gt.write_text(gt.read_text()[:30])
    s = generate(load_pipeline(p), out=out, resume=True, progress=False)
    assert file_tree(out) == file_tree(tmp / "ref")
    assert s["repaired"] == {"train_render/001000": 1} and s["written"] == 4


def test_resume_of_a_malformed_or_tagged_dataset_yaml_is_one_line(made, run):
    tmp, p, _ = made
    out = _copy(made, "yaml")
    meta = out / "dataset.yaml"
    for text, needle in (("config: [unclosed\n", "invalid YAML"), ("!!python/object:os.system {}\n", "invalid YAML"),
                         ("- a list\n", "no config, seed and versions")):
        meta.write_text(text)
        one_line_error(run("generate", p, "--out", out, "--resume"), str(meta), "not a dataset.yaml written by "
                        "datagen", needle)
    assert yaml.safe_load(meta.read_text()) == ["a list"]
