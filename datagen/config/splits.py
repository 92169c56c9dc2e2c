"""The split registry: every split of a dataset is one :class:`Split` entry of :data:`SPLITS`, and every place
that lists splits (the shard plan, seeds, scene numbering, the count and scene checks, depth, the phases, the
dataset layout, ``datagen inspect``, the command's count flags) reads it. A new split is one entry here, its
config section (:class:`datagen.config.pipeline.PipelineConfig`) and its frame maker (docs/design.md, Splits).

Seeds: image ``i`` of object ``o`` in split ``s`` draws all its randomness from
``numpy.random.default_rng([seed, o, SPLITS[s].code, i])`` (``o = 0`` for multi-object splits): the codes
are never renumbered (docs/design.md, Seeds and determinism).

Scene numbering: scene folders have 6-digit names (BOP). A per-object split puts object ``o``'s image ``i`` in
scene ``o * SCENES_PER_OBJECT + i // scene_size``, a multi-object split in scene ``i // scene_size``. A physics
split (``train_physics``, and ``test`` / ``val`` with ``kind: physics``) has scenes of ``train_physics.views``
images, each one shard (:meth:`Split.scene_size`, :meth:`Split.shard_size`): image ``i`` is view ``i % views``
of simulated scene ``i // views``, whose own randomness comes from ``default_rng([seed, 0, code, scene,
attempt])`` (docs/design.md, Physics scenes).

The frame makers are named, not imported: ``"module:function"`` strings that :meth:`Split.frame` imports when it
is called. The config layer must not import the renderer or fusion, which are layers above it (the layering is
checked by tests/test_layers.py); this module imports nothing of datagen.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

__all__ = ["Split", "SPLITS", "PHASES", "RENDER", "FUSE", "PHYSICS", "TRAINING_SPLITS", "MAX_SCENE_ID",
           "SCENES_PER_OBJECT", "scene_count", "makes_physics_scenes"]

#: scene folders have 6-digit names (BOP); per-object splits number object o's scenes o * 1000 + n
MAX_SCENE_ID = 999_999
SCENES_PER_OBJECT = 1000

#: the phases of a run, in order: the rendered splits first, then those cut out of a finished split
RENDER, FUSE = "render", "fuse"
PHASES = (RENDER, FUSE)

#: the ``kind`` of a ``test`` / ``val`` section whose images are physics scenes
PHYSICS = "physics"


@dataclass(frozen=True)
class Split:
    """One split of a dataset.

    name: its folder and its config section (``<name>.count`` images). code: its seed code (never
    renumbered). short: its word in the command's count flag (``--<short>``) and in messages ("the
    <short> split"). help: the flag's help. per_object: one object per image, ``count`` images of every
    object, scenes numbered per object. depth: its images have depth files. phase: :data:`RENDER` (rendered
    at sampled poses) or :data:`FUSE` (cut out of a finished split, so made second). train: a training split
    (``export-pvnet`` exports these by default). maker: its frame maker, ``"module:function"``, imported and
    called by :meth:`frame`; maker_args: which of ``obj_id``, ``root`` and ``index`` (the image's index in the
    split) the maker takes (as keywords, after ``ctx`` and ``rng``). kinds: the makers of the section's other
    ``kind`` values, ``((kind, maker, maker_args), ...)``. physics: its images are physics scenes (one scene
    of ``train_physics.views`` images per shard) whatever the kind; a kind :data:`PHYSICS` makes them so too.
    """
    name: str
    code: int
    short: str
    help: str
    per_object: bool
    depth: bool
    phase: str
    train: bool
    maker: str
    maker_args: tuple[str, ...] = ()
    kinds: tuple = ()
    physics: bool = False

    @property
    def count_key(self) -> str:
        """The dotted config key of its image count."""
        return f"{self.name}.count"

    def count(self, cfg) -> int:
        """Its image count in the pipeline ``cfg`` (per object for a per-object split)."""
        return getattr(cfg, self.name).count

    def kind(self, cfg) -> str | None:
        """The section's ``kind`` (None for a section without one)."""
        return getattr(getattr(cfg, self.name), "kind", None)

    def is_physics(self, cfg) -> bool:
        """Are its images physics scenes in the pipeline ``cfg``?"""
        return self.physics or self.kind(cfg) == PHYSICS

    def scene_size(self, cfg) -> int:
        """Images per scene folder: ``train_physics.views`` for physics scenes, else ``generate.scene_size``."""
        return cfg.train_physics.views if self.is_physics(cfg) else cfg.generate.scene_size

    def shard_size(self, cfg) -> int:
        """Images per shard (the unit of work): a whole physics scene, else ``generate.shard_size``."""
        return cfg.train_physics.views if self.is_physics(cfg) else cfg.generate.shard_size

    def scene_size_key(self, cfg) -> str:
        """The setting :meth:`scene_size` reads, as a dotted key."""
        return "train_physics.views" if self.is_physics(cfg) else "generate.scene_size"

    def shard_size_key(self, cfg) -> str:
        """The setting :meth:`shard_size` reads, as a dotted key."""
        return "train_physics.views" if self.is_physics(cfg) else "generate.shard_size"

    def maker_of(self, cfg) -> tuple[str, tuple[str, ...]]:
        """(maker, maker_args) for the section's kind in ``cfg``."""
        kind = self.kind(cfg)
        for k, maker, args in self.kinds:
            if k == kind:
                return maker, args
        return self.maker, self.maker_args

    def frame(self, ctx, rng, obj_id: int, root, index: int = 0):
        """One frame of this split: ``frame(ctx, rng, obj_id, root, index) -> Frame`` (``obj_id``: the image's
        object for a per-object split, else 0; ``root``: the dataset being made; ``index``: the image's index
        in the split, of the object for a per-object split), made by the maker of the section's kind
        (:meth:`maker_of`), imported here when called (the renderer and fusion are above the config layer)."""
        maker, args = self.maker_of(ctx.cfg)
        module, name = maker.split(":")
        make = getattr(importlib.import_module(module), name)
        given = {"obj_id": obj_id, "root": root, "index": index}
        return make(ctx, rng, **{k: given[k] for k in args})

    def first_scene(self, obj_id: int) -> int:
        """The id of the first scene of object ``obj_id``'s images (per-object splits) or of the split."""
        return obj_id * SCENES_PER_OBJECT if self.per_object else 0


