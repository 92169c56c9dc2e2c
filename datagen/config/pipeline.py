"""Typed pipeline configuration: YAML (``yaml.safe_load``) into dataclasses.

Unknown keys and wrong types are errors naming the key and the file. CLI flags are applied with
:func:`override`. :func:`to_dict` gives the resolved settings written into ``dataset.yaml``.

The pipeline file has datagen's sections (below) and innovcnn's (``pvnet``, ``innov``, ``evaluate``),
which innovcnn parses with the same :func:`from_dict`; datagen keeps them as plain mappings.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from ..errors import DatagenError

__all__ = [
    "ConfigError", "from_dict", "to_dict", "load_pipeline", "override", "PipelineConfig", "ObjectConfig",
    "CameraConfig", "KeypointConfig", "RenderConfig", "LightingConfig", "MaterialConfig", "PoseConfig",
    "BackgroundConfig", "SplitConfig", "TestSplitConfig", "FuseConfig", "GenerateConfig", "PhysicsConfig",
    "BinConfig", "DistractorConfig", "MeshDistractorConfig", "ViewConfig", "RestConfig", "LINEMOD_K",
]

LINEMOD_K = [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]


class ConfigError(DatagenError, ValueError):
    """A configuration value is missing, unknown or of the wrong type. The message names key and file."""


#: largest image side the renderer draws: checked at load (datagen.config.validation), datagen.render.renderer
#: relies on it
MAX_IMAGE_SIDE = 16384


# ----------------------------------------------------------------------------------------------- sections


@dataclass
class CameraConfig:
    width: int = 640
    height: int = 480
    K: list = field(default_factory=lambda: [list(r) for r in LINEMOD_K])  # 3x3, pixels


@dataclass
class ObjectConfig:
    id: int
    mesh: str                          # path, relative to the pipeline file
    name: str = ""
    units: str | None = None        # "mm" or "m"; None: guessed from the size, with a warning
    texture: str | None = None      # texture image for an OBJ whose .mtl names none
    symmetries_discrete: list = field(default_factory=list)    # BOP: list of 16-float 4x4 (mm)
    symmetries_continuous: list = field(default_factory=list)  # BOP: [{"axis": [..], "offset": [..]}]


@dataclass
class KeypointConfig:
    num_fps: int = 8
    include_center: bool = True


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


def check_range(value, key: str, lo: float = -math.inf, hi: float = math.inf, strict_lo: bool = False,
                integer: bool = False, where: str | None = None, error: type | None = None) -> tuple[float, float]:
    """``value`` as a (min, max) pair of floats after checking it is a list of two finite numbers with
    lo <= min (lo < min with ``strict_lo``) <= max <= hi, whole numbers with ``integer``; otherwise raises
    ``error`` (default :class:`ConfigError`) naming ``key`` (and the file ``where``). The one range check of
    the pipeline's [min, max] settings."""
    ok = isinstance(value, (list, tuple)) and len(value) == 2 and all(_number(v) for v in value)
    if ok:
        a, b = value
        ok = (a > lo if strict_lo else a >= lo) and a <= b <= hi and (not integer or (int(a) == a and int(b) == b))
    if not ok:
        bound = f"{lo:g} < min" if strict_lo else f"{lo:g} <= min"
        kind = " of whole numbers" if integer else ""
        raise (error or ConfigError)(f"{where + ': ' if where else ''}'{key}' must be [min, max]{kind} with "
                                     f"{bound} <= max <= {hi:g}, got {value!r}")
    return float(value[0]), float(value[1])


@dataclass
class LightingConfig:
    ambient: list = field(default_factory=lambda: [0.15, 0.5])           # range, 0..1
    num_lights: list = field(default_factory=lambda: [1, 4])             # inclusive range
    intensity: list = field(default_factory=lambda: [1.5, 5.0])          # directional, W/m^2
    point_intensity: list = field(default_factory=lambda: [2.0, 12.0])   # point lights, W (scaled by distance^2)
    temperature_k: list = field(default_factory=lambda: [3000.0, 9000.0])
    point_fraction: float = 0.5                                          # chance a light is a point light

    def __post_init__(self):           # checked when built (from a file: naming it), not per image
        check_range(self.ambient, "render.lighting.ambient", 0.0, 1.0, error=ValueError)
        check_range(self.num_lights, "render.lighting.num_lights", 0, 4, integer=True,   # pyrender: 4 of a kind
                    error=ValueError)
        check_range(self.intensity, "render.lighting.intensity", 0.0, error=ValueError)
        check_range(self.point_intensity, "render.lighting.point_intensity", 0.0, error=ValueError)
        check_range(self.temperature_k, "render.lighting.temperature_k", 1000.0, 40000.0, error=ValueError)
        if not _number(self.point_fraction) or not 0.0 <= self.point_fraction <= 1.0:
            raise ValueError(f"'render.lighting.point_fraction' must be in [0, 1], got {self.point_fraction!r}")


