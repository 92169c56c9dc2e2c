"""Distractor cut-outs rendered from meshes, for fused images (``train_fuse.mesh_distractors``).

A process renders the pool once (:func:`mesh_distractor_pool`): ``pool`` distractors, each a procedural shape
(:func:`datagen.scene.distractors.procedural_distractor`) or a mesh of the configured folder, at a random
rotation (axis uniform on the sphere, angle uniform in [0, 180] degrees), its origin on the optical axis at a
depth drawn from ``poses.distance_mm``, randomly lit and coloured as the rendered split is, alone over black.
Entry k draws everything from ``default_rng([seed, 0, train_fuse's split code, POOL_STREAM, k])``, so every
worker renders the same pool and a fused image's bytes do not depend on the worker that made it. An entry
whose silhouette touches the image border (a large shape close to the camera) is left out, so no cut-out is
clipped.

Each entry is a :class:`datagen.fusion.source.SourceInstance` of object id 0 (no pipeline object has it) with
its crop pinned in the fusion pool, so placement moves it by an exact camera rotation like any cut-out; it is
pasted far to near with the others, occludes them and gets no ground-truth row.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..config.pipeline import distractor_folder, distractor_source_key
from ..config.splits import SPLITS
from ..models.mesh import load_mesh
from ..render.lighting import sample_lighting, sample_material
from ..scene.distractors import folder_mesh_files, procedural_distractor
from ..scene.poses import random_rotation_within
from .source import ComposeError, Cutout, SourceInstance, SourcePool, crop_box

log = logging.getLogger(__name__)

__all__ = ["mesh_distractor_pool", "FUSE_DISTRACTOR_ID", "POOL_STREAM"]

#: the renderer id the pool's meshes are drawn under (object ids are >= 1; physics scenery uses -1, -2, -100 - k)
FUSE_DISTRACTOR_ID = -1000
#: the stream tag of the pool's draws
POOL_STREAM = 0x4D44
_KEY = "fusion.mesh_distractors"


def _folder_meshes(ctx) -> list | None:
    """The distractor folder's render meshes (mm), or None for procedural distractors."""
    folder = distractor_folder(ctx.cfg, "train_fuse")
    if folder is None:
        return None
    return [load_mesh(f, units="mm").render for f in folder_mesh_files(folder, distractor_source_key("train_fuse"))]


def mesh_distractor_pool(ctx, pool: SourcePool) -> list[SourceInstance]:
    """The process's rendered distractor cut-outs for ``ctx`` (rendered at the first call, their crops pinned
    in ``pool``): a list of :class:`SourceInstance` (object id 0, K = the pipeline camera, visib_fract 1)."""
    key = (_KEY, id(pool))
    have = ctx.cache.get(key)
    if have is not None:
        return have
    cfg = ctx.cfg
    md = cfg.train_fuse.mesh_distractors
    meshes = _folder_meshes(ctx)
    rend = ctx.renderer
    code = SPLITS["train_fuse"].code
    out: list[SourceInstance] = []
    for k in range(int(md.pool)):
        rng = np.random.default_rng([int(cfg.seed), 0, code, POOL_STREAM, k])
        mesh = (procedural_distractor(rng, tuple(md.size_mm)) if meshes is None
                else meshes[int(rng.integers(len(meshes)))])
        R = random_rotation_within(rng, np.pi)
        t = np.array([0.0, 0.0, float(rng.uniform(*cfg.poses.distance_mm))])
        material = sample_material(rng, cfg.render.material)
        lighting = sample_lighting(rng, cfg.render.lighting, t)
        rend.add_object(FUSE_DISTRACTOR_ID, mesh)
        r = rend.render([(FUSE_DISTRACTOR_ID, R, t)], ctx.K, lighting=lighting, materials=[material])
        m = r.depth > 0
        crop = crop_box(m)
        if crop is None or m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any():
            log.debug("mesh distractor %d left out of the pool (%s)", k, "not seen" if crop is None else "clipped")
            continue
        x0, y0, x1, y1, box = crop
        cut = Cutout(rgb=np.ascontiguousarray(r.color[y0:y1, x0:x1]),
                     mask=np.where(m[y0:y1, x0:x1], np.uint8(255), np.uint8(0)), x0=x0, y0=y0, box=box)
        src = SourceInstance(obj_id=0, rgb=Path(f"<mesh distractor {k}>"), mask_visib=Path(f"<mesh distractor {k}>"),
                             R_m2c=R, t_m2c=t, K=np.asarray(ctx.K, np.float64).copy(), visib_fract=1.0,
                             scene_id=-1, im_id=k, inst=0)
        pool.pin(src, cut)
        out.append(src)
    if not out:
        raise ComposeError(f"'train_fuse.mesh_distractors': none of the {md.pool} rendered distractors fits in "
                           f"the image (size_mm {md.size_mm} at poses.distance_mm {cfg.poses.distance_mm})")
    log.debug("mesh distractor pool: %d of %d renders kept", len(out), md.pool)
    ctx.cache[key] = out
    return out
