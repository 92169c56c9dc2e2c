"""A finished or interrupted run is reused only with the settings and data it was trained with; --restart trains
again; a truncated checkpoint names the file and the way out; ablation variant names cannot leave the runs
folder."""
import pytest
import yaml
from bop_fixture import write_tiny_bop

from datagen.config.pipeline import ConfigError, load_pipeline
from innovcnn.cli import main as innovcnn_main
from innovcnn.nets.checkpoints import load_checkpoint
from innovcnn.pipeline import ablation_stage


@pytest.fixture()
def setup(tmp_path):
    data = write_tiny_bop(tmp_path / "data", n_images=8, split="train_render", seed=1)
    (data / "dataset.yaml").write_text("seed: 1\nversions: {torch: '2.13'}\n")

    def pipeline(**pvnet):
        p = tmp_path / "p.yaml"
        p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                     "pvnet": {"max_steps": 2, "batch_size": 4, "height": 32, "width": 48,
                                               "net_width": 0.25, "num_workers": 0, "val_every": 0,
                                               "splits": ["train_render"], **pvnet}}))
        return p
    return data, tmp_path / "runs", pipeline


def _train(p, runs, *extra):
    return innovcnn_main(["-q", "train", str(p), "--model", "pvnet", "--out", str(runs), *extra])


def test_changed_settings_are_refused_then_restart_trains(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0
    assert _train(pipeline(num_workers=0, log_every=5), runs) == 0        # run-neutral keys: reused
    assert _train(pipeline(max_steps=3, width=64), runs) != 0
    err = capsys.readouterr().err
    assert "max_steps 2 -> 3" in err and "width 48 -> 64" in err and "--restart" in err
    assert len(err.strip().splitlines()) == 1
    assert load_checkpoint(runs / "pvnet" / "obj_000001" / "checkpoint.pt")["meta"]["step"] == 2
    assert _train(pipeline(max_steps=3, width=64), runs, "--restart") == 0
    assert load_checkpoint(runs / "pvnet" / "obj_000001" / "checkpoint.pt")["meta"]["step"] == 3


def test_changed_data_is_refused(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0
    (data / "dataset.yaml").write_text("seed: 1\nversions: {torch: '2.14'}\n")   # other packages: same data
    assert _train(pipeline(), runs) == 0
    (data / "dataset.yaml").write_text("seed: 2\nversions: {torch: '2.14'}\n")
    assert _train(pipeline(), runs) != 0
    assert "the data" in capsys.readouterr().err


def test_changed_data_of_another_training_source_is_refused(setup, tmp_path, capsys):
    """A source in another dataset (train_sources with a root) is part of the run's data: its dataset.yaml's
    digest is recorded and a change refuses the run, naming the source."""
    data, runs, pipeline = setup
    other = write_tiny_bop(tmp_path / "other", n_images=8, split="train_render", seed=2)
    (other / "dataset.yaml").write_text("seed: 5\nversions: {torch: '2.13'}\n")
    sources = [{"split": "train_render"}, {"root": str(other), "split": "train_render"}]
    assert _train(pipeline(train_sources=sources), runs) == 0
    (other / "dataset.yaml").write_text("seed: 5\nversions: {torch: '2.14'}\n")   # other packages: same data
    assert _train(pipeline(train_sources=sources), runs) == 0
    (other / "dataset.yaml").write_text("seed: 6\nversions: {torch: '2.14'}\n")
    assert _train(pipeline(train_sources=sources), runs) != 0
    err = capsys.readouterr().err
    assert f"the data of train_sources[1] ({other}/dataset.yaml changed)" in err and len(err.strip().splitlines()) == 1


def test_resume_with_other_settings_and_truncated_checkpoint(setup, capsys):
    data, runs, pipeline = setup
    assert _train(pipeline(), runs) == 0
    (runs / "pvnet" / "obj_000001" / "done.json").unlink()             # as if interrupted
    ck = runs / "pvnet" / "obj_000001" / "checkpoint.pt"
    assert _train(pipeline(lr=0.01), runs, "--resume") != 0
    assert "cannot resume with other settings (lr" in capsys.readouterr().err
    ck.write_bytes(ck.read_bytes()[:100])                                # truncated
    assert _train(pipeline(), runs, "--resume") != 0
    err = capsys.readouterr().err
    assert str(ck) in err and "--restart" in err
    assert _train(pipeline(), runs, "--restart") == 0
    assert _train(pipeline(), runs, "--restart", "--resume") != 0


@pytest.mark.parametrize("name", ["../x", "/abs", "a/b", ".."])
def test_ablation_variant_names_stay_inside(setup, tmp_path, name):
    data, runs, pipeline = setup
    p = tmp_path / "abl.yaml"
    p.write_text(yaml.safe_dump({"output": str(data), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "ablation": {name: {"T": 1}}}))
    with pytest.raises(ConfigError, match="variant name"):
        ablation_stage(load_pipeline(p), data, runs)
    assert not (tmp_path / "x").exists()


def test_section_value_errors_name_the_file_and_key(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"output": str(tmp_path / "o"), "objects": [{"id": 1, "mesh": "unused.ply"}],
                                 "pvnet": {"augment": {"scale": [2, 1]}}}))
    assert innovcnn_main(["-q", "train", str(p), "--model", "pvnet"]) != 0
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(p) in err and "pvnet.augment.scale" in err


