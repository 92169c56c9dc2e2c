"""``datagen inspect`` reports what is missing against dataset.yaml and what is damaged, exits non-zero then,
decodes every file with --verify and writes its contact sheet where --out says (issue 13, item 9)."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from gen_fixture import OBJECTS, SMALL_CAM, small_pipeline

from datagen import cli
from datagen.config.pipeline import load_pipeline
from datagen.run.generate import generate

pytestmark = pytest.mark.gl

CAM = SMALL_CAM


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inspect")
    p = small_pipeline(tmp, rendered=4, test=2, objects=OBJECTS[:2], camera=CAM,
                       poses={"distance_mm": [250.0, 400.0]}, generate={"workers": 1, "scene_size": 2,
                                                                        "shard_size": 2})
    generate(load_pipeline(p), out=tmp / "ds", progress=False)
    return tmp / "ds"


@pytest.fixture
def inspect(capsys):
    def go(*args):
        rc = cli.main(["-q", "inspect", *map(str, args)])
        out, err = capsys.readouterr()
        return rc, json.loads(out) if out.strip() else None, err
    return go


def _copy(dataset: Path, tmp_path: Path) -> Path:
    shutil.copytree(dataset, tmp_path / "ds")
    return tmp_path / "ds"


def test_a_whole_dataset_passes_and_the_sheet_goes_where_out_says(dataset, inspect, tmp_path):
    rc, rep, err = inspect(dataset, "--verify", "--out", tmp_path / "sheets", "--samples", "4")
    assert rc == 0 and rep["problems"] == [] and err == "", err
    assert rep["verified"] is True and rep["expected"]["train_render"] == 4 and rep["expected"]["objects"] == [1, 2]
    assert rep["contact_sheet"] == str(tmp_path / "sheets" / "inspect.png")
    assert cv2.imread(rep["contact_sheet"]) is not None
    assert not (dataset / "inspect.png").exists()                  # the dataset is left as it is


def test_a_half_generated_dataset_is_reported_and_fails(dataset, inspect, tmp_path):
    ds = _copy(dataset, tmp_path)
    shutil.rmtree(ds / "train_render" / "002001")              # object 2's second scene never finished ...
    (ds / "train_render" / ".002001.tmp" / "rgb").mkdir(parents=True)   # ... it is still a temporary scene
    shutil.rmtree(ds / "test")                                   # and the test split was not made
    (ds / "models" / "obj_000002.ply").unlink()
    rc, rep, err = inspect(ds, "--samples", "0")
    assert rc == 1
    assert sorted(rep["problems"]) == sorted([
        "models/obj_000002.ply: missing (object 2 of dataset.yaml)",
        "train_render/.002001.tmp: unfinished scene (an interrupted run: datagen generate --resume finishes it)",
        "train_render: object 2 has 2 of 4 images",
        "test: split missing (dataset.yaml asks for 2 images)"])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "4 problem(s)" in lines[0], err


def test_damaged_files_are_found_and_verify_decodes_every_file(dataset, inspect, tmp_path):
    ds = _copy(dataset, tmp_path)
    jpg = ds / "train_render" / "001000" / "rgb" / "000001.jpg"
    jpg.write_bytes(jpg.read_bytes()[: jpg.stat().st_size // 2])                   # truncated JPEG
    (ds / "test" / "000000" / "mask" / "000000_000001.png").write_bytes(b"")       # zero-byte mask
    rc, rep, _ = inspect(ds, "--samples", "2", "--out", tmp_path)
    assert rc == 1
    assert rep["problems"] == [
        f"train_render/001000/rgb/000001.jpg: truncated ({jpg.stat().st_size} bytes, no JPEG end marker)",
        "test/000000/mask/000000_000001.png: empty (0 bytes)"]
    # a file that ends right but is not the image it should be: only decoding finds it
    bad = ds / "train_render" / "002000" / "mask_visib" / "000000_000000.png"
    ok, buf = cv2.imencode(".png", np.zeros((10, 10), np.uint8))
    bad.write_bytes(buf.tobytes())
    depth = ds / "train_render" / "001001" / "depth" / "000000.png"
    data = bytearray(depth.read_bytes())
    data[20:60] = b"\xff" * 40                                                      # corrupt header, intact end
    depth.write_bytes(bytes(data))
    rc, rep, _ = inspect(ds, "--samples", "0")
    assert rc == 1 and len(rep["problems"]) == 2 and rep["verified"] is False
    rc, rep, _ = inspect(ds, "--verify", "--samples", "0")
    assert rc == 1 and rep["verified"] is True
    assert len(rep["problems"]) == 4 and set(rep["problems"]) >= {
        "train_render/001001/depth/000000.png: does not decode",
        "train_render/002000/mask_visib/000000_000000.png: is 10x10, expected 160x120"}


def test_not_a_dataset_is_one_line(inspect, tmp_path):
    rc, rep, err = inspect(tmp_path)
    assert rc == 2 and rep is None and err.strip().endswith("not a dataset (no models/models_info.json)")
