"""datagen.bop.integrity: is a finished scene whole? The cheap check (exists, not empty, ends as its format ends) and
the decoding check (decodes to the camera's size, the right kind of image), on a tiny scene written by
``bop_fixture.write_tiny_bop`` (no rendering)."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from bop_fixture import write_tiny_bop

from datagen.bop.integrity import SceneCheck, check_scene, file_problem, image_files
from datagen.config.splits import SPLITS

H, W = 48, 64


@pytest.fixture
def scene(tmp_path) -> Path:
    """One scene of 3 images x 2 instances (jpg rgb, png masks, no depth)."""
    root = write_tiny_bop(tmp_path / "ds", n_images=3, size=(H, W), obj_ids=(1, 2), distance_mm=(900.0, 1000.0))
    return root / "train_render" / "000000"


def _png(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)
    return path


def test_image_files_are_the_bop_names_in_order(tmp_path):
    s = tmp_path / "000007"
    assert image_files(s, 12, 2, depth=True) == [
        s / "rgb/000012.jpg", s / "depth/000012.png",
        s / "mask/000012_000000.png", s / "mask_visib/000012_000000.png",
        s / "mask/000012_000001.png", s / "mask_visib/000012_000001.png"]
    assert image_files(s, 0, 0, depth=False) == [s / "rgb/000000.jpg"]
    assert [name for name, split in SPLITS.items() if not split.depth] == ["train_fuse"]


def test_a_good_scene_passes_both_checks(scene):
    for decode in (False, True):
        res = check_scene(scene, depth=False, decode=decode, size=(W, H))
        assert isinstance(res, SceneCheck) and res.ok and res.problems() == []
        assert res.n_images == 3 and res.instances == {0: 2, 1: 2, 2: 2}


def test_cut_empty_and_missing_files_are_found_without_decoding(scene):
    rgb1 = scene / "rgb/000001.jpg"
    data = rgb1.read_bytes()
    rgb1.write_bytes(data[:-10])                                   # a copy cut short
    (scene / "mask/000000_000001.png").write_bytes(b"")           # a full disk
    (scene / "mask_visib/000002_000000.png").unlink()             # a kill before the write
    mask = scene / "mask_visib/000000_000000.png"
    mask.write_bytes(mask.read_bytes()[:-5])
    res = check_scene(scene, depth=False, root=scene.parents[1])
    assert not res.ok and res.n_images == 3 and res.scene_problems == []
    assert res.images == {
        0: [f"train_render/000000/mask_visib/000000_000000.png: truncated ({mask.stat().st_size} bytes, "
            f"no PNG end chunk)",
            "train_render/000000/mask/000000_000001.png: empty (0 bytes)"],
        1: [f"train_render/000000/rgb/000001.jpg: truncated ({len(data) - 10} bytes, no JPEG end marker)"],
        2: ["train_render/000000/mask_visib/000002_000000.png: missing"]}
    assert res.problems() == res.images[0] + res.images[1] + res.images[2]
    # without root the problems name the absolute paths
    assert check_scene(scene, depth=False).images[2] == [f"{scene / 'mask_visib/000002_000000.png'}: missing"]


def test_the_scene_json_files(scene):
    (scene / "scene_kpts.json").unlink()
    cam = scene / "scene_camera.json"
    cam.write_text(cam.read_text().replace('"2"', '"5"'))         # lists images 0, 1, 5
    res = check_scene(scene, depth=False, root=scene)
    assert res.scene_problems == ["scene_kpts.json: missing",
                                  "scene_camera.json: lists other images than scene_gt.json"]
    assert res.images == {} and res.n_images == 3 and not res.ok
    (scene / "scene_gt_info.json").write_text("[1, 2]")            # JSON, but not a mapping of images
    (scene / "scene_gt.json").write_text('{"0": [')                # cut short: nothing else can be checked
    res = check_scene(scene, depth=False, root=scene)
    assert [p.split(":")[0] for p in res.scene_problems] == ["scene_gt.json", "scene_gt_info.json",
                                                             "scene_kpts.json"]
    assert "unreadable" in res.scene_problems[0] and "unreadable (not a mapping)" in res.scene_problems[1]
    assert res.n_images is None and res.images == {}


def test_depth_files_are_required_where_the_split_has_depth(scene):
    res = check_scene(scene, depth=True, root=scene)
    assert res.images == {i: [f"depth/{i:06d}.png: missing"] for i in range(3)}
    for i in range(3):
        _png(scene / f"depth/{i:06d}.png", np.full((H, W), 9000, np.uint16))
    assert check_scene(scene, depth=True, decode=True, size=(W, H)).ok
    _png(scene / "depth/000001.png", np.full((H, W), 90, np.uint8))              # 8-bit: not a depth image
    res = check_scene(scene, depth=True, decode=True, size=(W, H), root=scene)
    assert res.images == {1: [f"depth/000001.png: is not a 16-bit one-channel depth image (uint8, shape {(H, W)})"]}
    assert check_scene(scene, depth=True).ok                                      # the cheap check cannot tell


def test_file_problem_when_decoding(tmp_path):
    good = _png(tmp_path / "mask" / "a.png", np.zeros((H, W), np.uint8))
    assert file_problem(good) is None and file_problem(good, decode=True, size=(W, H)) is None
    assert file_problem(good, decode=True, size=(W + 1, H)) == f"is {W}x{H}, expected {W + 1}x{H}"
    # whole by the cheap check (right start, right end) but not an image
    bad = tmp_path / "rgb" / "b.jpg"
    bad.parent.mkdir()
    bad.write_bytes(b"\xff\xd8" + bytes(range(256)) * 4 + b"\xff\xd9")
    assert file_problem(bad) is None and file_problem(bad, decode=True) == "does not decode"
    png_end = b"\x00\x00\x00\x00IEND\xaeB`\x82"
    junk = tmp_path / "mask" / "c.png"
    junk.write_bytes(b"not a png at all" + png_end)
    assert file_problem(junk) is None and file_problem(junk, decode=True) == "does not decode"
    grey = _png(tmp_path / "rgb" / "grey.png", np.zeros((H, W), np.uint8))
    assert file_problem(grey, decode=True) == f"is not a colour image (shape {(H, W)})"
    colour_mask = _png(tmp_path / "mask_visib" / "d.png", np.zeros((H, W, 3), np.uint8))
    assert file_problem(colour_mask, decode=True) == f"is not a one-channel mask (shape {(H, W, 3)})"
    assert file_problem(tmp_path / "nope.png") == "missing"
    folder = tmp_path / "dir.png"
    folder.mkdir()
    assert file_problem(folder).startswith("unreadable")