def makes_physics_scenes(cfg) -> bool:
    """Does the pipeline ``cfg`` ask for images of physics scenes (a physics split with a nonzero count)?"""
    return any(s.is_physics(cfg) and s.count(cfg) for s in SPLITS.values())


def scene_count(n_images: int, scene_size: int) -> int:
    """Scenes that ``n_images`` images fill, ``scene_size`` to a scene."""
    return -(-int(n_images) // int(scene_size))


#: every split, in the order of the shard plan, the dataset folder and the reports
SPLITS: dict[str, Split] = {s.name: s for s in (
    Split("train_render", 1, "rendered", "rendered images per object", per_object=True, depth=True,
          phase=RENDER, train=True, maker="datagen.render.scenes:rendered_frame", maker_args=("obj_id",)),
    Split("train_fuse", 2, "fused", "fused images (each object appears in each)", per_object=False,
          depth=False, phase=FUSE, train=True, maker="datagen.fusion.compose:fused_frame",
          maker_args=("root",)),        # pasted, not rendered: no depth; cut out of root's rendered split (by default)
    Split("test", 3, "test", "test images", per_object=False, depth=True, phase=RENDER, train=False,
          maker="datagen.render.scenes:test_frame",
          kinds=((PHYSICS, "datagen.render.physics_scenes:test_physics_frame", ("root", "index")),)),
    Split("val", 4, "val", "val images (made like test, with their own seeds)", per_object=False, depth=True,
          phase=RENDER, train=False, maker="datagen.render.scenes:val_frame",
          kinds=((PHYSICS, "datagen.render.physics_scenes:val_physics_frame", ("root", "index")),)),
    Split("train_physics", 5, "physics", "physics-scene images (train_physics.views to a scene)",
          per_object=False, depth=True, phase=RENDER, train=True, physics=True,
          maker="datagen.render.physics_scenes:physics_frame", maker_args=("root", "index")),
)}

#: the training splits, ``datagen export-pvnet``'s default
TRAINING_SPLITS = tuple(name for name, s in SPLITS.items() if s.train)
