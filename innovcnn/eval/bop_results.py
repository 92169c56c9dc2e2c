"""Pose results in the BOP19 CSV format that the BOP toolkit scores unchanged.

One line per estimate: ``scene_id,im_id,obj_id,score,R,t,time`` with R the 9 numbers of the model-to-camera
rotation, row-major, separated by spaces, t in mm (3 numbers, spaces), ``time`` the seconds spent on the whole
image (the same for every estimate of an image). Files are named ``METHOD_DATASET-SPLIT.csv``; METHOD must not
contain ``_`` and DATASET not ``-`` (the toolkit splits the name on them).
"""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path

import numpy as np

from ..errors import InnovcnnError

__all__ = ["BopResultsError", "result_name", "format_bop19_csv", "write_bop19_csv", "read_bop19_csv",
           "rows_from_evaluation"]

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


class BopResultsError(InnovcnnError):
    """A results file cannot be written or read; one line naming the file."""


def result_name(method: str, dataset: str, split: str) -> str:
    """``METHOD_DATASET-SPLIT.csv``, with characters the toolkit would split on replaced."""
    method = re.sub(r"[^A-Za-z0-9-]+", "-", method).strip("-") or "method"
    dataset = re.sub(r"[^A-Za-z0-9]+", "", dataset) or "dataset"
    split = re.sub(r"[^A-Za-z0-9_]+", "", split) or "test"
    return f"{method}_{dataset}-{split}.csv"


def format_bop19_csv(rows: list[dict]) -> str:
    """The CSV text of estimates {scene_id, im_id, obj_id, score, R (3, 3), t (3,) mm, time s}; estimates whose
    R is None (no pose) are left out, as the toolkit expects."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(HEADER)
    for r in rows:
        if r.get("R") is None:
            continue
        R = np.asarray(r["R"], np.float64).reshape(9)
        t = np.asarray(r["t"], np.float64).reshape(3)
        w.writerow([int(r["scene_id"]), int(r["im_id"]), int(r["obj_id"]), f"{float(r.get('score', 1.0)):.6f}",
                    " ".join(repr(float(v)) for v in R), " ".join(repr(float(v)) for v in t),
                    f"{float(r.get('time', -1.0)):.6f}"])
    return buf.getvalue()


def write_bop19_csv(path: str | Path, rows: list[dict]) -> Path:
    """Write :func:`format_bop19_csv` of ``rows`` to ``path`` atomically: a failed write (a full disk) keeps the
    previous file and raises :class:`BopResultsError` naming ``path``."""
    from .report import write_file
    return write_file(path, format_bop19_csv(rows), error=BopResultsError)


def read_bop19_csv(path: str | Path) -> list[dict]:
    """Read a BOP19 CSV back: dicts with R (3, 3) and t (3,) float64."""
    path = Path(path)
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise BopResultsError(f"{path}: cannot be read ({exc.strerror})") from None
    out = []
    for i, r in enumerate(rows, start=2):
        try:
            out.append({"scene_id": int(r["scene_id"]), "im_id": int(r["im_id"]), "obj_id": int(r["obj_id"]),
                        "score": float(r["score"]), "R": np.array(r["R"].split(), np.float64).reshape(3, 3),
                        "t": np.array(r["t"].split(), np.float64).reshape(3), "time": float(r["time"])})
        except (KeyError, ValueError, AttributeError) as exc:
            raise BopResultsError(f"{path}: line {i} is not a BOP19 result ({exc})") from None
    return out


def rows_from_evaluation(results: list, model: str) -> list[dict]:
    """The estimates of :func:`innovcnn.eval.evaluate.evaluate_object` results (one per object) for ``model``
    ('pvnet' or 'innov'), with ``time`` the image's total over the objects evaluated on it."""
    rows = []
    per_image: dict = {}
    for res in results:
        for r in res.get(model) or []:
            key = (r["scene_id"], r["im_id"])
            per_image[key] = per_image.get(key, 0.0) + float(r.get("time_s", 0.0))
            rows.append({"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": res["obj_id"], "score": 1.0,
                         "R": r["R"], "t": r["t"]})
    for r in rows:
        r["time"] = per_image[(r["scene_id"], r["im_id"])]
    return rows
