"""The pipeline's value checks beyond the types :func:`datagen.config.pipeline.from_dict` checks: counts, ranges,
enumerations, the camera, the pose sampler and the fusion settings, all at load time (:func:`validate`, run by
:func:`datagen.config.pipeline.load_pipeline`), each error naming the file and the key.
"""

from __future__ import annotations

import math

from .pipeline import (
    MAX_IMAGE_SIDE,
    ConfigError,
    FuseConfig,
    GenerateConfig,
    PhysicsConfig,
    PipelineConfig,
    PoseConfig,
    RenderConfig,
    _number,
    check_range,
)
from .splits import MAX_SCENE_ID, SCENES_PER_OBJECT, SPLITS, scene_count

__all__ = ["BLEND_MODES", "MAX_SHARDS", "check_fuse_config", "check_physics_config", "check_plan_size", "plan_size",
           "validate"]


#: the blending modes of fused images (:mod:`datagen.fusion.blend`)
BLEND_MODES = ("none", "gaussian", "box", "motion", "poisson")

#: the most shards one run plans: the plan is a list held in memory (about 200 bytes a shard) and checked
#: against the disk shard by shard, so a million shards take some 200 MB and a few seconds before the first image
MAX_SHARDS = 1_000_000


def check_fuse_config(cfg: FuseConfig, where: str = "<config>") -> None:
    """Validate the fusion settings (``train_fuse`` section); raises :class:`ConfigError` naming the file and
    the key. Run at load time, from :func:`validate`, only: fusion relies on it."""
    modes = cfg.blending
    if not isinstance(modes, (list, tuple)) or not modes:
        raise ConfigError(f"{where}: 'train_fuse.blending' must be a non-empty list of modes from {list(BLEND_MODES)}, "
                           f"got {modes!r}")
    bad = [m for m in modes if m not in BLEND_MODES]
    if bad:
        raise ConfigError(f"{where}: 'train_fuse.blending': unknown blending mode(s) {bad}; valid modes: "
                           f"{', '.join(BLEND_MODES)}")
    if cfg.on_low_visibility not in ("redraw", "drop"):
        raise ConfigError(f"{where}: 'train_fuse.on_low_visibility' must be 'redraw' or 'drop', "
                           f"got {cfg.on_low_visibility!r}")
    for key, v, lo, hi in (("source_min_visib_fract", cfg.source_min_visib_fract, 0.0, 1.0),
                           ("min_visible_fraction", cfg.min_visible_fraction, 0.0, 1.0),
                           ("max_truncation", cfg.max_truncation, 0.0, 0.999),
                           ("brightness", cfg.brightness, 0.0, 0.999), ("contrast", cfg.contrast, 0.0, 0.999),
                           ("hue_deg", cfg.hue_deg, 0.0, 180.0), ("noise_std", cfg.noise_std, 0.0, 255.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise ConfigError(f"{where}: 'train_fuse.{key}' must be a number in [{lo}, {hi}], got {v!r}")
    if isinstance(cfg.distractors, bool) or not isinstance(cfg.distractors, int) or cfg.distractors < 0:
        raise ConfigError(f"{where}: 'train_fuse.distractors' must be an integer >= 0, got {cfg.distractors!r}")
    md = cfg.mesh_distractors
    check_range(md.count, "train_fuse.mesh_distractors.count", 0, integer=True, where=where)
    check_range(md.size_mm, "train_fuse.mesh_distractors.size_mm", 0.0, strict_lo=True, where=where)
    if isinstance(md.pool, bool) or not isinstance(md.pool, int) or md.pool < 1:
        raise ConfigError(f"{where}: 'train_fuse.mesh_distractors.pool' must be an integer >= 1, got {md.pool!r}")
    if not isinstance(md.source, str) or not md.source.strip():
        raise ConfigError(f"{where}: 'train_fuse.mesh_distractors.source' must be 'procedural' or a folder of "
                          f".ply / .obj meshes, got {md.source!r}")
    lo, hi = check_range(cfg.instances_per_image, "train_fuse.instances_per_image", integer=True, where=where)
    if (lo, hi) != (0, 0) and lo < 1:
        raise ConfigError(f"{where}: 'train_fuse.instances_per_image' must be [0, 0] (all objects once) or "
                           f"[min, max] with 1 <= min <= max, got {cfg.instances_per_image!r}")
    if not isinstance(cfg.source, str) or not cfg.source.strip():
        raise ConfigError(f"{where}: 'train_fuse.source' must be 'train_render' or a BOP split folder, got {cfg.source!r}")
    if not isinstance(cfg.source_objects, list) or any(
            isinstance(o, bool) or not isinstance(o, int) for o in cfg.source_objects):
        raise ConfigError(f"{where}: 'train_fuse.source_objects' must be a list of object ids, got {cfg.source_objects!r}")


def check_physics_config(p: PhysicsConfig, where: str = "<config>") -> None:
    """Validate the ``train_physics`` section (also the scene structure of a ``test`` / ``val`` of kind physics);
    raises :class:`ConfigError` naming the file and the key. That the bin holds the objects' bounding spheres
    needs the meshes: :func:`datagen.run.generate.generate` checks it before anything is written."""
    k = "train_physics."

    def positive(key: str, v, allow_zero: bool = False) -> None:
        if not _number(v) or v < 0 or (v == 0 and not allow_zero):
            raise ConfigError(f"{where}: '{k}{key}' must be a number {'>=' if allow_zero else '>'} 0, got {v!r}")

    for key, v, lo in (("count", p.count, 0), ("views", p.views, 1), ("objects_per_scene", p.objects_per_scene, 0),
                       ("max_attempts", p.max_attempts, 1)):
        if v < lo:
            raise ConfigError(f"{where}: '{k}{key}' must be an integer >= {lo}, got {v}")
    if p.upright and p.placement != "on_surface":
        raise ConfigError(f"{where}: '{k}upright' applies to 'placement: on_surface' only (placement is "
                          f"{p.placement!r})")
    positive("area_mm", p.area_mm)
    positive("drop_height_mm", p.drop_height_mm, allow_zero=True)
    positive("max_penetration_mm", p.max_penetration_mm)
    positive("rest.linear_mm_s", p.rest.linear_mm_s)
    positive("rest.angular_deg_s", p.rest.angular_deg_s)
    positive("rest.max_seconds", p.rest.max_seconds)
    size = p.bin.size_mm
    if not (isinstance(size, list) and len(size) == 2 and all(_number(v) and v > 0 for v in size)):
        raise ConfigError(f"{where}: '{k}bin.size_mm' must be [x, y] with x, y > 0 (mm, inside the walls), "
                          f"got {size!r}")
    positive("bin.height_mm", p.bin.height_mm)
    d = p.distractors
    check_range(d.count, k + "distractors.count", 0, integer=True, where=where)
    check_range(d.size_mm, k + "distractors.size_mm", 0.0, strict_lo=True, where=where)
    if not isinstance(d.source, str) or not d.source.strip():
        raise ConfigError(f"{where}: '{k}distractors.source' must be 'procedural' or a folder of .ply / .obj meshes, "
                          f"got {d.source!r}")
    c = p.camera
    check_range(c.distance_mm, k + "camera.distance_mm", 0.0, strict_lo=True, where=where)
    check_range(c.elevation_deg, k + "camera.elevation_deg", 0.0, 90.0, strict_lo=True, where=where)
    positive("camera.lookat_jitter_mm", c.lookat_jitter_mm, allow_zero=True)


def validate(cfg: PipelineConfig, where: str = "<config>") -> None:
    """Value checks beyond types: counts, ranges, enumerations (in this order: the first failing check raises)."""
    if not cfg.objects:
        raise ConfigError(f"{where}: 'objects' must list at least one object")
    check_fuse_config(cfg.train_fuse, where)
    check_physics_config(cfg.train_physics, where)
    _check_objects_and_seed(cfg, where)
    _check_counts(cfg, where)
    _check_camera(cfg, where)
    if cfg.keypoints.num_fps < 1:
        raise ConfigError(f"{where}: 'keypoints.num_fps' must be >= 1")
    _check_generate_sizes(cfg.generate, where)
    if cfg.render.platform not in (None, "egl", "osmesa"):
        raise ConfigError(f"{where}: 'render.platform' must be 'egl' or 'osmesa', got {cfg.render.platform!r}")
    if cfg.poses.sampler == "scene_gt" and not cfg.poses.scene_gt:
        raise ConfigError(f"{where}: 'poses.scene_gt' is required when 'poses.sampler' is 'scene_gt'")
    if not 1 <= cfg.generate.jpeg_quality <= 100:
        raise ConfigError(f"{where}: 'generate.jpeg_quality' must be in [1, 100], got {cfg.generate.jpeg_quality}")
    _check_poses(cfg.poses, where)
    _check_render(cfg.render, where)
    _check_scene_numbering(cfg, where)
    check_plan_size(cfg, where)
    _check_fuse_source(cfg, where)


def _check_objects_and_seed(cfg: PipelineConfig, where: str) -> None:
    """Unique object ids, then the seed, then each object's id and units."""
    ids = [o.id for o in cfg.objects]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{where}: duplicate object id in 'objects': {ids}")
    if cfg.seed < 0:
        raise ConfigError(f"{where}: 'seed' must be an integer >= 0, got {cfg.seed}")
    for i, o in enumerate(cfg.objects):
        if o.id < 1:
            raise ConfigError(f"{where}: 'objects[{i}].id' must be >= 1, got {o.id}")
        if o.units not in (None, "mm", "m"):
            raise ConfigError(f"{where}: 'objects[{i}].units' must be 'mm' or 'm', got {o.units!r}")


def _check_counts(cfg: PipelineConfig, where: str) -> None:
    """Every split's image count and the procedural background pool are >= 0."""
    for key, n in (*((s.count_key, s.count(cfg)) for s in SPLITS.values()),
                   ("backgrounds.procedural_pool", cfg.backgrounds.procedural_pool)):
        if n < 0:
            raise ConfigError(f"{where}: '{key}' must be >= 0, got {n}")


def _check_camera(cfg: PipelineConfig, where: str) -> None:
    """The image size (width, then height), then the camera matrix."""
    for key, n in (("camera.width", cfg.camera.width), ("camera.height", cfg.camera.height)):
        if not 1 <= n <= MAX_IMAGE_SIDE:
            raise ConfigError(f"{where}: '{key}' must be in [1, {MAX_IMAGE_SIDE}] pixels, got {n}")
    _check_K(cfg.camera.K, where)


def _check_generate_sizes(g: GenerateConfig, where: str) -> None:
    """The worker count, the shard and scene sizes, and that scenes hold whole shards."""
    if g.workers < 1:
        raise ConfigError(f"{where}: 'generate.workers' must be >= 1, got {g.workers}")
    if g.shard_size < 1 or g.scene_size < 1:
        raise ConfigError(f"{where}: 'generate.shard_size' and 'generate.scene_size' must be >= 1")
    if g.scene_size % g.shard_size:
        raise ConfigError(f"{where}: 'generate.scene_size' must be a multiple of 'generate.shard_size'")


def _check_fuse_source(cfg: PipelineConfig, where: str) -> None:
    """Fused images cut out of the rendered split need some rendered images."""
    if cfg.train_fuse.count > 0 and cfg.train_fuse.reads_dataset and cfg.train_render.count == 0:
        raise ConfigError(f"{where}: 'train_fuse.count' is {cfg.train_fuse.count} but 'train_render.count' is 0: "
                          f"fused images are cut out of the rendered split (train_fuse.source: train_render); "
                          f"render some images or name another 'train_fuse.source'")


def _check_K(K, where: str) -> None:
    """The camera matrix, the one check of it: the pose samplers and the renderer rely on it."""
    if (not isinstance(K, list) or len(K) != 3 or any(not isinstance(r, list) or len(r) != 3 for r in K)
            or not all(_number(v) for r in K for v in r)):
        raise ConfigError(f"{where}: 'camera.K' must be a 3x3 list of lists of numbers, got {K!r}")
    if K[0][0] <= 0 or K[1][1] <= 0:
        raise ConfigError(f"{where}: 'camera.K' must have focal lengths fx = K[0][0] and fy = K[1][1] > 0 "
                          f"(pixels), got fx {K[0][0]}, fy {K[1][1]}")
    if K[1][0] != 0 or K[2] != [0, 0, 1]:
        raise ConfigError(f"{where}: 'camera.K' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K}")


def _check_poses(p: PoseConfig, where: str) -> None:
    """The pose sampler's settings (datagen.scene.poses checks them again when it builds the sampler)."""
    check_range(p.distance_mm, "poses.distance_mm", 0.0, strict_lo=True, where=where)
    check_range(p.elevation_deg, "poses.elevation_deg", -90.0, 90.0, where=where)
    check_range(p.inplane_deg, "poses.inplane_deg", where=where)
    check_range(p.azimuth_deg, "poses.azimuth_deg", -360.0, 360.0, where=where)
    if p.azimuth_deg[1] - p.azimuth_deg[0] > 360.0:
        raise ConfigError(f"{where}: 'poses.azimuth_deg' spans more than a full turn: {p.azimuth_deg}")
    w = p.center_window
    if (not isinstance(w, list) or len(w) != 4 or not all(_number(v) for v in w)
            or not (0 <= w[0] <= w[2] <= 1 and 0 <= w[1] <= w[3] <= 1)):
        raise ConfigError(f"{where}: 'poses.center_window' must be [x0, y0, x1, y1] with 0 <= x0 <= x1 <= 1 and "
                          f"0 <= y0 <= y1 <= 1, got {w!r}")
    for key, v in (("poses.min_visible_fraction", p.min_visible_fraction),):
        if not 0.0 <= v <= 1.0:
            raise ConfigError(f"{where}: '{key}' must be in [0, 1], got {v}")
    for key, v in (("poses.jitter_deg", p.jitter_deg), ("poses.jitter_mm", p.jitter_mm)):
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{where}: '{key}' must be >= 0, got {v}")


def _check_render(r: RenderConfig, where: str) -> None:
    """Lighting and material ranges (datagen.render.renderer samples them per image, in the workers)."""
    if not (math.isfinite(r.edge_blend_px) and r.edge_blend_px >= 0):
        raise ConfigError(f"{where}: 'render.edge_blend_px' must be >= 0, got {r.edge_blend_px}")
    if r.recreate_every is not None and r.recreate_every < 0:
        raise ConfigError(f"{where}: 'render.recreate_every' must be >= 0, got {r.recreate_every}")
    # the lighting and material ranges: checked when their configs are built (LightingConfig, MaterialConfig)


def _check_scene_numbering(cfg: PipelineConfig, where: str) -> None:
    """Scene folders are 6-digit numbers. A per-object split (the rendered split) puts object o's scene n at
    o * 1000 + n, so it needs object ids <= 999 and at most 1000 scenes per object; the other splits number
    scenes 0, 1, ... (datagen.config.splits). Configs that would overflow or collide are refused here, before anything
    is rendered."""
    g = cfg.generate
    for split in SPLITS.values():
        count = split.count(cfg)
        size = split.scene_size(cfg)
        n = scene_count(count, size)
        if not split.per_object:
            if n - 1 > MAX_SCENE_ID:
                key = split.scene_size_key(cfg)
                raise ConfigError(f"{where}: '{split.count_key}' {count} in scenes of '{key}' {size} gives {n} "
                                  f"scenes, more than 6-digit scene ids allow; raise {key}")
            continue
        if count == 0:
            continue
        for i, o in enumerate(cfg.objects):
            if o.id * SCENES_PER_OBJECT > MAX_SCENE_ID:
                raise ConfigError(
                    f"{where}: 'objects[{i}].id' is {o.id}, but the {split.short} split puts object o's images "
                    f"in 6-digit scenes o * {SCENES_PER_OBJECT} + n, so object ids must be <= "
                    f"{MAX_SCENE_ID // SCENES_PER_OBJECT} (renumber the object)")
        if n > SCENES_PER_OBJECT:
            need = -(-count // SCENES_PER_OBJECT)
            raise ConfigError(
                f"{where}: '{split.count_key}' {count} in scenes of 'generate.scene_size' "
                f"{g.scene_size} gives {n} scenes per object, but object o's scenes are o * {SCENES_PER_OBJECT} + n "
                f"(at most {SCENES_PER_OBJECT}, else they collide with the next object's); raise "
                f"generate.scene_size to >= {need}")


def plan_size(cfg: PipelineConfig) -> dict[str, int]:
    """{count key: shards it gives} of a run of ``cfg`` (a per-object split once per object), without planning it:
    scenes hold whole shards (``scene_size`` is a multiple of ``shard_size``; a physics scene is one shard), so a
    split of n images has ceil(n / shard_size) shards."""
    return {s.count_key: -(-s.count(cfg) // s.shard_size(cfg)) * (len(cfg.objects) if s.per_object else 1)
            for s in SPLITS.values()}


def check_plan_size(cfg: PipelineConfig, where: str = "<config>") -> None:
    """ConfigError naming the count that gives the most shards when a run of ``cfg`` would plan more than
    :data:`MAX_SHARDS` (checked at load time and again by ``generate`` before anything is written)."""
    shards = plan_size(cfg)
    total = sum(shards.values())
    if total <= MAX_SHARDS:
        return
    key = max(shards, key=lambda k: shards[k])
    split = SPLITS[key.removesuffix(".count")]
    count = split.count(cfg)
    per_object = f" x {len(cfg.objects)} objects" if split.per_object and len(cfg.objects) > 1 else ""
    size_key = split.shard_size_key(cfg)
    raise_ = size_key if split.is_physics(cfg) else f"{size_key} (and generate.scene_size, a multiple of it)"
    raise ConfigError(f"{where}: '{key}' {count}{per_object} gives {shards[key]} shards of '{size_key}' "
                      f"{split.shard_size(cfg)} ({total} shards in all), but a run plans at most {MAX_SHARDS} "
                      f"shards (the plan is held in memory); lower the count, or raise {raise_}")
