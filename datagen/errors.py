"""The error base class of datagen, at the bottom of its layers: every module's own error class derives from
:class:`DatagenError`, so the ``datagen`` command catches one class. This module imports nothing of datagen.
"""

from __future__ import annotations

__all__ = ["DatagenError"]


class DatagenError(Exception):
    """Base class of every error datagen reports to its user: bad input or a run that cannot go on. The
    message is one line naming the file, key or value and the way out; the CLI prints it and exits 2."""
