"""The error types of quadflow.

Every error a user can cause derives from :class:`QuadflowError`, so the CLI can catch one type, print the
message and exit with a meaningful code instead of a traceback. Messages name the thing that is wrong (file,
argument, variable) and, where there is one, the fix.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


class QuadflowError(Exception):
    """Base class of every error quadflow raises on bad input or a failed operation."""


class ConfigError(QuadflowError, ValueError):
    """An argument, option or parameter value is invalid (unknown name, out of range, inconsistent)."""


class FlightError(QuadflowError, ValueError):
    """A Flight dataset is malformed (time base, NaNs, missing columns, unknown units) or its file is bad."""


class FMUError(QuadflowError):
    """An FMU is missing, is not an FMU, cannot be built, or failed while being stepped."""


class MappingError(QuadflowError):
    """A variable-name mapping between an FMU and the quadrotor model is wrong."""


class IdentificationError(QuadflowError):
    """An identifier cannot run on the given flight and settings."""


class LogReadError(QuadflowError):
    """A flight log cannot be read or holds no usable data.

    Parameters
    ----------
    path
        The log file.
    problem
        What is wrong, in words.
    looked_for
        Message types or fields that were searched for.
    found
        Message types or fields that the file does hold.
    """

    def __init__(
        self,
        path: str | Path,
        problem: str,
        looked_for: Iterable[str] = (),
        found: Iterable[str] = (),
    ) -> None:
        self.path = Path(path)
        self.problem = problem
        self.looked_for = tuple(looked_for)
        self.found = tuple(found)
        msg = f"{self.path}: {problem}"
        if self.looked_for:
            msg += f"; looked for: {', '.join(self.looked_for)}"
        if self.found:
            shown = sorted(self.found)
            extra = f" (+{len(shown) - 40} more)" if len(shown) > 40 else ""
            msg += f"; found: {', '.join(shown[:40])}{extra}"
        super().__init__(msg)
