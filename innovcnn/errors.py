"""The one error base class of innovcnn: every error it raises for bad input, data, checkpoints or devices
derives from :class:`InnovcnnError` (and from ValueError, as before), so the ``innovcnn`` command catches them
all and prints one line. The errors of training and of evaluation (and prediction) are defined here, as both
stages and the pipeline raise them."""

from __future__ import annotations

__all__ = ["InnovcnnError", "TrainError", "EvaluationError"]


class InnovcnnError(ValueError):
    """Bad input, data, checkpoint or device; the message is one line naming what is at fault."""


class TrainError(InnovcnnError):
    """Training cannot start: bad data, bad checkpoint, unavailable device. One-line message."""


class EvaluationError(InnovcnnError):
    """Evaluation or prediction cannot start (no data, no checkpoint, units that disagree); one line."""
