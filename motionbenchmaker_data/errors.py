"""Errors raised by motionbenchmaker_data, each naming the problem and the fix."""

from __future__ import annotations


class MBMDataError(Exception):
    """Base class of every error of this package."""


class DataNotFoundError(MBMDataError, FileNotFoundError):
    """The dataset (or a set or problem of it) is not installed."""


class MalformedFileError(MBMDataError, ValueError):
    """A problem file does not have the structure MoveIt writes.

    Attributes:
        path: the offending file.
        field: dotted path of the offending field inside it.
    """

    def __init__(self, path: str, field: str, reason: str) -> None:
        self.path = str(path)
        self.field = field
        super().__init__(f"{path}: field '{field}': {reason}")
