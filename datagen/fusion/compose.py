"""Cut-and-paste fusion: several objects cut out of source images and pasted onto a background, with
exact poses (docs/design.md, Splits: "Fusion is exact").

A cut-out is moved by rotating the camera about its centre, never by shifting or scaling it: for a camera
rotation R (x_cam' = R x_cam) the object's image changes exactly by the homography H = K_out R K_src^-1
(K_src: the source image's camera, K_out: the output camera) and its pose becomes R_new = R @ R_m2c,
t_new = R @ t_m2c. R moves the projection of the model origin from its source pixel to a target pixel drawn
uniformly in the image, times an in-plane rotation about the ray through that pixel
(:func:`datagen.scene.poses.camera_rotation_to_pixel`).

Conventions: pixel (u, v) = (column, row), pixel centres at integer coordinates, as ``cv2.projectPoints``
and ``cv2.warpPerspective``; so H is used with OpenCV as it is (only composed with integer ROI offsets).
Units: millimetres for poses, pixels for images.

Per image (:func:`fused_frame`): a background; every object of the set at most once (by default all of them,
as in PVNet), plus optional unannotated distractor cut-outs: objects of the source split that the pipeline
does not have (``distractors``), and renders of distractor meshes (``mesh_distractors``: procedural shapes or
a folder of meshes, :mod:`datagen.fusion.mesh_cutouts`). Instances are pasted far to near (by t_new z,
largest first). The full mask of an instance is its warped cut-out mask (within the image); its visible
mask is the full mask minus the union of the full masks of every instance pasted over it, exactly. Placements
are drawn first (only masks are warped), every annotated instance is checked (truncation, visible fraction)
and a failing one is redrawn alone while all are rechecked, then the images are warped, photometrically
varied and blended in. Fused frames have no depth.

Blending (``train_fuse.blending``, one mode drawn per image, :data:`BLEND_MODES`):

- ``none``: hard paste of the mask.
- ``gaussian``: alpha ramps from 0 at the mask edge to 1 inside (alpha = 2 * blur(mask) - 1, sigma drawn in
  [0.5, 1.5] px), never outside the mask, so no pixel of the source background leaks in.
- ``box``: the same with a box filter (size 3..7 px).
- ``motion``: the cut-out and its alpha are blurred with a random linear kernel (length 3..9 px, any
  direction), premultiplied, so the object smears over its surroundings as under camera motion.
- ``poisson``: Poisson image editing (:func:`poisson_blend`: the guided interpolation of
  ``cv2.seamlessClone`` NORMAL_CLONE, solved with a sine transform; seamlessClone itself takes 45 ms for a
  150 px cut-out here, 2 to 3 ms this way), the result kept only inside the mask. Like seamlessClone it pins
  the solution to the destination on a rectangle around the mask, which must lie inside the image: an
  instance whose mask comes within :data:`POISSON_MARGIN` px of the image border (a truncated one) is blended
  with ``gaussian`` instead (:attr:`FusedImage.modes` tells which mode each instance got).

The masks stay the hard warped masks whatever the blending; only the rgb changes.

Warps: the image with linear interpolation; the mask (0/255) with linear interpolation thresholded at one
half, which places the warped boundary to sub-pixel accuracy (nearest-neighbour warping moves it by up to half
a pixel: against fresh renders at the new pose, mean IoU 0.981 nearest, 0.984 linear on 50-80 px objects).
Only the region the cut-out covers is warped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config.pipeline import FuseConfig
from ..frame import Frame, Instance
from ..geometry import bbox_obj, project_points
from .blend import paste
from .mesh_cutouts import mesh_distractor_pool
from .placement import Placement, paste_order, place_cutout, visible_fractions
from .source import ComposeError, SourceInstance, SourcePool, get_pool

log = logging.getLogger(__name__)

__all__ = ["FusedImage", "fuse", "fused_frame", "MAX_TRIES"]

#: placements drawn for one instance (truncation and visibility redraws together) before it is dropped
MAX_TRIES = 20


# ----------------------------------------------------------------------------------------------- frames


class _Placer:
    """Draws placements (target pixel, in-plane angle) for cut-outs, counting tries per instance."""

    def __init__(self, ctx, pool: SourcePool, rng: np.random.Generator):
        self.K = ctx.K
        self.W, self.H = ctx.cfg.camera.width, ctx.cfg.camera.height
        lo, hi = ctx.cfg.poses.inplane_deg
        self.inplane = (np.deg2rad(float(lo)), np.deg2rad(float(hi)))
        self.max_trunc = ctx.cfg.train_fuse.max_truncation
        self.pool, self.rng = pool, rng

    def draw(self, src: SourceInstance, annotated: bool, tries_left: int) -> tuple[Placement | None, int]:
        """Up to ``tries_left`` draws until the truncation is acceptable; (placement or None, draws used)."""
        cut = self.pool.cutout(src)
        for k in range(tries_left):
            uv = (self.rng.uniform(-0.5, self.W - 0.5), self.rng.uniform(-0.5, self.H - 0.5))
            ang = self.rng.uniform(*self.inplane)
            p = place_cutout(src, cut, self.K, self.W, self.H, uv, ang, annotated)
            if p is not None and p.truncation <= self.max_trunc:
                return p, k + 1
        return None, tries_left


def _choose_objects(objects: list, fc: FuseConfig, rng: np.random.Generator) -> list:
    lo, hi = (int(v) for v in fc.instances_per_image)
    if (lo, hi) == (0, 0):
        return list(objects)
    n = min(int(rng.integers(lo, hi + 1)), len(objects))
    return sorted(int(o) for o in rng.choice(np.asarray(objects), size=n, replace=False))


def _place_all(placer: _Placer, sources: list, annotated: list, fc: FuseConfig) -> list:
    """Placements of every instance (None: dropped) after the truncation and visibility checks."""
    redraw = fc.on_low_visibility == "redraw"
    tries = [0] * len(sources)
    placed: list = []
    for i, (src, ann) in enumerate(zip(sources, annotated)):
        budget = MAX_TRIES if (redraw or not ann) else 1
        p, used = placer.draw(src, ann, budget)
        tries[i] = used
        if p is None:
            log.debug("fused frame: %s cut-out of object %d dropped (truncation above %g in %d draws)",
                      "annotated" if ann else "distractor", src.obj_id, fc.max_truncation, used)
        placed.append(p)
    while True:
        live = [i for i, p in enumerate(placed) if p is not None]
        vf = visible_fractions([placed[i] for i in live])
        failing = sorted((v, live[k]) for k, v in vf.items() if v < fc.min_visible_fraction)
        if not failing:
            return placed
        if not redraw:
            for _, i in failing:
                log.debug("fused frame: object %d dropped (visible fraction below %g)", sources[i].obj_id,
                          fc.min_visible_fraction)
                placed[i] = None
            continue                                 # dropping only uncovers others; recheck once more
        _, i = failing[0]
        left = MAX_TRIES - tries[i]
        p, used = placer.draw(sources[i], True, left) if left > 0 else (None, 0)
        tries[i] += used
        if p is None:
            log.debug("fused frame: object %d dropped after %d draws (visible fraction below %g or "
                      "truncation above %g)", sources[i].obj_id, tries[i], fc.min_visible_fraction,
                      fc.max_truncation)
        placed[i] = p


@dataclass
class FusedImage:
    """What :func:`fuse` made: the frame, every placement in paste order (far to near; annotated and
    distractors, so an occlusion can be traced) and the blending mode each placement got."""
    frame: Frame
    placements: list
    modes: list
    mode: str


def fuse(ctx, rng: np.random.Generator, root: str | Path | None = None) -> FusedImage:
    """One fused image with its placements; see :func:`fused_frame`."""
    fc = ctx.cfg.train_fuse
    pool = get_pool(ctx, root)
    W, H = ctx.cfg.camera.width, ctx.cfg.camera.height
    out = ctx.backgrounds.sample(rng)
    if out.shape != (H, W, 3) or out.dtype != np.uint8:
        raise ComposeError(f"background source gave an image of shape {out.shape} {out.dtype}, expected "
                           f"({H}, {W}, 3) uint8")
    if not out.flags.writeable or not out.flags.c_contiguous or out.base is not None:
        out = np.array(out, order="C")
    mode = str(fc.blending[int(rng.integers(len(fc.blending)))])
    objs = _choose_objects(pool.objects, fc, rng)
    sources = [pool.sources[o][int(rng.integers(len(pool.sources[o])))] for o in objs]
    annotated = [True] * len(sources)
    for _ in range(fc.distractors):
        sources.append(pool.distractors[int(rng.integers(len(pool.distractors)))])
        annotated.append(False)
    if fc.mesh_distractors.on:          # drawn only when on, so that other settings keep their images
        rendered = mesh_distractor_pool(ctx, pool)
        lo, hi = (int(v) for v in fc.mesh_distractors.count)
        for _ in range(int(rng.integers(lo, hi + 1))):
            sources.append(rendered[int(rng.integers(len(rendered)))])
            annotated.append(False)
    placer = _Placer(ctx, pool, rng)
    placed = [p for p in _place_all(placer, sources, annotated, fc) if p is not None]
    placed = [placed[i] for i in paste_order(placed)]
    modes = [paste(out, p, pool.cutout(p.src), mode, rng, fc) for p in placed]

    # visible masks: walk near to far, removing what the nearer instances cover
    occ = np.zeros((H, W), bool)
    result = {}
    for p in reversed(placed):
        h, w = p.mask.shape
        full = np.zeros((H, W), bool)
        full[p.y0:p.y0 + h, p.x0:p.x0 + w] = p.mask
        if p.annotated:
            oid = p.src.obj_id
            result[oid] = Instance(obj_id=oid, R_m2c=p.R_m2c, t_m2c=p.t_m2c, mask=full, mask_visib=full & ~occ,
                                   kpts_2d=project_points(ctx.kpts_3d[oid], p.R_m2c, p.t_m2c, ctx.K),
                                   bbox_obj=bbox_obj(ctx.hull[oid], p.R_m2c, p.t_m2c, ctx.K))
        occ |= full
    frame = Frame(rgb=out, K=np.asarray(ctx.K, np.float64).copy(),
                  instances=[result[o] for o in sorted(result)], depth=None)
    return FusedImage(frame=frame, placements=placed, modes=modes, mode=mode)


def fused_frame(ctx, rng: np.random.Generator, root: str | Path | None = None) -> Frame:
    """One fused image: cut-outs of the objects of the set (each at most once; all of them unless
    ``instances_per_image`` says otherwise), ``distractors`` unannotated cut-outs of the source split's other
    objects and ``mesh_distractors`` rendered ones (:mod:`datagen.fusion.mesh_cutouts`), moved by exact camera
    rotations and pasted far to near over a random training background.

    Args: ctx: the process's :class:`datagen.render.context.GenContext`; rng: the image's generator (every draw
    comes from it, so the frame depends on the seed and the source split alone); root: the dataset being
    generated, whose ``train_render`` is the default source (default ``ctx.cfg.output``).
    Returns: a :class:`datagen.frame.Frame`: rgb (H, W, 3) uint8 RGB, K = ctx.K (3, 3) px, depth None, and
    the annotated instances sorted by object id, each with its new pose (R_m2c (3, 3), t_m2c (3,) mm), full
    mask (H, W) bool (its warped cut-out within the image), visible mask (the full mask minus the full masks
    of every instance, distractors included, pasted over it), kpts_2d (K, 2) px and bbox_obj [x, y, w, h].
    Raises: :class:`ComposeError` for bad fusion settings or an unusable source split.
    """
    return fuse(ctx, rng, root).frame
