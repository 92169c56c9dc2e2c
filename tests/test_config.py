"""Typed pipeline config: unknown keys, wrong types and bad values are errors naming key and file."""
import subprocess
import sys

import pytest
import yaml

from datagen.config.pipeline import ConfigError, PipelineConfig, from_dict, load_pipeline, override, to_dict
from datagen.config.validation import validate

BASE = {"objects": [{"id": 1, "mesh": "obj.ply", "units": "mm"}]}


def _write(tmp_path, data, name="p.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def test_defaults_and_round_trip(tmp_path):
    cfg = load_pipeline(_write(tmp_path, BASE))
    assert cfg.train_render.count == 10000 and cfg.train_fuse.count == 10000
    assert cfg.keypoints.num_fps == 8 and cfg.keypoints.include_center
    assert cfg.base_dir == str(tmp_path.resolve())
    again = from_dict(PipelineConfig, to_dict(cfg), "<dict>")
    assert to_dict(again) == to_dict(cfg)


@pytest.mark.parametrize("data, needle", [
    ({**BASE, "colour": 1}, "unknown key 'colour'"),
    ({**BASE, "render": {"msaa": True, "platfrom": "egl"}}, "unknown key 'render.platfrom'"),
    ({**BASE, "seed": "zero"}, "key 'seed' must be an integer"),
    ({**BASE, "render": {"msaa": "yes"}}, "key 'render.msaa' must be true or false"),
    ({**BASE, "poses": {"distance_mm": 5}}, "key 'poses.distance_mm' must be a list"),
    ({**BASE, "train_render": {"count": -3}}, "'train_render.count' must be >= 0"),
    ({**BASE, "backgrounds": {"procedural_pool": -1}}, "'backgrounds.procedural_pool' must be >= 0"),
    ({"objects": [{"id": 1}]}, "missing required key 'objects[0].mesh'"),
    ({**BASE, "objects": [{"id": 1, "mesh": "a.ply", "units": "cm"}]}, "'objects[0].units' must be 'mm' or 'm'"),
    ({**BASE, "generate": {"backend": "ray"}}, "'generate.backend' must be one of loky, dask, got 'ray'"),
])
def test_bad_config_names_key_and_file(tmp_path, data, needle):
    p = _write(tmp_path, data)
    with pytest.raises(ConfigError) as e:
        load_pipeline(p)
    msg = str(e.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


def test_invalid_yaml_and_missing_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("objects: [\n  - {id: 1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_pipeline(p)
    with pytest.raises(ConfigError, match="not found"):
        load_pipeline(tmp_path / "nope.yaml")


def test_override_applies_flags_and_skips_none(tmp_path):
    cfg = load_pipeline(_write(tmp_path, BASE))
    override(cfg, **{"seed": 7, "train_fuse.count": 5, "generate.workers": None})
    assert cfg.seed == 7 and cfg.train_fuse.count == 5 and cfg.generate.workers == 2
    cfg.train_render.count = -1
    with pytest.raises(ConfigError, match="train_render.count"):
        validate(cfg, "flags")


def test_cli_unknown_key_one_line_nonzero(tmp_path):
    p = _write(tmp_path, {**BASE, "bogus": 1})
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "generate", str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "unknown key 'bogus'" in lines[0], r.stderr
    assert not (tmp_path / "o").exists()


def test_cli_negative_count_flag(tmp_path):
    p = _write(tmp_path, BASE)
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "generate", str(p), "--rendered", "-5"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "must be >= 0" in r.stderr


def test_lighting_ranges_are_checked_when_the_pipeline_loads(tmp_path):
    """The lighting and material ranges fail at load time, naming the file and the whole key (not per image
    in a worker); one range check serves every [min, max] setting."""
    import pytest
    from gen_fixture import small_pipeline

    from datagen.config.pipeline import ConfigError, check_range, load_pipeline
    p = small_pipeline(tmp_path, render={"lighting": {"num_lights": [1, 2.5]}})
    with pytest.raises(ConfigError, match=rf"^{p}: 'render.lighting.num_lights' must be \[min, max\] of whole "
                                          r"numbers with 0 <= min <= max <= 4, got \[1, 2.5\]$"):
        load_pipeline(p)
    q = small_pipeline(tmp_path, name="q.yaml", render={"material": {"roughness": [0.5, 1.5]}})
    with pytest.raises(ConfigError, match=rf"^{q}: 'render.material.roughness' must be \[min, max\]"):
        load_pipeline(q)
    assert check_range([1, 3], "k", 0, 4, integer=True) == (1.0, 3.0)
    with pytest.raises(ConfigError, match="'k' must be"):
        check_range([3, 1], "k")


def test_choices_are_typed_and_named_at_load(tmp_path):
    """A choice setting (Literal-typed) outside its values fails in the typed loader, naming file and key."""
    import pytest
    from gen_fixture import small_pipeline

    from innovcnn.config import load_sections
    p = small_pipeline(tmp_path, pvnet={"loss_norm": "pixel"})
    with pytest.raises(ConfigError, match=rf"^{p}: 'pvnet.loss_norm' must be one of image, batch, got 'pixel'$"):
        load_sections(load_pipeline(p), str(p))
    q = small_pipeline(tmp_path, name="q.yaml", poses={"sampler": "grid"})
    with pytest.raises(ConfigError, match=rf"^{q}: 'poses.sampler' must be one of sphere, scene_gt, got 'grid'$"):
        load_pipeline(q)
