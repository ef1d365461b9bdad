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


class OutputRefused(QuadflowError):
    """quadflow will not write to an output path without being told to (it holds files quadflow did not write).

    The message names the path and says how to override; the override is spelt for the caller: ``force=True``
    for the library (``str(e)``), the command-line flag for the CLI (:meth:`message_for`). ``message`` holds the
    text with a ``{override}`` placeholder.
    """

    def __init__(self, path: str | Path, message: str, *, override_api: str = "force=True",
                 override_cli: str = "--force") -> None:
        self.path = Path(path)
        self.message = message
        self.override_api, self.override_cli = override_api, override_cli
        super().__init__(self.message_for(cli=False))

    def message_for(self, *, cli: bool) -> str:
        """The message with the override spelt for the command line (``cli``) or the library."""
        return self.message.replace("{override}", self.override_cli if cli else self.override_api)


class OutputLocked(QuadflowError):
    """Another process is writing into the same output folder (its lock file is held)."""

    def __init__(self, folder: str | Path, holder: str, lock_file: str | Path) -> None:
        self.folder, self.holder, self.lock_file = Path(folder), holder, Path(lock_file)
        super().__init__(f"{self.folder}: another quadflow batch is writing into this folder ({holder}); wait for "
                         "it to finish or choose another output folder (-o DIR). The lock is released when that "
                         f"process ends; lock file: {self.lock_file}")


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
