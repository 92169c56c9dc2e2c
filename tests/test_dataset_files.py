"""datagen.run.dataset_files: the dataset-level files (``dataset.yaml``, ``camera.json``, ``keypoints.json``,
``models/``; docs/design.md, "Dataset layout") and the output folder's preparation for a new run, a resume or an
overwrite. A 60 x 40 x 20 mm box (8 vertices) is the object: its diameter, extent and keypoints are known."""
import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from datagen.bop import format as bop
from datagen.bop.runlock import RUN_FILE, GenerationError
from datagen.config.pipeline import PipelineConfig, from_dict
from datagen.run.dataset_files import (
    config_differences,
    prepare_output,
    read_dataset_yaml,
    refuse_linked_folders,
    resolved_config,
    write_dataset_files,
)
from datagen.run.inputs import input_digests

HALF = np.array([30.0, 20.0, 10.0])
# corner k has signs (-1)^(1 - bit) of k's bits 2, 1, 0 for x, y, z (vertex order kept in every file)
CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * HALF + [5, 0, 0]
QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def _box_ply(path: Path) -> Path:
    tris = [t for a, b, c, d in QUADS for t in ((a, b, c), (a, c, d))]
    lines = ["ply", "format ascii 1.0", "element vertex 8", "property float x", "property float y",
             "property float z", "element face 12", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{v:g}" for v in p) for p in CORNERS] + [f"3 {a} {b} {c}" for a, b, c in tris]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def cfg(tmp_path) -> PipelineConfig:
    _box_ply(tmp_path / "box.ply")
    c = from_dict(PipelineConfig, {
        "seed": 11, "output": str(tmp_path / "out"),
        "objects": [{"id": 5, "mesh": "box.ply", "units": "mm"},
                    {"id": 9, "name": "lid", "mesh": "box.ply", "units": "mm",
                     "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5, 0, 0]}]}],
        "camera": {"width": 200, "height": 160, "K": [[500.0, 0.0, 100.5], [0.0, 510.0, 80.0], [0.0, 0.0, 1.0]]},
        "keypoints": {"num_fps": 3, "include_center": True},
        "train_render": {"count": 4}, "train_fuse": {"count": 0}, "test": {"count": 2}, "val": {"count": 0}})
    c.base_dir = str(tmp_path)
    return c


def _fps_reference(pts: np.ndarray, n: int) -> np.ndarray:
    """docs/design.md, "Poses and keypoints": start from the box centre, add the vertex farthest from the set
    (ties: the lowest index), n times."""
    centre = (pts.min(0) + pts.max(0)) / 2
    d = np.linalg.norm(pts - centre, axis=1)
    out = []
    for _ in range(n):
        k = int(np.flatnonzero(d == d.max())[0])
        out.append(pts[k])
        d = np.minimum(d, np.linalg.norm(pts - pts[k], axis=1))
    return np.array(out)


def test_the_dataset_files_hold_what_they_promise(cfg):
    out = Path(cfg.output)
    prepare_output(cfg, out, resume=False, overwrite=False)
    write_dataset_files(cfg, out)
    meta = read_dataset_yaml(out)
    assert set(meta) == {"config", "seed", "versions", "objects", "inputs"}
    assert meta["config"] == resolved_config(cfg) and meta["config"]["base_dir"] == cfg.base_dir
    assert meta["config"]["camera"]["K"][0] == [500.0, 0.0, 100.5] and meta["seed"] == 11
    assert meta["versions"]["numpy"] == np.__version__ and meta["versions"]["trimesh"] == trimesh.__version__
    assert meta["objects"] == {5: "box", 9: "lid"}                 # the name, else the mesh file's stem
    assert meta["inputs"] == input_digests(cfg)
    assert sorted(meta["inputs"]) == [f"object {o} mesh {Path(cfg.base_dir) / 'box.ply'}" for o in (5, 9)]
    assert bop.load_json(out / "camera.json") == {"cx": 100.5, "cy": 80.0, "fx": 500.0, "fy": 510.0,
                                                   "depth_scale": 0.1, "width": 200, "height": 160}
    info = bop.load_json(out / "models" / "models_info.json", keys_to_int=True)
    assert set(info) == {5, 9}
    assert info[5]["diameter"] == pytest.approx(2 * np.linalg.norm(HALF))
    assert [info[5][k] for k in ("min_x", "min_y", "min_z")] == pytest.approx([-25.0, -20.0, -10.0])
    assert [info[5][k] for k in ("size_x", "size_y", "size_z")] == pytest.approx([60.0, 40.0, 20.0])
    assert "symmetries_continuous" not in info[5]
    assert info[9]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [5, 0, 0]}]
    for oid in (5, 9):
        ply = trimesh.load(out / "models" / f"obj_{oid:06d}.ply", process=False)
        assert np.allclose(ply.vertices, CORNERS)                   # mm, the file's order
    kp = bop.load_json(out / "keypoints.json", keys_to_int=True)
    assert kp[5]["units"] == "mm" and kp[5]["center"] == pytest.approx([5.0, 0.0, 0.0])
    assert np.allclose(kp[5]["fps"], _fps_reference(CORNERS, 3))
    assert np.allclose(bop.load_keypoints(out / "keypoints.json")[5][-1], [5.0, 0.0, 0.0])
    assert not list(out.rglob("*.tmp"))


def test_stray_temporaries_of_a_killed_run_are_removed_and_other_files_kept(cfg):
    out = Path(cfg.output)
    (out / "models").mkdir(parents=True)
    stray = [out / "dataset.yaml.tmp", out / "camera.json.tmp", out / "keypoints.json.tmp", out / f"{RUN_FILE}.tmp",
             out / "models" / "models_info.json.tmp", out / "models" / "obj_000005.ply.a1b2c3d4.tmp"]
    for p in stray:
        p.write_text("cut short")
    (out / "models" / "notes.tmp").write_text("the user's")
    write_dataset_files(cfg, out)
    assert [p for p in stray if p.exists()] == []
    assert (out / "models" / "notes.tmp").read_text() == "the user's"


@pytest.mark.parametrize("text,why", [
    (None, "no dataset.yaml, so this is not a dataset written by datagen"),
    ("config: {a: 1\nseed: 0\n", "not a dataset.yaml written by datagen (invalid YAML at line 2"),
    ("config: !!python/object:os.system {}\nseed: 0\nversions: {}\n", "invalid YAML at line 1"),
    ("config: {a: 1}\nseed: 0\n", "not a dataset.yaml written by datagen (no config, seed and versions)"),
    ("- 1\n- 2\n", "(no config, seed and versions)"),
])
def test_read_dataset_yaml_refuses_what_datagen_did_not_write(tmp_path, text, why):
    if text is not None:
        (tmp_path / "dataset.yaml").write_text(text)
    with pytest.raises(GenerationError) as e:
        read_dataset_yaml(tmp_path)
    msg = str(e.value)
    assert why in msg and str(tmp_path) in msg and "\n" not in msg


def test_read_dataset_yaml_names_a_file_it_cannot_read(tmp_path):
    (tmp_path / "dataset.yaml").write_bytes(b"config: \xff\xfe\n")
    with pytest.raises(GenerationError, match="dataset.yaml: cannot read it"):
        read_dataset_yaml(tmp_path)


def test_config_differences_are_the_changed_dotted_keys_less_the_run_only_ones():
    old = {"seed": 0, "output": "a", "generate": {"workers": 2, "scene_size": 4, "backend": "loky"},
           "render": {"lighting": {"ambient": [0.1, 0.2], "num_lights": [1, 2]}, "recreate_every": None},
           "pvnet": {"lr": 0.001}, "val": {"count": 3}}
    new = {"seed": 0, "output": "b", "generate": {"workers": 8, "scene_size": 5, "backend": "dask"},
           "render": {"lighting": {"ambient": [0.1, 0.3], "num_lights": [1, 2]}, "recreate_every": 50},
           "pvnet": {"lr": 0.1, "steps": 3}, "evaluate": {"alpha": 1}, "test": {"count": 1}}
    assert config_differences(old, new) == ["generate.scene_size", "render.lighting.ambient", "test.count",
                                            "val.count"]
    assert config_differences(old, old) == []


def test_prepare_output_for_a_new_run(cfg, tmp_path):
    fresh = tmp_path / "a" / "b" / "ds"
    prepare_output(cfg, fresh, resume=False, overwrite=False)
    assert fresh.is_dir()
    # what a run killed right after claiming the folder leaves counts as empty
    (fresh / RUN_FILE).write_text("{}")
    (fresh / "dataset.yaml.tmp").write_text("")
    prepare_output(cfg, fresh, resume=False, overwrite=False)
    (fresh / "x.txt").write_text("")
    with pytest.raises(GenerationError, match="not empty; pass --resume to continue it or --overwrite"):
        prepare_output(cfg, fresh, resume=False, overwrite=False)
    with pytest.raises(GenerationError, match="exclude each other"):
        prepare_output(cfg, fresh, resume=True, overwrite=True)
    (tmp_path / "file").write_text("")
    with pytest.raises(GenerationError, match="exists and is not a folder"):
        prepare_output(cfg, tmp_path / "file", resume=False, overwrite=False)
    with pytest.raises(GenerationError, match="is a file, not a folder"):
        prepare_output(cfg, tmp_path / "file" / "ds", resume=False, overwrite=False)


def test_resume_needs_the_same_config_and_inputs(cfg, caplog):
    out = Path(cfg.output)
    write_dataset_files(cfg, out)
    prepare_output(cfg, out, resume=True, overwrite=False)
    cfg.generate.workers = 7                                        # how the run is run: neutral
    cfg.pvnet = {"lr": 3.0}
    prepare_output(cfg, out, resume=True, overwrite=False)
    cfg.seed = 12
    cfg.camera.width = 201
    with pytest.raises(GenerationError, match=r"different config; keys that differ: camera.width, seed$"):
        prepare_output(cfg, out, resume=True, overwrite=False)
    cfg.seed, cfg.camera.width = 11, 200
    inputs = input_digests(cfg)
    key = next(iter(inputs))
    with pytest.raises(GenerationError, match=rf"input files changed since the dataset was made: {key} \(changed\)"):
        prepare_output(cfg, out, resume=True, overwrite=False, inputs={key: "sha256:0"})
    # a dataset.yaml of an older datagen, without input digests: resumed with a warning
    meta = read_dataset_yaml(out)
    del meta["inputs"]
    (out / "dataset.yaml").write_text(yaml.safe_dump(meta))
    with caplog.at_level(logging.WARNING, logger="datagen.run.dataset_files"):
        prepare_output(cfg, out, resume=True, overwrite=False, inputs={key: "sha256:0"})
    assert any("no input digests" in r.getMessage() for r in caplog.records)


def test_a_dataset_made_before_the_val_split_existed_resumes_with_any_val_section(cfg):
    out = Path(cfg.output)
    write_dataset_files(cfg, out)
    meta = read_dataset_yaml(out)
    del meta["config"]["val"]                                       # an older dataset.yaml
    (out / "dataset.yaml").write_text(yaml.safe_dump(meta))
    cfg.val.count = 5
    prepare_output(cfg, out, resume=True, overwrite=False)
    (out / "val").mkdir()                                           # but a val split made by another config
    with pytest.raises(GenerationError, match=r"keys that differ: val\.count$"):
        prepare_output(cfg, out, resume=True, overwrite=False)


def test_overwrite_clears_only_a_datagen_dataset_of_what_datagen_wrote(cfg, tmp_path, caplog):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "p.jpg").write_bytes(b"a user's photo")
    with pytest.raises(GenerationError, match="--overwrite refused"):
        prepare_output(cfg, foreign, resume=False, overwrite=True)
    assert (foreign / "p.jpg").read_bytes() == b"a user's photo"
    out = Path(cfg.output)
    write_dataset_files(cfg, out)
    scene = out / "train_render" / "000000"
    (scene / "rgb").mkdir(parents=True)
    (scene / "rgb" / "000000.jpg").write_bytes(b"img")
    (scene / "scene_gt.json").write_text("{}")
    (scene / "rgb" / "my_edit.jpg").write_bytes(b"the user's")
    (out / "README.txt").write_text("the user's")
    with caplog.at_level(logging.WARNING, logger="datagen.run.dataset_files"):
        prepare_output(cfg, out, resume=False, overwrite=True)
    left = sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
    assert left == ["README.txt", "train_render", "train_render/000000", "train_render/000000/rgb",
                    "train_render/000000/rgb/my_edit.jpg"]
    assert any("README.txt" in r.getMessage() and "kept 2 entries" in r.getMessage() for r in caplog.records)


