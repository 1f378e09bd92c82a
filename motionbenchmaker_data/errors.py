"""Errors raised by motionbenchmaker_data, each naming the problem and the fix."""

from __future__ import annotations


class MBMDataError(Exception):
    """Base class of every error of this package."""


class DataNotFoundError(MBMDataError, FileNotFoundError):
    """The dataset (or a set or problem of it) is not installed."""


class MalformedFileError(MBMDataError, ValueError):
    """A problem file does not have the structure MoveIt writes (or MotionBenchMaker's values).

    Attributes:
        path: the offending file.
        field: dotted path of the offending field inside it (``<document>`` for the file as a whole).
        reason: what is wrong with it.
        hint: how to fix it ("" if the reason says it all).
    """

    def __init__(self, path: str, field: str, reason: str, hint: str = "") -> None:
        self.path = str(path)
        self.field = field
        self.reason = reason
        self.hint = hint
        super().__init__(f"{path}: field '{field}': {reason}" + (f". {hint}" if hint else ""))

    def __reduce__(self):  # picklable across worker processes despite the extra __init__ arguments
        return type(self), (self.path, self.field, self.reason, self.hint)


class CorruptedFileError(MalformedFileError, DataNotFoundError):
    """An installed problem file is broken (edited or damaged after installation): the problem is not usable.

    It is a ``DataNotFoundError`` too, so callers that handle "data not installed" handle it the same way.
    """


class InvalidDatasetError(MBMDataError):
    """``install`` found bad files in the source; nothing was installed.

    Attributes:
        problems: one ``(set name, problem index, error)`` per bad file (index 0: a set-level error).
    """

    MAX_LISTED = 20

    def __init__(
        self, source: str, problems: list[tuple[str, int, MBMDataError]], shown_as: tuple[str, str] = ("", "")
    ) -> None:
        """``shown_as``: (prefix, replacement) for the file paths in the message (an extracted archive's folder)."""
        self.problems = problems
        lines = [f"  {s} problem {i}: {e}" if i else f"  {s}: {e}" for s, i, e in problems[: self.MAX_LISTED]]
        if shown_as[0]:
            lines = [line.replace(*shown_as) for line in lines]
        if len(problems) > self.MAX_LISTED:
            lines.append(f"  ... and {len(problems) - self.MAX_LISTED} more")
        super().__init__(
            f"{source}: {len(problems)} bad file(s), nothing was installed (a previous installation is unchanged):\n"
            + "\n".join(lines)
            + "\nFix or remove those files (or pass the original MotionBenchMaker data) and run the install again."
        )
