"""The shipped examples: the demo objects (``assets/``) and the pipelines (``pipelines/``), found in a checkout
or, for an installed wheel, under ``<prefix>/share/innovcnn``; :func:`copy_examples` puts them into a working
folder, where ``pipelines/demo.yaml`` runs as it does in the checkout (its paths are relative to the file).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from ..errors import DatagenError

__all__ = ["examples_root", "copy_examples"]

_ENTRIES = ("pipelines", "assets")


def _complete(root: Path) -> bool:
    return (root / "pipelines" / "demo.yaml").is_file() and (root / "assets" / "objects").is_dir()


def examples_root() -> Path:
    """The folder holding ``pipelines/`` and ``assets/``: the checkout this package runs from, else the
    installation's ``share/innovcnn``."""
    for root in (Path(__file__).resolve().parents[2], Path(sys.prefix) / "share" / "innovcnn"):
        if _complete(root):
            return root
    raise DatagenError(f"the examples (pipelines/, assets/) are neither beside the package nor in "
                       f"{Path(sys.prefix) / 'share' / 'innovcnn'}: reinstall the package")


def copy_examples(dest: str | Path) -> list[Path]:
    """Copy ``pipelines/`` and ``assets/`` into ``dest`` (created); refuses to overwrite either. Returns the
    copied folders."""
    src, dest = examples_root(), Path(dest)
    clash = [dest / e for e in _ENTRIES if (dest / e).exists()]
    if clash:
        raise DatagenError(f"{clash[0]}: already exists; choose an empty folder")
    try:
        dest.mkdir(parents=True, exist_ok=True)
        out = [Path(shutil.copytree(src / e, dest / e)) for e in _ENTRIES]
    except OSError as exc:
        raise DatagenError(f"{dest}: cannot copy the examples there ({exc.strerror or exc})") from None
    return out
