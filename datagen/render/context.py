"""Per-process generation context: meshes, keypoints, pose samplers, backgrounds and the renderer.

Built once per worker process and per dataset config (cached by the config's digest), so that one renderer
per worker is reused across all the shards it runs.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field

import numpy as np

from .. import keypoints as kpmod
from ..config.pipeline import PipelineConfig, content_settings, resolve_path, to_dict
from ..models import mesh as meshmod
from ..scene import backgrounds as bgmod
from ..scene import poses as posemod

log = logging.getLogger(__name__)

__all__ = ["GenContext", "get_context", "config_digest", "load_objects", "mesh_keypoints"]

_CONTEXTS: dict[str, GenContext] = {}


def config_digest(cfg: PipelineConfig) -> str:
    """Digest of everything that determines the generated content (not workers or backend)."""
    d = content_settings(to_dict(cfg))
    d["base_dir"] = cfg.base_dir
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def load_objects(cfg: PipelineConfig) -> dict[int, meshmod.Mesh]:
    """{obj_id: Mesh} for every object of the pipeline (paths relative to the pipeline file)."""
    return {o.id: meshmod.load_mesh(resolve_path(cfg, o.mesh), units=o.units,
                                    texture=str(resolve_path(cfg, o.texture)) if o.texture else None)
            for o in cfg.objects}


def mesh_keypoints(cfg: PipelineConfig, mesh: meshmod.Mesh) -> np.ndarray:
    """The 3D keypoints of one object (``keypoints`` section); a mesh with too few vertices for them is a
    KeypointError naming the mesh file, its vertices, the keypoints asked and the key to lower."""
    try:
        return kpmod.object_keypoints(mesh.vertices, cfg.keypoints.num_fps, cfg.keypoints.include_center,
                                      source=str(mesh.path))
    except kpmod.KeypointError as exc:
        raise exc.with_hint("lower 'keypoints.num_fps' or use a mesh with more vertices") from None


def _hull_points(vertices: np.ndarray) -> np.ndarray:
    try:
        from scipy.spatial import ConvexHull
        return vertices[ConvexHull(vertices).vertices]
    except Exception:  # degenerate (flat) meshes: use all vertices
        return vertices


def background_sources(cfg: PipelineConfig) -> tuple:
    """(training source, test source). Without ``backgrounds.test_source``, a photo folder is split: every
    10th file (sorted order) is kept for the test split only; procedural backgrounds are kept apart by their
    seeds (pool seed (seed, 0) for training, (seed, 1) for the test split; and the split is part of every
    image's seed). The val split's source is :func:`val_background_source`."""
    W, H = cfg.camera.width, cfg.camera.height
    b = cfg.backgrounds

    def source(spec: str, stream: int):
        return bgmod.background_source(spec, W, H, base_dir=cfg.base_dir, seed=(cfg.seed, stream),
                                       procedural_pool=b.procedural_pool)

    train_bg = source(b.source, 0)
    if b.test_source:
        return train_bg, source(b.test_source, 1)
    if not isinstance(train_bg, bgmod.FolderBackgrounds):
        return train_bg, source(b.source, 1)
    files = list(train_bg.files)
    if len(files) < 10:
        log.warning("%s: fewer than 10 photos, so the test split shares the training backgrounds; set "
                    "backgrounds.test_source to keep them apart", train_bg.folder)
        return train_bg, train_bg
    test_bg = source(b.source, 1)
    train_bg.files = [f for i, f in enumerate(files) if i % 10 != 9]
    test_bg.files = [f for i, f in enumerate(files) if i % 10 == 9]
    return train_bg, test_bg


def val_background_source(cfg: PipelineConfig, test_bg):
    """The val split's backgrounds: held out from training exactly as the test split's. Photos (a split-off
    tenth of ``backgrounds.source``, or ``backgrounds.test_source``) are shared with the test split;
    procedural backgrounds get their own pool seed (seed, 2), so val shares no pool image with training
    (seed, 0) or test (seed, 1). Each val image's own seed differs from every test image's by the split
    code anyway (datagen.config.splits)."""
    if not isinstance(test_bg, bgmod.ProceduralBackgrounds):
        return test_bg
    b = cfg.backgrounds
    return bgmod.background_source("procedural", cfg.camera.width, cfg.camera.height, base_dir=cfg.base_dir,
                                   seed=(cfg.seed, 2), procedural_pool=b.procedural_pool)


@dataclass
class GenContext:
    cfg: PipelineConfig
    K: np.ndarray                                  # (3, 3) px
    meshes: dict                                   # {obj_id: Mesh}
    kpts_3d: dict                                  # {obj_id: (K, 3) mm}
    hull: dict                                     # {obj_id: (M, 3) mm} convex-hull vertices (for bbox_obj)
    samplers: dict                                 # {obj_id: pose sampler}
    backgrounds: bgmod.Backgrounds                 # training background source
    test_backgrounds: bgmod.Backgrounds            # background source of the test split
    val_backgrounds: bgmod.Backgrounds | None = None   # of the val split (val_background_source); None: test's
    cache: dict = field(default_factory=dict)      # per-process caches of later stages (e.g. fusion pool)
    _renderer: object = field(default=None, repr=False)

    @property
    def renderer_id(self) -> int | None:
        """An id of the renderer this context has used (None when it has rendered nothing); starts nothing."""
        return None if self._renderer is None else id(self._renderer)

    @property
    def renderer(self):
        """The process-wide renderer (one per process), with this dataset's objects added."""
        from . import renderer as render
        r = self.cfg.render
        rend = render.get_renderer(self.cfg.camera.width, self.cfg.camera.height, platform=r.platform,
                                   msaa=r.msaa, recreate_every=r.recreate_every)
        if rend is not self._renderer or getattr(rend, "_datagen_owner", None) is not self:
            for oid, m in self.meshes.items():       # (re)bind: another context may have replaced these ids
                rend.add_object(oid, m.render)
            self._renderer = rend
            rend._datagen_owner = self
        return rend


def build_context(cfg: PipelineConfig) -> GenContext:
    K = np.asarray(cfg.camera.K, np.float64)
    W, H = cfg.camera.width, cfg.camera.height
    meshes = load_objects(cfg)
    kp = {oid: mesh_keypoints(cfg, m) for oid, m in meshes.items()}
    samplers = {oid: posemod.pose_sampler_from_config(cfg.poses, cfg.base_dir, K, W, H, m.vertices, oid)
                for oid, m in meshes.items()}
    train_bg, test_bg = background_sources(cfg)
    return GenContext(cfg=cfg, K=K, meshes=meshes, kpts_3d=kp,
                      hull={oid: _hull_points(m.vertices) for oid, m in meshes.items()},
                      samplers=samplers, backgrounds=train_bg, test_backgrounds=test_bg,
                      val_backgrounds=val_background_source(cfg, test_bg))


def get_context(cfg: PipelineConfig) -> GenContext:
    """The cached context of this process for ``cfg`` (built on first call)."""
    key = config_digest(cfg)
    ctx = _CONTEXTS.get(key)
    if ctx is None:
        ctx = build_context(cfg)
        _CONTEXTS.clear()
        _CONTEXTS[key] = ctx
    return ctx
