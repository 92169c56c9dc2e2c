"""datagen.tools.examples: the shipped examples (``pipelines/``, ``assets/``) are found in the checkout or an installed
wheel's ``share/innovcnn``, load as valid pipelines whose files exist, and copy into a working folder where
``pipelines/demo.yaml`` runs as in the checkout (its paths are relative to the file)."""
import filecmp
import sys
from pathlib import Path

import pytest

from datagen.config.pipeline import load_pipeline, resolve_path
from datagen.errors import DatagenError
from datagen.models.mesh import mesh_input_files
from datagen.tools import examples
from datagen.tools.examples import copy_examples, examples_root

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "pipelines").glob("*.yaml"))


def _same_tree(a: Path, b: Path) -> bool:
    cmp = filecmp.dircmp(a, b)
    if cmp.left_only or cmp.right_only or cmp.funny_files:
        return False
    _, mismatch, errors = filecmp.cmpfiles(a, b, cmp.common_files, shallow=False)
    return not mismatch and not errors and all(_same_tree(a / d, b / d) for d in cmp.common_dirs)


def test_the_checkout_is_the_examples_root():
    assert examples_root() == ROOT
    assert {p.name for p in SHIPPED} >= {"demo.yaml", "accuracy.yaml", "linemod.yaml"}


@pytest.mark.parametrize("name", ["demo.yaml", "accuracy.yaml"])
def test_the_embedded_pipelines_load_and_name_existing_files(name):
    cfg = load_pipeline(ROOT / "pipelines" / name)
    assert [o.id for o in cfg.objects] == [1, 2, 3]
    for o in cfg.objects:
        mesh = resolve_path(cfg, o.mesh)
        assert mesh.parent == ROOT / "assets" / "objects"
        files = mesh_input_files(mesh, resolve_path(cfg, o.texture) if o.texture else None)
        # the OBJ, its material file and the texture the material names, all there
        assert [f.suffix for f in files] == [".obj", ".mtl", ".png"] and all(f.is_file() for f in files)
    assert cfg.backgrounds.source == "procedural"
    assert Path(cfg.output).parent == ROOT / "out"


def test_the_linemod_pipeline_loads_and_points_at_the_data_folder():
    """Its meshes and photos are BOP downloads (pipelines/README.md), not shipped: ``../data`` of the
    pipeline file, that is ``data/`` at the repository's root."""
    cfg = load_pipeline(ROOT / "pipelines" / "linemod.yaml")
    assert len(cfg.objects) == 13
    for o in cfg.objects:
        assert resolve_path(cfg, o.mesh) == ROOT / "data" / "lm" / "models" / f"obj_{o.id:06d}.ply"
    assert resolve_path(cfg, cfg.backgrounds.source) == ROOT / "data" / "backgrounds" / "SUN397"


def test_copy_examples_gives_a_working_copy_and_refuses_to_overwrite(tmp_path):
    dest = tmp_path / "work" / "ex"
    out = copy_examples(dest)
    assert out == [dest / "pipelines", dest / "assets"]
    assert _same_tree(ROOT / "pipelines", dest / "pipelines") and _same_tree(ROOT / "assets", dest / "assets")
    cfg = load_pipeline(dest / "pipelines" / "demo.yaml")
    for o in cfg.objects:                                   # the copy's own meshes, not the checkout's
        mesh = resolve_path(cfg, o.mesh)
        assert mesh.is_file() and mesh.is_relative_to(dest)
    assert Path(cfg.output) == dest / "out" / "demo"
    (dest / "pipelines" / "demo.yaml").write_text("# edited by the user\n")
    with pytest.raises(DatagenError) as e:
        copy_examples(dest)
    assert str(dest / "pipelines") in str(e.value) and "already exists" in str(e.value)
    assert (dest / "pipelines" / "demo.yaml").read_text() == "# edited by the user\n"
    # either folder alone is a clash, and nothing is copied beside it
    only_assets = tmp_path / "other"
    (only_assets / "assets").mkdir(parents=True)
    with pytest.raises(DatagenError, match="assets: already exists"):
        copy_examples(only_assets)
    assert sorted(p.name for p in only_assets.iterdir()) == ["assets"]


def _complete(root: Path) -> Path:
    (root / "pipelines").mkdir(parents=True)
    (root / "pipelines" / "demo.yaml").write_text("seed: 0\n")
    (root / "assets" / "objects").mkdir(parents=True)
    return root


def test_an_installed_package_finds_the_examples_under_share(tmp_path, monkeypatch):
    """A wheel installs the package into site-packages and the examples into <prefix>/share/innovcnn."""
    site = tmp_path / "site-packages" / "datagen" / "tools"
    site.mkdir(parents=True)
    monkeypatch.setattr(examples, "__file__", str(site / "examples.py"))
    prefix = tmp_path / "venv"
    monkeypatch.setattr(sys, "prefix", str(prefix))
    with pytest.raises(DatagenError) as e:
        examples_root()
    assert str(prefix / "share" / "innovcnn") in str(e.value) and "reinstall" in str(e.value)
    share = prefix / "share" / "innovcnn"
    (share / "pipelines").mkdir(parents=True)
    (share / "pipelines" / "demo.yaml").write_text("seed: 0\n")
    with pytest.raises(DatagenError):                      # no assets/objects: incomplete
        examples_root()
    (share / "assets" / "objects").mkdir(parents=True)
    assert examples_root() == share
    # a complete checkout beside the package wins over the installation
    _complete(tmp_path / "site-packages")
    assert examples_root() == tmp_path / "site-packages"
