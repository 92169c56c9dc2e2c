"""Bad input is refused up front with one line naming the file, key or value, a non-zero exit and nothing
written (issue 13, items 5, 6, 8 and 10)."""
import errno
import logging
import os
import shutil
from pathlib import Path

import pytest
from gen_fixture import OBJECTS, SMALL_CAM, one_line_error, small_pipeline

from datagen import cli
from datagen.config.pipeline import ConfigError, load_pipeline
from datagen.models.mesh import MeshError, load_mesh
from datagen.run.generate import generate

CAM = SMALL_CAM
TINY = dict(rendered=2, test=0, camera=CAM, poses={"distance_mm": [250.0, 400.0]},
            generate={"workers": 1, "scene_size": 2, "shard_size": 1})




def pipeline(tmp_path: Path, **kw) -> Path:
    args = {**TINY, **kw}
    sections = {k: v for k, v in args.items() if k not in ("rendered", "fused", "test", "objects", "val")}
    return small_pipeline(tmp_path, rendered=args["rendered"], fused=args.get("fused", 0), test=args["test"],
                          objects=args.get("objects", OBJECTS[:1]), **sections)


# ------------------------------------------------------------------------------ item 5: scene numbering


@pytest.mark.parametrize("obj_id", [1000, 4321])
def test_object_ids_from_1000_are_refused_up_front(tmp_path, run, obj_id):
    p = pipeline(tmp_path, objects=[{**OBJECTS[0], "id": obj_id}])
    one_line_error(run("generate", p, "--out", tmp_path / "o"), str(p), "'objects[0].id' is", str(obj_id), "<= 999")
    assert not (tmp_path / "o").exists()


def test_more_scenes_per_object_than_the_numbering_holds_is_refused(tmp_path):
    """scene_size 1 and 1001 images would give object 1 scene 2000, object 2's first scene."""
    p = pipeline(tmp_path, objects=OBJECTS[:2], rendered=1001, generate={"scene_size": 1, "shard_size": 1})
    with pytest.raises(ConfigError, match=r"'train_render.count' 1001 .* 1001 scenes per object.*"
                                          r"generate.scene_size to >= 2"):
        load_pipeline(p)
    load_pipeline(pipeline(tmp_path, objects=OBJECTS[:2], rendered=1000, name="ok.yaml",
                           generate={"scene_size": 1, "shard_size": 1}))


# ------------------------------------------------------------------------------ item 6: .mtl textures


def _obj_without_its_texture(tmp_path: Path) -> Path:
    src = Path(OBJECTS[0]["mesh"])
    for suffix in (".obj", ".mtl"):
        shutil.copy(src.with_suffix(suffix), tmp_path / src.with_suffix(suffix).name)
    return tmp_path / src.name


def test_a_missing_texture_named_by_the_mtl_is_an_error(tmp_path, run):
    obj = _obj_without_its_texture(tmp_path)
    png = obj.with_suffix(".png")
    with pytest.raises(MeshError, match=f"{png}: texture file not found \\(map_Kd at line \\d+ of "
                                        f"{obj.with_suffix('.mtl')}, for mesh {obj}\\)"):
        load_mesh(obj, units="mm")
    with pytest.raises(MeshError, match=f"{png}: texture file not found \\(for mesh {OBJECTS[0]['mesh']}\\)"):
        load_mesh(Path(OBJECTS[0]["mesh"]), units="mm", texture=png)          # the same for `texture:`
    p = pipeline(tmp_path, objects=[{**OBJECTS[0], "mesh": str(obj)}])
    one_line_error(run("generate", p, "--out", tmp_path / "o"), str(png), "texture file not found")
    assert not (tmp_path / "o").exists()
    # `texture:` names the image instead: the explicit one wins, no error
    m = load_mesh(obj, units="mm", texture=Path(OBJECTS[0]["mesh"]).with_suffix(".png"))
    assert m.texture is not None


def test_an_mtl_texture_outside_the_mesh_folder_is_used(tmp_path):
    """trimesh refuses texture paths that leave the mesh's folder and rendered such meshes untextured."""
    src = Path(OBJECTS[0]["mesh"])
    (tmp_path / "mesh").mkdir()
    (tmp_path / "tex").mkdir()
    shutil.copy(src, tmp_path / "mesh" / src.name)
    shutil.copy(src.with_suffix(".png"), tmp_path / "tex" / "t.png")
    mtl = src.with_suffix(".mtl").read_text().replace(f"map_Kd {src.stem}.png", "map_Kd ../tex/t.png")
    (tmp_path / "mesh" / src.with_suffix(".mtl").name).write_text(mtl)
    m = load_mesh(tmp_path / "mesh" / src.name, units="mm")
    ref = load_mesh(src, units="mm")
    assert m.texture is not None and (m.texture == ref.texture).all()


# ------------------------------------------------------------------------------- item 8: one line each


@pytest.mark.parametrize("section, needle", [
    ({"seed": -1}, "'seed' must be an integer >= 0, got -1"),
    ({"camera": {**CAM, "width": 100000}}, "'camera.width' must be in [1, 16384] pixels, got 100000"),
    ({"poses": {"distance_mm": [900.0, 500.0]}}, "'poses.distance_mm' must be [min, max] with 0 < min <= max"),
    ({"poses": {"distance_mm": [-900.0, 500.0]}}, "'poses.distance_mm' must be [min, max]"),
    ({"poses": {"min_visible_fraction": 1.5}}, "'poses.min_visible_fraction' must be in [0, 1], got 1.5"),
    ({"camera": {**CAM, "K": [[0.0, 0, 80], [0, 143.4, 60], [0, 0, 1]]}}, "'camera.K' must have focal lengths"),
    ({"render": {"lighting": {"num_lights": [1, 9]}}}, "'render.lighting.num_lights'"),
])
def test_bad_values_are_one_line_naming_file_and_key(tmp_path, run, section, needle):
    p = pipeline(tmp_path, **section)
    one_line_error(run("generate", p, "--out", tmp_path / "o"), str(p), needle)
    assert not (tmp_path / "o").exists()