@dataclass
class MaterialConfig:
    metallic: list = field(default_factory=lambda: [0.0, 0.2])
    roughness: list = field(default_factory=lambda: [0.4, 1.0])
    color_gain: list = field(default_factory=lambda: [0.8, 1.2])        # multiplies base colour

    def __post_init__(self):
        check_range(self.metallic, "render.material.metallic", 0.0, 1.0, error=ValueError)
        check_range(self.roughness, "render.material.roughness", 0.0, 1.0, error=ValueError)
        check_range(self.color_gain, "render.material.color_gain", 0.0, error=ValueError)


@dataclass
class RenderConfig:
    platform: str | None = None     # egl | osmesa; unset: env DATAGEN_GL_PLATFORM, else egl
    msaa: bool = False
    edge_blend_px: float = 1.0         # gaussian sigma of the alpha edge when pasting on a background
    recreate_every: int | None = None  # GL context recreated every N colour frames; None: backend default, 0: never
    lighting: LightingConfig = field(default_factory=LightingConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)


@dataclass
class PoseConfig:
    sampler: Literal["sphere", "scene_gt"] = "sphere"
    elevation_deg: list = field(default_factory=lambda: [-90.0, 90.0])
    inplane_deg: list = field(default_factory=lambda: [-180.0, 180.0])
    azimuth_deg: list = field(default_factory=lambda: [-180.0, 180.0])   # sphere: viewpoint azimuth band
    distance_mm: list = field(default_factory=lambda: [500.0, 1100.0])
    center_window: list = field(default_factory=lambda: [0.15, 0.15, 0.85, 0.85])  # x0, y0, x1, y1 in [0, 1]
    min_visible_fraction: float = 0.7  # of the projected silhouette kept inside the image
    scene_gt: str | None = None     # BOP scene_gt.json, for sampler: scene_gt
    jitter_deg: float = 5.0
    jitter_mm: float = 10.0


@dataclass
class BackgroundConfig:
    source: str = "procedural"         # procedural | a folder of photos (searched recursively)
    test_source: str | None = None  # backgrounds of the test and val splits; None: kept apart by seed
    procedural_pool: int = 64          # procedural: images made once per process and re-cropped, re-coloured
                                       # and re-cluttered per image (0: each background made from scratch)


@dataclass
class SplitConfig:
    count: int = 0                     # images per object


@dataclass
class TestSplitConfig(SplitConfig):
    """The ``test`` and ``val`` sections: ``count`` images, made by ``kind``: ``sampled`` (every object at an
    independently sampled pose, rendered together) or ``physics`` (physics scenes, with the ``train_physics``
    settings for the scenes' structure and their own seeds and backgrounds)."""
    kind: Literal["sampled", "physics"] = "sampled"


@dataclass
class BinConfig:
    """A bin of four walls around the drop: inner ``size_mm`` [x, y] and wall ``height_mm``, centred on the
    world origin."""
    enable: bool = False
    size_mm: list = field(default_factory=lambda: [400.0, 400.0])
    height_mm: float = 100.0


@dataclass
class DistractorConfig:
    """Bodies of a physics scene that are not trained on (no ground-truth rows): ``count`` [min, max] per scene,
    from ``source`` (``procedural``: boxes, cylinders, capsules and spheres of ``size_mm`` [min, max] across; or a
    folder of .ply / .obj meshes in mm, used at their own size)."""
    count: list = field(default_factory=lambda: [2, 5])
    source: str = "procedural"
    size_mm: list = field(default_factory=lambda: [30.0, 100.0])


