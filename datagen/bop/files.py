"""Atomic file writes: the whole file or nothing, through a temporary file in the same folder and a rename.

``<name>.tmp`` is the temporary name (a run's stray-file sweep knows it); ``unique=True`` takes a fresh
``<name>.XXXXXXXX.tmp`` instead, for files that concurrent writers may write at once (mesh and asset files).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_text"]


def atomic_write_bytes(path: str | Path, data: bytes, unique: bool = False) -> None:
    """Write ``data`` to ``path`` (parent folders created); a failure leaves ``path`` as it was and removes the
    temporary file. The rename replaces a symbolic link at ``path`` itself, never the file it points to."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp: str | Path                        # a Path, or mkstemp's str name
    if not unique:
        tmp = path.with_name(path.name + ".tmp")
        if os.path.lexists(tmp):           # a stale temporary file, or a link there: never write through it
            os.unlink(tmp)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)      # the umask applies, as to open()
    else:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        if unique:
            os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:                  # a full disk or an interrupt: no partial temporary file stays
        if os.path.lexists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str, unique: bool = False) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"), unique=unique)
