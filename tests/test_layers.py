"""The layering of the two packages (README, "For contributors: the modules in data-flow order"): every module
has a layer, and an import goes only to a module of the same or a lower layer; datagen imports nothing of
innovcnn (innovcnn may import any datagen module). Every import statement counts, those inside functions too,
relative ones resolved to absolute names. A new module must be placed in :data:`LAYERS` below.

Names that are not import statements are not imports: the split registry (datagen.config.splits) names its frame
makers as ``"module:function"`` strings, imported when a frame is made, so that the config layer does not import
the renderer or fusion."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("datagen", "innovcnn")

#: per package, its layers from the lowest up, each a name and its modules (relative to the package; "" is the
#: package's own __init__, a subpackage's name its __init__)
LAYERS = {
    "datagen": [
        ("errors", ["", "errors"]),
        ("core", ["geometry", "frame", "targets", "keypoints"]),
        ("bop", ["bop", "bop.format", "bop.files", "bop.png", "bop.writer", "bop.integrity", "bop.layout",
                 "bop.runlock"]),
        ("config", ["config", "config.pipeline", "config.validation", "config.splits", "config.content"]),
        ("models", ["models", "models.mesh", "models.model_files", "models.assets"]),
        ("scene", ["scene", "scene.poses", "scene.backgrounds", "scene.physics", "scene.distractors",
                   "scene.physics_scene"]),
        ("render", ["render", "render.gl", "render.egl_devices", "render.pyrender_ext", "render.lighting",
                    "render.gpu_mesh", "render.context", "render.scenes", "render.renderer",
                    "render.physics_scenes"]),
        ("fusion", ["fusion", "fusion.source", "fusion.placement", "fusion.blend", "fusion.mesh_cutouts",
                    "fusion.compose"]),
        ("run", ["run", "run.inputs", "run.shards", "run.dataset_files", "run.generate", "run.cluster"]),
        ("tools", ["tools", "tools.inspection", "tools.export", "tools.examples"]),
        ("cli", ["cli"]),
    ],
    "innovcnn": [
        ("errors", ["", "errors"]),
        ("core", ["config", "metrics", "keypoint_refit", "voting", "pnp", "fields"]),
        ("nets", ["nets", "nets.resnet", "nets.pvnet", "nets.innovation", "nets.losses", "nets.precision",
                  "nets.checkpoints", "nets.budget"]),
        ("data", ["data", "data.augment", "data.selection", "data.sources", "data.dataset"]),
        ("infer", ["infer", "infer.refine", "infer.inference"]),
        ("eval", ["eval", "eval.evaluate", "eval.report", "eval.bop_results"]),
        ("train", ["train", "train.loader", "train.steps", "train.hooks", "train.loop"]),
        ("stages", ["pipeline", "predict"]),
        ("cli", ["cli"]),
    ],
}


def layer_table() -> dict[str, tuple[str, int, str]]:
    """Module name -> (package, layer number from 1 at the bottom, layer name)."""
    table = {}
    for pkg, layers in LAYERS.items():
        for i, (name, mods) in enumerate(layers, 1):
            for m in mods:
                full = f"{pkg}.{m}" if m else pkg
                assert full not in table, f"{full} is placed twice in LAYERS"
                table[full] = (pkg, i, name)
    return table


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the two packages: dotted name -> file."""
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


def imports(name: str, source: str, is_package: bool, modules) -> list[tuple[str, int]]:
    """The project modules that module ``name`` imports (each with the line), from every import statement of
    ``source``. ``from X import y`` imports the module X.y where that is a module, else X."""
    package = name.split(".") if is_package else name.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                assert node.level <= len(package), f"{name}:{node.lineno}: relative import beyond the package"
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] not in PACKAGES:
                continue
            while t not in modules and "." in t:      # import a.b.c of a name that is no module: its module
                t = t.rsplit(".", 1)[0]
            found.append((t, node.lineno))
    return found


def violations(sources: dict[str, tuple[str, bool]]) -> list[str]:
    """The layering errors of the modules ``sources`` (name -> (source, is_package)): modules missing from
    :data:`LAYERS`, and imports that go up a layer or from datagen into innovcnn."""
    table = layer_table()
    errors = [f"{m}: not in tests/test_layers.py LAYERS (place the new module in its layer)"
              for m in sorted(sources) if m not in table]
    for mod, (src, is_package) in sorted(sources.items()):
        if mod not in table:
            continue
        pkg, i, lname = table[mod]
        for target, line in imports(mod, src, is_package, sources):
            if target not in table:
                errors.append(f"{mod}:{line} imports {target}, which is not in LAYERS")
                continue
            tpkg, j, tname = table[target]
            if pkg == "datagen" and tpkg == "innovcnn":
                errors.append(f"{mod}:{line} (datagen layer {lname}) imports {target} (innovcnn layer {tname}): "
                              f"datagen imports nothing of innovcnn")
            elif pkg == tpkg and j > i:
                errors.append(f"{mod}:{line} (layer {i} {lname}) imports {target} (layer {j} {tname}): an import "
                              f"goes only to the same or a lower layer")
    return errors


def _sources() -> dict[str, tuple[str, bool]]:
    return {m: (f.read_text(), f.name == "__init__.py") for m, f in project_modules().items()}


def test_every_module_is_placed_and_every_import_goes_down_or_across():
    sources = _sources()
    assert violations(sources) == []
    stale = sorted(set(layer_table()) - set(sources))
    assert not stale, f"LAYERS names modules that do not exist: {stale}"


def test_a_planted_upward_import_is_caught():
    """The check itself: an upward import, a relative one inside a function, datagen importing innovcnn and an
    unplaced module are each reported, naming both modules and both layers."""
    sources = _sources()
    planted = dict(sources)
    splits, is_pkg = sources["datagen.config.splits"]
    planted["datagen.config.splits"] = (splits + "\n\ndef _f():\n    from ..render.scenes import test_frame\n",
                                        is_pkg)
    planted["datagen.geometry"] = (sources["datagen.geometry"][0] + "\nimport innovcnn.metrics\n", False)
    planted["innovcnn.nets.losses"] = (sources["innovcnn.nets.losses"][0] + "\nfrom ..train import loop\n", False)
    planted["datagen.newthing"] = ("from .errors import DatagenError\n", False)
    found = violations(planted)
    assert any(e.startswith("datagen.config.splits:") and "(layer 4 config) imports datagen.render.scenes "
               "(layer 7 render)" in e for e in found), found
    assert any(e.startswith("datagen.geometry:") and "imports innovcnn.metrics" in e for e in found), found
    assert any(e.startswith("innovcnn.nets.losses:") and "(layer 3 nets) imports innovcnn.train.loop "
               "(layer 7 train)" in e for e in found), found
    assert any(e.startswith("datagen.newthing: not in") for e in found), found
    assert len(found) == 4, found