def test_one_error_base_class():
    from innovcnn.data.dataset import DatasetError
    from innovcnn.errors import EvaluationError, InnovcnnError, TrainError
    from innovcnn.eval.bop_results import BopResultsError
    from innovcnn.metrics import UnitsError
    from innovcnn.nets.resnet import WeightsUnavailable
    from innovcnn.pnp import PnPError
    for cls in (BopResultsError, DatasetError, EvaluationError, UnitsError, WeightsUnavailable, PnPError, TrainError):
        assert issubclass(cls, InnovcnnError) and issubclass(cls, ValueError), cls


def test_the_data_digest_ignores_the_training_sections(tmp_path):
    """dataset.yaml records the whole pipeline; a generation run again with other training settings rewrites
    it. Its digest (what a finished run is matched on) must follow the images, not the pvnet/innov sections."""
    from innovcnn.nets.checkpoints import data_digest

    def digest(**config):
        (tmp_path / "dataset.yaml").write_text(yaml.safe_dump({"seed": 1, "inputs": {"a": "x"}, "config": config}))
        return data_digest(tmp_path)
    base = digest(poses={"distance_mm": [300, 400]}, pvnet={"max_steps": 9000}, output="/a")
    assert digest(poses={"distance_mm": [300, 400]}, pvnet={"max_steps": 5000}, output="/b") == base
    assert digest(poses={"distance_mm": [300, 400]}, innov={"T": 3}, generate={"workers": 8}) == base
    assert digest(poses={"distance_mm": [300, 500]}, pvnet={"max_steps": 9000}) != base
    assert digest(poses={"distance_mm": [300, 400]}, generate={"jpeg_quality": 80}) != base


def _older_datagen_config() -> tuple[dict, dict]:
    """(the config a newer datagen writes into dataset.yaml, the same dataset's config as an older datagen wrote
    it: without the keys of ADDED_KEYS and without the physics split's section)."""
    import copy

    from datagen.config.pipeline import PipelineConfig, to_dict
    new = to_dict(PipelineConfig(objects=[]))
    new["train_render"]["count"], new["test"]["count"] = 50, 10
    old = copy.deepcopy(new)
    del old["test"]["kind"], old["val"]["kind"], old["train_fuse"]["mesh_distractors"], old["train_physics"]
    return new, old


def test_a_dataset_rewritten_by_a_newer_datagen_keeps_its_digest(tmp_path):
    """A dataset resumed by a newer datagen gets the keys added since at their defaults (and the sections of
    splits added since) in its dataset.yaml; its images are the same, so is its digest. A key away from its
    default, or a split that makes images, is other data."""
    from innovcnn.nets.checkpoints import data_digest

    def digest(config):
        (tmp_path / "dataset.yaml").write_text(yaml.safe_dump({"seed": 1, "inputs": {"a": "x"}, "config": config}))
        return data_digest(tmp_path)
    new, old = _older_datagen_config()
    assert digest(new) == digest(old)
    changed = [("train_fuse", "mesh_distractors", {**new["train_fuse"]["mesh_distractors"], "count": [1, 2]}),
               ("test", "kind", "physics"), ("train_physics", "count", 25)]
    for section, key, value in changed:
        assert digest({**new, section: {**new[section], key: value}}) != digest(old), (section, key)
    # the physics section is read by a physics test split even where train_physics itself makes no images, and
    # not by one with no images
    physics_test = {**new, "test": {**new["test"], "kind": "physics"}}
    assert digest({**physics_test, "train_physics": {**new["train_physics"], "views": 7}}) != digest(physics_test)
    empty_test = {**physics_test, "test": {**physics_test["test"], "count": 0}}
    assert digest({**empty_test, "train_physics": {**new["train_physics"], "views": 7}}) == digest(empty_test)
    # and by nothing when no split makes physics scenes
    assert digest({**new, "train_physics": {**new["train_physics"], "views": 7}}) == digest(new)


def test_runs_stay_valid_after_a_newer_datagen_rewrites_dataset_yaml(setup, capsys):
    """The run trained on the older dataset.yaml is reused after the rewrite (and was refused before the fix:
    its digest was taken of the file as it was); a run recorded with the earlier digest is reused too."""
    data, runs, pipeline = setup
    new, old = _older_datagen_config()
    (data / "dataset.yaml").write_text(yaml.safe_dump({"seed": 1, "config": old}))
    assert _train(pipeline(), runs) == 0
    (data / "dataset.yaml").write_text(yaml.safe_dump({"seed": 1, "config": new}))
    assert _train(pipeline(), runs) == 0, capsys.readouterr().err
    cfg_file = runs / "pvnet" / "obj_000001" / "config.yaml"
    from innovcnn.nets.checkpoints import data_digest
    rec = yaml.safe_load(cfg_file.read_text())
    cfg_file.write_text(yaml.safe_dump({**rec, "data_digest": data_digest(data, legacy=True)}))
    assert _train(pipeline(), runs) == 0, capsys.readouterr().err
    (data / "dataset.yaml").write_text(yaml.safe_dump({"seed": 1, "config": {**new, "train_physics": {
        **new["train_physics"], "count": 25}}}))
    assert _train(pipeline(), runs) != 0
    assert "the data" in capsys.readouterr().err
