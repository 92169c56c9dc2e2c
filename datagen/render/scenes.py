"""Frames made by rendering: the rendered split (one object over a background), and the test and val splits
(several objects rendered together at fresh poses, so occlusion comes from the renderer; val is made exactly
like test, from its own seeds, over the val backgrounds).

Each function takes the process context, a ``numpy.random.Generator`` seeded from (seed, object, split,
index) alone, and returns a :class:`datagen.frame.Frame`.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..frame import Frame, Instance
from ..geometry import bbox_obj, mask_bbox, project_points
from . import renderer as render
from .context import GenContext
from .lighting import sample_lighting, sample_material

__all__ = ["rendered_frame", "test_frame", "val_frame", "blend_over"]


def blend_over(fg: np.ndarray, mask: np.ndarray, bg: np.ndarray, sigma_px: float,
               in_place: bool = False) -> np.ndarray:
    """Composite ``fg`` (H, W, 3) uint8 over ``bg`` where ``mask`` (H, W) bool is set; with sigma_px > 0 the
    mask edge is softened inward (alpha = gaussian-blurred mask, kept zero outside the mask), so no
    renderer background leaks in. ``in_place``: write into ``bg`` and return it."""
    out = bg if in_place else bg.copy()
    bx, by, bw, bh = mask_bbox(mask)
    if bw < 0:
        return out
    if sigma_px <= 0:
        np.copyto(out, fg, where=mask[..., None])
        return out
    r = int(np.ceil(3 * sigma_px)) + 1
    H, W = mask.shape
    y0, y1 = max(by - r, 0), min(by + bh + r, H)
    x0, x1 = max(bx - r, 0), min(bx + bw + r, W)
    m = mask[y0:y1, x0:x1]
    a = cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigma_px)
    a = np.minimum(2.0 * a, 1.0)                      # interior stays 1; only the rim mixes
    crop, fcrop = out[y0:y1, x0:x1], fg[y0:y1, x0:x1]
    rim = np.nonzero(m & (a < 1.0))
    ar = a[rim][:, None]
    mixed = np.clip(ar * fcrop[rim] + (1 - ar) * bg[y0:y1, x0:x1][rim] + 0.5, 0, 255).astype(np.uint8)
    np.copyto(crop, fcrop, where=m[..., None])
    crop[rim] = mixed
    return out


def _render_instances(ctx: GenContext, rng: np.random.Generator,
                      poses: list) -> tuple[np.ndarray, render.RenderOutput]:
    """The colour image (H, W, 3) uint8 and the rendered frame of ``poses``, randomly lit."""
    cfg = ctx.cfg.render
    lighting = sample_lighting(rng, cfg.lighting, poses[0][2])
    materials = [sample_material(rng, cfg.material) for _ in poses]
    out = ctx.renderer.render(poses, ctx.K, lighting=lighting, materials=materials)
    if out.color is None:
        raise render.RendererError("the renderer returned no colour image")
    return out.color, out


def _instances(ctx: GenContext, poses: list, out: render.RenderOutput) -> list:
    insts = []
    for j, (oid, R, t) in enumerate(poses):
        insts.append(Instance(obj_id=oid, R_m2c=R, t_m2c=t, mask=out.masks[j], mask_visib=out.masks_visib[j],
                              kpts_2d=project_points(ctx.kpts_3d[oid], R, t, ctx.K),
                              bbox_obj=bbox_obj(ctx.hull[oid], R, t, ctx.K)))
    return insts


def rendered_frame(ctx: GenContext, rng: np.random.Generator, obj_id: int) -> Frame:
    """One object at a sampled pose, randomly lit, over a random training background."""
    R, t = ctx.samplers[obj_id].sample(rng)
    poses = [(obj_id, R, t)]
    color, out = _render_instances(ctx, rng, poses)
    bg = ctx.backgrounds.sample(rng)
    rgb = blend_over(color, out.masks[0], bg, ctx.cfg.render.edge_blend_px, in_place=True)
    return Frame(rgb=rgb, K=ctx.K.copy(), instances=_instances(ctx, poses, out), depth=out.depth)


def _radius(ctx: GenContext, oid: int) -> float:
    return float(np.linalg.norm(ctx.hull[oid], axis=1).max())


def _multi_object_frame(ctx: GenContext, rng: np.random.Generator, backgrounds, max_tries: int) -> Frame:
    oids = sorted(ctx.meshes)
    poses: list[tuple[int, np.ndarray, np.ndarray]] = []
    for oid in oids:
        for _ in range(max_tries):
            R, t = ctx.samplers[oid].sample(rng)
            if all(np.linalg.norm(t - t2) > _radius(ctx, oid) + _radius(ctx, o2) for o2, _, t2 in poses):
                break
        poses.append((oid, R, t))
    color, out = _render_instances(ctx, rng, poses)
    bg = backgrounds.sample(rng)
    union = np.asarray(out.masks.any(axis=0))
    rgb = blend_over(color, union, bg, ctx.cfg.render.edge_blend_px, in_place=True)
    return Frame(rgb=rgb, K=ctx.K.copy(), instances=_instances(ctx, poses, out), depth=out.depth)


def test_frame(ctx: GenContext, rng: np.random.Generator, max_tries: int = 50) -> Frame:
    """Every object of the set once, each at a fresh pose, rendered together (true occlusion) over a
    test background. Poses whose bounding spheres intersect are redrawn, so objects never interpenetrate."""
    return _multi_object_frame(ctx, rng, ctx.test_backgrounds, max_tries)


def val_frame(ctx: GenContext, rng: np.random.Generator, max_tries: int = 50) -> Frame:
    """A frame of the val split: made as :func:`test_frame` (the same draws from ``rng``), over a val
    background (``ctx.val_backgrounds``: the test split's held-out photos, or a procedural pool of its own)."""
    bg = ctx.val_backgrounds if ctx.val_backgrounds is not None else ctx.test_backgrounds
    return _multi_object_frame(ctx, rng, bg, max_tries)
