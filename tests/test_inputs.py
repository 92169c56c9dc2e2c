"""datagen.run.inputs: content digests of a dataset's input files (what ``--resume`` compares): a file's digest is
the sha256 of its bytes (not its name's timestamps), a photo folder's is its listing (relative path and size
of every file, sorted), and :func:`input_differences` names what changed, went or came."""
import hashlib
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.config.pipeline import PipelineConfig, from_dict
from datagen.run.inputs import input_differences, input_digests

OBJ = """mtllib box.mtl
usemtl skin
v 0 0 0
v 10 0 0
v 0 10 0
v 0 0 10
vt 0 0
vt 1 0
vt 0 1
f 1/1 2/2 3/3
f 1/1 2/2 4/3
"""


def _sha(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def inputs(tmp_path):
    """An OBJ with a material and a texture bigger than one read block (1 MiB), a PLY, and a pipeline file's
    folder; the paths are relative to it, as in a pipeline."""
    d = tmp_path / "inputs"
    (d / "meshes").mkdir(parents=True)
    (d / "meshes" / "box.obj").write_text(OBJ)
    (d / "meshes" / "box.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
    rng = np.random.default_rng(0)
    (d / "meshes" / "skin.png").write_bytes(rng.integers(0, 256, 3 << 19, dtype=np.uint8).tobytes())  # 1.5 MiB
    (d / "meshes" / "tri.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                                          "property float y\nproperty float z\nelement face 1\n"
                                          "property list uchar int vertex_indices\nend_header\n"
                                          "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return d


def _cfg(base: Path, **sections) -> PipelineConfig:
    d = {"objects": [{"id": 3, "mesh": "meshes/box.obj", "units": "mm"},
                     {"id": 7, "mesh": "meshes/tri.ply", "units": "mm"}], **sections}
    cfg = from_dict(PipelineConfig, d)
    cfg.base_dir = str(base)
    return cfg


def test_every_mesh_file_is_digested_by_its_bytes_and_named_by_what_it_is(inputs):
    m = inputs / "meshes"
    assert input_digests(_cfg(inputs)) == {
        f"object 3 mesh {m / 'box.obj'}": _sha(m / "box.obj"),
        f"object 3 material {m / 'box.mtl'}": _sha(m / "box.mtl"),
        f"object 3 texture {m / 'skin.png'}": _sha(m / "skin.png"),
        f"object 7 mesh {m / 'tri.ply'}": _sha(m / "tri.ply")}
    # a texture given in the pipeline (texture:) counts as the object's texture
    (inputs / "other.jpg").write_bytes(b"\xff\xd8 a texture \xff\xd9")
    cfg = _cfg(inputs)
    cfg.objects[1].texture = "other.jpg"
    got = input_digests(cfg)
    assert got[f"object 7 texture {inputs / 'other.jpg'}"] == _sha(inputs / "other.jpg") and len(got) == 5


def test_a_changed_byte_changes_its_digest_and_a_new_mtime_does_not(inputs):
    m = inputs / "meshes"
    cfg = _cfg(inputs)
    before = input_digests(cfg)
    for f in m.iterdir():
        os.utime(f, (1_000_000_000, 1_000_000_000))                   # touched (a copy, a checkout)
    assert input_digests(cfg) == before
    obj = m / "box.obj"
    obj.write_text(OBJ.replace("v 10 0 0", "v 11 0 0"))                # one byte of one vertex
    after = input_digests(cfg)
    assert input_differences(before, after) == [f"object 3 mesh {obj} (changed)"]
    tex = m / "skin.png"
    data = bytearray(tex.read_bytes())
    data[-1] ^= 1                                                      # the last byte, past the first block
    tex.write_bytes(bytes(data))
    assert input_differences(after, input_digests(cfg)) == [f"object 3 texture {tex} (changed)"]


def _photo(path: Path, value: int, size=(12, 16)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((*size, 3), value, np.uint8))


def _listing(folder: Path, names: list) -> str:
    h = hashlib.sha256()
    for n in names:
        h.update(f"{n}\t{(folder / n).stat().st_size}\n".encode())
    return f"sha256:{h.hexdigest()} ({len(names)} files)"


def test_photo_folders_are_digested_by_their_listing(inputs):
    photos, held_out = inputs / "photos", inputs / "held_out"
    _photo(photos / "z.png", 10)
    _photo(photos / "sub" / "b.jpg", 20)
    _photo(photos / "a.PNG", 30)
    (photos / "notes.txt").write_text("not a photo")
    _photo(held_out / "t.png", 40)
    cfg = _cfg(inputs, backgrounds={"source": "photos", "test_source": "held_out"})
    got = {k: v for k, v in input_digests(cfg).items() if k.startswith("backgrounds")}
    assert got == {f"backgrounds.source {photos}": _listing(photos, ["a.PNG", "sub/b.jpg", "z.png"]),
                   f"backgrounds.test_source {held_out}": _listing(held_out, ["t.png"])}
    # other bytes of the same size: the listing is of names and sizes, so it does not change (documented)
    z = photos / "z.png"
    data = bytearray(z.read_bytes())
    data[len(data) // 2] ^= 0xFF
    z.write_bytes(bytes(data))
    assert input_digests(cfg)[f"backgrounds.source {photos}"] == got[f"backgrounds.source {photos}"]
    _photo(photos / "z.png", 10, size=(13, 16))                            # another size: changed
    assert input_digests(cfg)[f"backgrounds.source {photos}"] == _listing(photos, ["a.PNG", "sub/b.jpg", "z.png"]) \
        != got[f"backgrounds.source {photos}"]
    (photos / "sub" / "b.jpg").rename(photos / "sub" / "c.jpg")           # renamed: changed
    new = input_digests(cfg)[f"backgrounds.source {photos}"]
    assert new == _listing(photos, ["a.PNG", "sub/c.jpg", "z.png"]) != got[f"backgrounds.source {photos}"]
    assert not [k for k in input_digests(_cfg(inputs)) if k.startswith("backgrounds")]     # procedural: none


def test_pose_file_and_fusion_source_split(inputs):
    gt = inputs / "poses" / "scene_gt.json"
    gt.parent.mkdir()
    gt.write_text('{"0": []}')
    split = inputs / "real" / "train"
    (split / "000000" / "rgb").mkdir(parents=True)
    (split / "000000" / "rgb" / "000000.png").write_bytes(b"12345")
    (split / "000000" / "scene_gt.json").write_text("{}")
    cfg = _cfg(inputs, poses={"sampler": "scene_gt", "scene_gt": "poses/scene_gt.json"},
               train_fuse={"count": 5, "source": "real/train"})
    got = input_digests(cfg)
    assert got[f"poses.scene_gt {gt}"] == _sha(gt)
    assert got[f"train_fuse.source {split}"] == _listing(split, ["000000/rgb/000000.png", "000000/scene_gt.json"])
    # no fused images, or fusing from the dataset's own rendered split: no fusion input
    for fuse in ({"count": 0, "source": "real/train"}, {"count": 5, "source": "train_render"}):
        assert not [k for k in input_digests(_cfg(inputs, train_fuse=fuse)) if k.startswith("train_fuse")]
    # the sphere sampler reads no pose file, even when one is named
    assert not [k for k in input_digests(_cfg(inputs, poses={"scene_gt": "poses/scene_gt.json"}))
                if k.startswith("poses")]


def test_input_differences_lists_changed_gone_and_new_in_that_order():
    old = {"a": "sha256:1", "b": "sha256:2", "c": "sha256:3", "d": "sha256:4"}
    new = {"e": "sha256:5", "c": "sha256:30", "a": "sha256:1", "f": "sha256:6"}
    assert input_differences(old, new) == ["c (changed)", "b (gone)", "d (gone)", "e (new)", "f (new)"]
    assert input_differences(old, dict(old)) == []