@dataclass
class MeshDistractorConfig(DistractorConfig):
    """Distractors of fused images rendered from meshes (``train_fuse.mesh_distractors``): ``count`` [min, max]
    cut-outs pasted into each fused image (default [0, 0]: off), not annotated; each is drawn from ``pool``
    renders of ``source`` (as for physics scenes: procedural shapes of ``size_mm`` across, or a folder of .ply /
    .obj meshes in mm) made once per worker from the seed alone, at the pose sampler's distances."""
    count: list = field(default_factory=lambda: [0, 0])
    pool: int = 64

    @property
    def on(self) -> bool:
        """Whether an image may paste one (``count`` max above 0)."""
        return int(self.count[1]) > 0


@dataclass
class ViewConfig:
    """The cameras of a physics scene, on a hemisphere band around the objects' centroid: ``distance_mm`` and
    ``elevation_deg`` (above the plane) [min, max], azimuth uniform, the look-at point moved by up to
    ``lookat_jitter_mm`` (uniform in a ball)."""
    distance_mm: list = field(default_factory=lambda: [650.0, 950.0])
    elevation_deg: list = field(default_factory=lambda: [25.0, 80.0])
    lookat_jitter_mm: float = 30.0


@dataclass
class RestConfig:
    """When a drop is at rest: every body slower than ``linear_mm_s`` and ``angular_deg_s``, checked every
    0.1 s of simulated time up to ``max_seconds``."""
    linear_mm_s: float = 5.0
    angular_deg_s: float = 5.0
    max_seconds: float = 6.0


@dataclass
class PhysicsConfig:
    """The ``train_physics`` section (docs/design.md, Physics scenes): ``count`` images in scenes of ``views``
    images; each scene holds ``objects_per_scene`` objects (0: every object once; more: drawn with repeats),
    dropped over a square of side ``area_mm`` (or into the bin) from ``drop_height_mm`` above the plane and
    simulated until at rest (``placement: drop``), or placed ``on_surface`` (a stable resting pose, or
    ``upright``) without simulation. A scene is accepted when every body is at rest, no two bodies (nor a body
    and the plane or walls) overlap deeper than ``max_penetration_mm`` and a camera of the band sees every
    object; otherwise it is simulated again from the next attempt's seed, at most ``max_attempts`` times. Each
    view's camera is drawn again until it sees every object."""
    count: int = 0
    views: int = 25
    objects_per_scene: int = 0
    placement: Literal["drop", "on_surface"] = "drop"
    upright: bool = False
    area_mm: float = 250.0
    drop_height_mm: float = 10.0
    bin: BinConfig = field(default_factory=BinConfig)
    distractors: DistractorConfig = field(default_factory=DistractorConfig)
    camera: ViewConfig = field(default_factory=ViewConfig)
    rest: RestConfig = field(default_factory=RestConfig)
    max_penetration_mm: float = 2.0
    max_attempts: int = 10


@dataclass
class FuseConfig:
    count: int = 0                     # images in which each object appears
    source: str = "train_render"       # train_render, or a path to a BOP split (scene folders)
    source_objects: list = field(default_factory=list)  # restrict pool; empty: all
    source_min_visib_fract: float = 0.98  # cut-outs only from (nearly) whole source instances
    distractors: int = 0               # cut-outs of the source split's objects outside the pipeline
    mesh_distractors: MeshDistractorConfig = field(default_factory=MeshDistractorConfig)
    min_visible_fraction: float = 0.25
    on_low_visibility: Literal["redraw", "drop"] = "redraw"
    max_truncation: float = 0.3
    blending: list = field(default_factory=lambda: ["none", "gaussian", "box", "motion", "poisson"])
    brightness: float = 0.2
    contrast: float = 0.2
    hue_deg: float = 8.0
    noise_std: float = 4.0
    instances_per_image: list = field(default_factory=lambda: [0, 0])  # [min, max]; 0: all objects once

    @property
    def pastes_mesh_distractors(self) -> bool:
        """Whether fused images are made and paste rendered distractor meshes (``mesh_distractors.on``)."""
        return self.count > 0 and self.mesh_distractors.on

    @property
    def reads_dataset(self) -> bool:
        """Whether the cut-outs come from the rendered split of the dataset being made (``source:
        train_render``, the default) rather than from a BOP split folder."""
        return self.source == "train_render"


@dataclass
class GenerateConfig:
    workers: int = 2
    backend: Literal["loky", "dask"] = "loky"
    scheduler: str | None = None    # dask scheduler address; None: a LocalCluster
    shard_size: int = 250
    scene_size: int = 1000
    jpeg_quality: int = 95