def test_a_linked_dataset_folder_is_refused_before_anything_is_written(cfg, tmp_path):
    out = Path(cfg.output)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out.mkdir()
    (out / "models").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(GenerationError) as e:
        refuse_linked_folders(out)
    assert str(out / "models") in str(e.value)
    with pytest.raises(GenerationError):
        write_dataset_files(cfg, out)
    assert list(elsewhere.iterdir()) == []


def test_a_split_made_with_no_images_resumes_with_any_section_unless_another_split_reads_it(cfg):
    """A split recorded with count 0 made no byte, so its section may change on resume (the split is made
    then); the physics section is read by a physics test split too, and stays fixed while that split has images."""
    out = Path(cfg.output)
    write_dataset_files(cfg, out)                                   # val and train_physics: count 0
    cfg.val.count, cfg.val.kind = 5, "physics"
    cfg.train_physics.count, cfg.train_physics.area_mm = 3, 180.0
    prepare_output(cfg, out, resume=True, overwrite=False)          # both made fresh
    (out / "val").mkdir()                                           # a val split made by another config
    with pytest.raises(GenerationError, match=r"keys that differ: val\.count, val\.kind$"):
        prepare_output(cfg, out, resume=True, overwrite=False)
    (out / "val").rmdir()
    cfg.val.count, cfg.val.kind = 0, "occluded"
    cfg.train_physics.count, cfg.train_physics.area_mm = 0, 200.0
    cfg.test.kind = "physics"                                       # the test split's images read the section
    write_dataset_files(cfg, out)
    cfg.train_physics.count, cfg.train_physics.area_mm = 3, 250.0
    with pytest.raises(GenerationError, match=r"keys that differ: train_physics\.area_mm, train_physics\.count$"):
        prepare_output(cfg, out, resume=True, overwrite=False)
