"""Which samples of a split are scored: a BOP targets file (``test_targets_bop19.json``) and the per-object
image lists of LINEMOD papers (``test.txt``, ``train.txt``)."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import InnovcnnError

__all__ = ["SelectionError", "read_image_list", "target_indices"]


class SelectionError(InnovcnnError):
    """A targets file or image list that cannot be read or names an image the split does not have."""


def read_image_list(path: str | Path) -> set[int]:
    """Image ids of a LINEMOD-style split file: one per line, a number or a file name whose stem is one
    (``000123``, ``123``, ``rgb/000123.png``, ``JPEGImages/000123.jpg``); blank lines and ``#`` comments skipped."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise SelectionError(f"{path}: cannot read the image list ({exc.strerror or exc})") from None
    ids = set()
    for n, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        stem = Path(line.replace("\\", "/")).stem
        if not stem.isdigit():
            raise SelectionError(f"{path}:{n}: {line!r} is not an image id")
        ids.add(int(stem))
    return ids


def target_indices(ds, obj_id: int, targets_file: str | None, image_list: str | None = None
                   ) -> list[int]:
    """Sample indices of ``ds`` (a :class:`innovcnn.data.dataset.PoseDataset`) to score: all, or those in the
    images that a BOP ``test_targets_bop19.json`` lists for ``obj_id`` (entries {"scene_id", "im_id", "obj_id",
    "inst_count"}), and of those the images whose id ``image_list`` holds (:func:`read_image_list`). A listed
    image that the split does not have is an error."""
    have = {(scene, im) for _, scene, im in ds.images}
    keep = None
    if targets_file:
        path = Path(targets_file)
        try:
            entries = json.loads(path.read_text())
            keep = {(int(e["scene_id"]), int(e["im_id"])) for e in entries if int(e["obj_id"]) == obj_id}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SelectionError(f"{path}: not a readable BOP test targets file ({exc})") from None
        missing = sorted(keep - have)
        if missing:
            raise SelectionError(f"{path}: names image {missing[0][1]} of scene {missing[0][0]}, which the split "
                                  f"'{ds.splits[0]}' of {ds.root} does not have ({len(missing)} such)")
    ids = None
    if image_list:
        ids = read_image_list(image_list)
        missing_ids = sorted(ids - {im for _, im in have})
        if missing_ids:
            raise SelectionError(f"{image_list}: names image {missing_ids[0]}, which the split '{ds.splits[0]}' of "
                                  f"{ds.root} does not have ({len(missing_ids)} such)")
    out = []
    for i in range(len(ds)):
        w = ds.info(i)
        if keep is not None and (w["scene_id"], w["im_id"]) not in keep:
            continue
        if ids is not None and w["im_id"] not in ids:
            continue
        out.append(i)
    return out
