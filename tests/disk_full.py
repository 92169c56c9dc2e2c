"""A full disk for tests: the next write to a matching file raises OSError(ENOSPC) after the file was opened
(and so truncated), as a full disk does to ``open(path, "w").write(...)``.

``disk_full(monkeypatch, folder, pattern)`` patches Python's ``open`` (``builtins.open`` and ``io.open``, which
``Path.write_text``/``write_bytes`` and ``os.fdopen`` call; a descriptor is named through /proc) for files
under ``folder`` whose name matches the glob ``pattern``, opened for writing; the other files of the process
are untouched. Returns a dict whose ``"failed"`` lists the paths whose write failed. (cv2.imwrite writes from
C and is not reached: on a full disk it returns False, which the code it replaced never checked.)
"""
from __future__ import annotations

import builtins
import errno
import fnmatch
import io
import os
from pathlib import Path

__all__ = ["disk_full"]


class _FullFile:
    """A file object whose next writes fail with ENOSPC while ``state["left"]`` > 0; the rest delegates."""

    def __init__(self, fh, path: str, state: dict):
        self._fh, self._path, self._state = fh, path, state

    def write(self, data):
        if self._state["left"] > 0:
            self._state["left"] -= 1
            self._state["failed"].append(self._path)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)

    def __iter__(self):
        return iter(self._fh)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._fh.close()
        return False


def _file_path(file) -> Path:
    """The resolved path of a file name or of an open descriptor (``os.fdopen`` opens descriptors)."""
    if isinstance(file, int):
        return Path(os.readlink(f"/proc/self/fd/{file}")).resolve()
    return Path(os.fsdecode(file)).resolve()


def disk_full(monkeypatch, folder, pattern: str = "*", times: int = 1) -> dict:
    """The next ``times`` writes to files under ``folder`` named like ``pattern`` fail with ENOSPC."""
    folder = Path(folder).resolve()
    real_open = builtins.open
    state = {"left": times, "failed": []}

    def fake_open(file, mode="r", *args, **kwargs):
        fh = real_open(file, mode, *args, **kwargs)
        if not any(c in mode for c in "wax+"):
            return fh
        p = _file_path(file)
        if folder in p.parents and fnmatch.fnmatch(p.name, pattern):
            return _FullFile(fh, str(p), state)
        return fh

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    return state