@dataclass
class PipelineConfig:
    objects: list                      # of ObjectConfig
    seed: int = 0
    output: str = "out/dataset"
    camera: CameraConfig = field(default_factory=CameraConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    poses: PoseConfig = field(default_factory=PoseConfig)
    backgrounds: BackgroundConfig = field(default_factory=BackgroundConfig)
    train_render: SplitConfig = field(default_factory=lambda: SplitConfig(10000))
    train_fuse: FuseConfig = field(default_factory=lambda: FuseConfig(10000))
    test: TestSplitConfig = field(default_factory=lambda: TestSplitConfig(200))
    val: TestSplitConfig = field(default_factory=lambda: TestSplitConfig(200))   # made like test, own seeds
    train_physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    generate: GenerateConfig = field(default_factory=GenerateConfig)
    # innovcnn's sections, parsed there
    pvnet: dict = field(default_factory=dict)
    innov: dict = field(default_factory=dict)
    evaluate: dict = field(default_factory=dict)
    ablation: dict = field(default_factory=dict)   # variant name -> overrides of the innov section
    base_dir: str = "."                # folder of the pipeline file (not a YAML key)


_LIST_ITEM_TYPES: dict[tuple[type, str], type] = {(PipelineConfig, "objects"): ObjectConfig}
_NOT_KEYS = {"base_dir"}


# ----------------------------------------------------------------------------------------------- loading


def _check(value: Any, tp: Any, key: str, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is Literal:                 # a choice: one of the listed values
        choices = typing.get_args(tp)
        if value not in choices or isinstance(value, bool) != any(isinstance(c, bool) for c in choices):
            raise ConfigError(f"{where}: '{key}' must be one of {', '.join(map(str, choices))}, got {value!r}")
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _check(value, inner[0], key, where)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: key '{key}' must be a mapping, got {type(value).__name__}")
        return from_dict(tp, value, where, prefix=key + ".")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: key '{key}' must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: key '{key}' must be an integer, got {value!r}")
        return value
    if tp in _PLAIN_TYPES:
        if not isinstance(value, tp):
            raise ConfigError(f"{where}: key '{key}' must be {_PLAIN_TYPES[tp]}, got {value!r}")
        return value
    return value


#: the types a value is checked against with isinstance alone, and how a message names them
_PLAIN_TYPES = {bool: "true or false", str: "a string", list: "a list", dict: "a mapping"}


def from_dict(cls: type, data: dict, where: str = "<config>", prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys, missing required keys, wrong types raise
    :class:`ConfigError` naming ``prefix + key`` and ``where`` (the file)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or 'top level'}' must be a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _NOT_KEYS}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(f"{where}: unknown key '{prefix}{unknown[0]}' (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        key = prefix + name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing required key '{key}'")
            continue
        value = _check(data[name], hints[name], key, where)
        item_cls = _LIST_ITEM_TYPES.get((cls, name))
        if item_cls is not None:
            value = [_check(v, item_cls, f"{key}[{i}]", where) for i, v in enumerate(value)]
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:        # a section's own value check (__post_init__): name the file and the key
        msg = str(exc)
        section = prefix.rstrip(".")
        if section and (msg.startswith(section + ".") or msg.startswith(f"'{section}.")):
            pass                          # the message names the whole key
        elif section and msg.startswith(section.rsplit(".", 1)[-1] + "."):
            msg = section.rsplit(".", 1)[0] + "." + msg if "." in section else msg
        elif section:
            msg = f"{section}: {msg}"
        raise ConfigError(f"{where}: {msg}") from None


def to_dict(cfg) -> dict:
    """The resolved settings as plain YAML-able data (without ``base_dir``)."""
    out = dataclasses.asdict(cfg)
    for k in _NOT_KEYS:
        out.pop(k, None)
    return out


class _DuplicateKeyError(yaml.YAMLError):
    def __init__(self, key, line: int):
        super().__init__(f"duplicate key {key!r} at line {line}")
        self.key, self.line = key, line


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping with the same key twice (YAML says keys are unique;
    PyYAML keeps the last one silently). Keys merged in with ``<<`` may be overridden, as YAML intends."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    new = key not in seen
                    seen.add(key)
                except TypeError:          # an unhashable key: SafeLoader reports it
                    continue
                if not new:
                    raise _DuplicateKeyError(key, key_node.start_mark.line + 1)
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: pipeline file not found")
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)
    except _DuplicateKeyError as exc:
        raise ConfigError(f"{path}: line {exc.line}: duplicate key '{exc.key}' (the later value would "
                          f"silently win); keep one") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file ({exc.reason})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{line} is not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the pipeline must be a mapping of sections")
    return data


def load_pipeline(path: str | Path) -> PipelineConfig:
    """Read and validate a pipeline YAML file. Relative paths in it are resolved later against
    ``cfg.base_dir`` (the file's folder) with :func:`resolve_path`."""
    path = Path(path)
    cfg = from_dict(PipelineConfig, load_yaml(path), str(path))
    cfg.base_dir = str(path.resolve().parent)
    cfg.output = str(resolve_path(cfg, cfg.output))   # relative to the pipeline file, like every path in it
    from .validation import validate  # the value checks, beyond the types checked here
    validate(cfg, str(path))
    return cfg


#: settings that do not change a byte of the dataset: how it is run, and innovcnn's sections (dotted keys; a
#: key covers everything under it). Resume ignores them and the per-process context cache does not key on them.
OUTPUT_NEUTRAL_KEYS = ("generate.workers", "generate.backend", "generate.scheduler", "output", "render.recreate_every",
                       "pvnet", "innov", "evaluate", "ablation")


def flatten(d: dict, prefix: str = "") -> dict:
    """A nested dict as {dotted key: leaf value}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def key_under(key: str, roots) -> bool:
    """Whether a dotted key is, or lies under, one of the dotted keys ``roots``."""
    return any(key == r or key.startswith(r + ".") for r in roots)


def output_neutral(key: str) -> bool:
    """Whether a dotted key is, or lies under, one of :data:`OUTPUT_NEUTRAL_KEYS`."""
    return key_under(key, OUTPUT_NEUTRAL_KEYS)


def content_settings(settings: dict) -> dict:
    """The settings of a resolved config (:func:`to_dict`) that decide the dataset's content, as {dotted key:
    leaf value}: all but the output-neutral keys. What the context cache keys on and resume compares."""
    return {k: v for k, v in flatten(settings).items() if not output_neutral(k)}


def is_procedural(spec: str) -> bool:
    """Whether a source setting (``backgrounds.source``, ``train_physics.distractors.source``) names the
    procedural pool (``procedural``, any case, spaces around allowed) rather than a folder."""
    return spec.strip().lower() == "procedural"


#: the section's setting of distractor meshes, per split that has one
DISTRACTOR_SETTINGS = {"train_physics": "distractors", "train_fuse": "mesh_distractors"}


def distractor_source_key(split: str) -> str:
    """The dotted key of a split's distractor source (``train_fuse.mesh_distractors.source``), for messages."""
    return f"{split}.{DISTRACTOR_SETTINGS[split]}.source"