def test_a_mesh_1000_times_too_large_for_its_units(tmp_path, run, caplog):
    p = pipeline(tmp_path, objects=[{**OBJECTS[0], "units": "m"}])
    with caplog.at_level(logging.WARNING, logger="datagen"):
        line = one_line_error(run("generate", p, "--out", tmp_path / "o"), "objects[0] (id 1,", OBJECTS[0]["mesh"],
                        "no pose with visible fraction", "check 'objects[0].units'")
    assert "mm across" in line
    assert "mm across (bounding-box diagonal) read with units 'm'; if the file is in mm, set units: mm" in caplog.text
    assert not (tmp_path / "o").exists()


def test_output_under_a_file_or_under_sys(tmp_path, run):
    p = pipeline(tmp_path)
    (tmp_path / "afile").write_text("x")
    one_line_error(run("generate", p, "--out", tmp_path / "afile" / "out"), "cannot create the output folder",
             f"{tmp_path / 'afile'} is a file")
    assert (tmp_path / "afile").read_text() == "x"
    if Path("/sys").is_dir() and not Path("/sys/datagen_test").exists():
        one_line_error(run("generate", p, "--out", "/sys/datagen_test/out"), "/sys/datagen_test/out: cannot create the "
                 "output folder")
        assert not Path("/sys/datagen_test").exists()


def test_read_only_output_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, run):
    """A read-only file system, simulated: every file write under the output folder fails with EROFS."""
    out = tmp_path / "ro"

    def read_only(real):
        def write(self, *a, **kw):
            if str(self).startswith(str(out)):
                raise OSError(errno.EROFS, "Read-only file system", str(self))
            return real(self, *a, **kw)
        return write

    real_open = os.open

    def os_open(path, flags, *a, **kw):       # atomic writes (datagen.bop.files) open their temporary file here
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and os.fsdecode(path).startswith(str(out)):
            raise OSError(errno.EROFS, "Read-only file system", os.fsdecode(path))
        return real_open(path, flags, *a, **kw)

    monkeypatch.setattr(Path, "write_text", read_only(Path.write_text))
    monkeypatch.setattr(Path, "write_bytes", read_only(Path.write_bytes))
    monkeypatch.setattr(os, "open", os_open)
    one_line_error(run("generate", pipeline(tmp_path), "--out", out), f"cannot write {out}", "Read-only file system")
    assert not out.exists()


def test_every_datagen_error_derives_from_one_base_that_the_cli_catches(capsys):
    import importlib

    from datagen.errors import DatagenError
    names = {"scene.backgrounds": "BackgroundError", "bop.format": "BopError", "run.cluster": "ClusterError",
             "fusion.source": "ComposeError", "config.pipeline": "ConfigError", "tools.export": "ExportError",
             "bop.runlock": "GenerationError", "tools.inspection": "InspectError", "keypoints": "KeypointError",
             "models.mesh": "MeshError", "scene.poses": "PoseSamplingError", "render.gl": "RendererError"}
    for mod, name in names.items():
        cls = getattr(importlib.import_module(f"datagen.{mod}"), name)
        assert issubclass(cls, DatagenError), name

        def fail(args, cls=cls):
            raise cls(f"{cls.__name__}: something named, and the way out\nsecond line")

        assert cli.run_cli("datagen", fail, None) == 2
        err = capsys.readouterr().err
        assert err == f"datagen: error: {cls.__name__}: something named, and the way out\n"


# --------------------------------------------------------------------------------------- item 10: smaller


def test_fused_images_without_rendered_ones_are_refused_up_front(tmp_path):
    p = pipeline(tmp_path, rendered=0, fused=4, test=2)
    with pytest.raises(ConfigError, match="'train_fuse.count' is 4 but 'train_render.count' is 0"):
        load_pipeline(p)


def test_duplicate_yaml_keys_are_refused(tmp_path):
    p = pipeline(tmp_path)
    p.write_text(p.read_text() + "seed: 7\n")
    with pytest.raises(ConfigError, match=f"{p}: line \\d+: duplicate key 'seed'"):
        load_pipeline(p)
    p.write_text("base: &b {count: 2}\ntrain_render:\n  <<: *b\n  count: 3\n" + p.read_text().replace("seed: 7\n", "")
                 .replace("train_render:\n  count: 2\n", ""))
    with pytest.raises(ConfigError, match="unknown key 'base'"):              # merges may override: no duplicate
        load_pipeline(p)


@pytest.mark.gl
def test_fused_scenes_have_no_depth_folder(tmp_path):
    p = pipeline(tmp_path, rendered=4, fused=2, test=0, train_fuse={"source_min_visib_fract": 0.0})
    out = tmp_path / "o"
    generate(load_pipeline(p), out=out, progress=False)
    fused = sorted((out / "train_fuse").iterdir())
    assert fused and all(not (s / "depth").exists() and (s / "rgb").is_dir() for s in fused)
    assert all((s / "depth").is_dir() for s in (out / "train_render").iterdir())
