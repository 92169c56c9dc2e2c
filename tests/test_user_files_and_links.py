"""--overwrite deletes only the files a datagen dataset has, at every depth, and keeps and names the rest;
generation never writes through a symbolic link (issue 23, items 1 and 2)."""
import json
import logging
import os
import shutil
from pathlib import Path

import pytest
from gen_fixture import OBJECTS, SMALL_CAM, file_tree, one_line_error, small_pipeline

from datagen.config.pipeline import load_pipeline
from datagen.run.generate import generate

pytestmark = pytest.mark.gl

SMALL = dict(rendered=4, test=2, objects=OBJECTS[:1], camera=SMALL_CAM, poses={"distance_mm": [250.0, 400.0]},
             generate={"workers": 1, "scene_size": 4, "shard_size": 2})
OLD = (1_000_000_000, 1_000_000_000)         # atime, mtime in s: a write through a link would change the mtime






def _entries(root: Path) -> list:
    """Every entry under ``root`` without following links: (path, kind, bytes of a regular file)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        for name in sorted(dirnames + filenames):
            p = Path(dirpath) / name
            kind = "link" if p.is_symlink() else "dir" if p.is_dir() else "file"
            out.append((p.relative_to(root).as_posix(), kind, p.read_bytes() if kind == "file" else None))
    return sorted(out)


def _outside(folder: Path) -> dict:
    """{name: (bytes, mtime_ns)} of the files of a folder outside the dataset."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("userfiles")
    p = small_pipeline(tmp, **SMALL)
    generate(load_pipeline(p), out=tmp / "ref", progress=False)
    return tmp, p


def _copy(made, name: str) -> Path:
    tmp, _ = made
    shutil.copytree(tmp / "ref", tmp / name, symlinks=True)
    return tmp / name


# ------------------------------------------------------------------------ item 1: --overwrite keeps user files

USER_FILES = ("models/mine.txt", "test/mine.txt", "test/000000/notes.md", "test/000000/rgb/mine.txt",
              "train_render/mine.txt", "train_render/001000/mask/000000_000000.png.orig",
              "val/000000/notes.md", "notes.txt")


def test_overwrite_keeps_and_names_the_user_files_inside_the_dataset_folders(made, run, caplog, tmp_path):
    tmp, p = made
    out = _copy(made, "nested")
    for rel in USER_FILES:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text(f"mine: {rel}")
    (out / "test" / "000000" / "extra").mkdir()                               # a folder of the user's
    (out / "test" / "000000" / "extra" / "data.bin").write_bytes(b"\1" * 7)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "000000.jpg").write_bytes(b"the user's photo")
    (outside / "depth.png").write_bytes(b"the user's depth")
    os.utime(outside / "000000.jpg", OLD)
    os.utime(outside / "depth.png", OLD)
    (out / "train_render" / "001000" / "shared").symlink_to(outside, target_is_directory=True)   # a user link
    depth = out / "test" / "000000" / "depth" / "000000.png"
    depth.unlink()
    depth.symlink_to(outside / "depth.png")                                   # a link at one of datagen's names
    (out / "test" / "000000" / "rgb" / "000001.jpg").write_bytes(b"junk")    # datagen's name: replaced
    before = _outside(outside)

    with caplog.at_level(logging.WARNING, logger="datagen"):
        rc, stdout, err = run("generate", p, "--out", out, "--overwrite")
    assert rc == 0, err
    for rel in USER_FILES:
        assert (out / rel).read_text() == f"mine: {rel}", rel
    assert (out / "test" / "000000" / "extra" / "data.bin").read_bytes() == b"\1" * 7
    assert (out / "train_render" / "001000" / "shared").is_symlink()
    assert _outside(outside) == before                                       # neither deleted nor written
    kept = [*USER_FILES, "test/000000/extra/", "train_render/001000/shared"]
    assert f"--overwrite kept {len(kept)} entries datagen did not write: " in caplog.text
    for rel in kept:
        assert rel in caplog.text, rel
    assert "damaged" not in caplog.text and json.loads(stdout)["repaired"] == {}
    # a folder left holding only user files stays (val/ is not made by this config)
    assert sorted(q.name for q in (out / "val").rglob("*")) == ["000000", "notes.md"]
    assert not depth.is_symlink()
    tree = file_tree(out)
    for rel in (*USER_FILES, "test/000000/extra/data.bin"):      # (rglob does not go through the link)
        tree.pop(rel)
    assert tree == file_tree(tmp / "ref")


# --------------------------------------------------------------------- item 2: never write through a link

LINKED = ("test/000000/rgb/000000.jpg", "test/000000/mask/000000_000000.png", "test/000000/scene_gt.json",
          "test/000000/scene_kpts.json", "models/obj_000001.ply", "models/models_info.json", "keypoints.json",
          "camera.json", "dataset.yaml")


def test_resume_replaces_file_links_and_never_writes_through_them(made, tmp_path, caplog):
    tmp, p = made
    out = _copy(made, "links")
    outside = tmp_path / "outside"
    outside.mkdir()
    for rel in LINKED:                       # each file moved outside and linked back: the dataset reads the same
        target = outside / rel.replace("/", "_")
        shutil.move(out / rel, target)
        os.utime(target, OLD)
        (out / rel).symlink_to(target)
    run_file = outside / "run.json"          # the run file of a dead run of another host, linked in
    run_file.write_text(json.dumps({"run_id": "old", "pid": 1, "host": "elsewhere", "started": 0}))
    os.utime(run_file, OLD)
    (out / ".datagen_run.json").symlink_to(run_file)
    before = _outside(outside)
    (out / "test" / "000000" / "depth" / "000001.png").write_bytes(b"")      # damage: its shard is made again

    with caplog.at_level(logging.WARNING, logger="datagen"):
        s = generate(load_pipeline(p), out=out, resume=True, progress=False)
    assert s["repaired"] == {"test/000000": 1} and s["written"] == 2
    assert _outside(outside) == before                                       # not one byte, not one mtime
    for rel in LINKED:
        assert not (out / rel).is_symlink() and (out / rel).is_file(), rel
    assert not os.path.lexists(out / ".datagen_run.json")
    assert file_tree(out) == file_tree(tmp / "ref")


@pytest.mark.parametrize("rel", ["test/000000/rgb", "test/000000", "test", "models"])
def test_resume_refuses_a_linked_folder_naming_it_and_writes_nothing(made, tmp_path, run, rel):
    tmp, p = made
    out = _copy(made, "dirlink_" + rel.replace("/", "_"))
    target = tmp_path / "outside"
    shutil.move(out / rel, target)
    (out / rel).symlink_to(target, target_is_directory=True)
    (out / "test" / "000000" / "depth" / "000001.png").write_bytes(b"")      # damage: resume would write there
    for q in target.rglob("*"):
        os.utime(q, OLD, follow_symlinks=False)
    outside_before = sorted((q.relative_to(target).as_posix(), q.stat().st_mtime_ns) for q in target.rglob("*"))
    before = _entries(out)
    one_line_error(run("generate", p, "--out", out, "--resume"), str(out / rel), "symbolic link")
    assert sorted((q.relative_to(target).as_posix(), q.stat().st_mtime_ns) for q in target.rglob("*")) \
        == outside_before
    assert _entries(out) == before
