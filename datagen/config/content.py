"""What of a dataset's recorded config lasts across datagen versions: the settings a newer datagen adds without
changing a byte are left out, so that a dataset resumed by a newer datagen (which rewrites its ``dataset.yaml``
with the new keys) is still the data a training run was made on (innovcnn's data digest; docs/design.md,
Training runs)."""

from __future__ import annotations

from .pipeline import PipelineConfig, content_settings, key_under, to_dict
from .splits import PHYSICS, SPLITS

__all__ = ["ADDED_KEYS", "lasting_content_settings", "unread_sections"]

#: keys of a split's section added after datagen first wrote that section: a dataset.yaml without one (an older
#: datagen's) was made as the key's default makes it
ADDED_KEYS = ("test.kind", "val.kind", "train_fuse.mesh_distractors")

#: the section whose settings the physics scenes of every split read (``test`` / ``val`` with ``kind: physics``)
_PHYSICS_SECTION = "train_physics"


def lasting_content_settings(config: dict) -> dict:
    """The content settings (:func:`datagen.config.pipeline.content_settings`, {dotted key: value}) of a
    resolved config (a ``dataset.yaml``'s ``config``) less what an older datagen's dataset.yaml may lack and
    that changes no byte: each setting under :data:`ADDED_KEYS` at its default, and the section of a split that
    has no images (count 0; the physics section only where no split makes physics scenes)."""
    flat = content_settings(config)
    defaults = content_settings(to_dict(PipelineConfig(objects=[])))
    empty = unread_sections(flat)
    missing = object()
    return {k: v for k, v in flat.items()
            if not (key_under(k, empty) or (key_under(k, ADDED_KEYS) and defaults.get(k, missing) == v))}


def unread_sections(flat: dict) -> list[str]:
    """The splits of ``flat`` (:func:`datagen.config.pipeline.content_settings` of a resolved config) whose
    section no image reads: count 0, and for the physics section, no split with images makes physics scenes.
    Their settings made no byte of the dataset."""
    physics_used = any(flat.get(f"{s}.kind") == PHYSICS and flat.get(f"{s}.count") != 0 for s in SPLITS)
    return [s for s in SPLITS if flat.get(f"{s}.count") == 0 and not (s == _PHYSICS_SECTION and physics_used)]