def distractor_folder(cfg: PipelineConfig, split: str = "train_physics") -> Path | None:
    """The folder of distractor meshes of the physics scenes (``split`` train_physics) or of the fused images
    (train_fuse, its ``mesh_distractors``), relative to the pipeline file's folder; None for procedural
    distractors."""
    d = getattr(getattr(cfg, split), DISTRACTOR_SETTINGS[split])
    return None if is_procedural(d.source) else resolve_path(cfg, d.source)


@typing.overload
def resolve_path(cfg: PipelineConfig, p: str) -> Path: ...
@typing.overload
def resolve_path(cfg: PipelineConfig, p: None) -> None: ...
@typing.overload
def resolve_path(cfg: PipelineConfig, p: str | None) -> Path | None: ...


def resolve_path(cfg: PipelineConfig, p: str | None) -> Path | None:
    """A path from the pipeline, relative to the pipeline file's folder."""
    if p is None:
        return None
    q = Path(p).expanduser()
    return Path(os.path.normpath(q if q.is_absolute() else Path(cfg.base_dir) / q))


def override(cfg, **flags):
    """Apply CLI flags (dotted keys, None means not given); returns ``cfg`` (modified in place)."""
    for dotted, value in flags.items():
        if value is None:
            continue
        obj = cfg
        parts = dotted.split(".")
        for p in parts[:-1]:
            obj = getattr(obj, p)
        setattr(obj, parts[-1], value)
    return cfg
