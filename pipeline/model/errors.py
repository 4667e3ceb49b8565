"""Errors the user can act on: each names the offending field and what to do about it."""

from __future__ import annotations


class BBError(Exception):
    """Base class of every error ``bb`` reports as one line with a non-zero exit code."""

    exit_code = 1


class InputError(BBError, ValueError):
    """Bad task file or parameter: ``field: what is wrong (and the fix)``; exit code 2."""

    exit_code = 2

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class ArtifactError(BBError):
    """A file that is not a (complete) artifact of this project, or of the wrong stage."""

    exit_code = 2


class EnvironmentFault(BBError):
    """The machine refused: a directory that cannot be written or does not exist, a full
    disk, a path of the wrong kind.  ``what: what to do``; exit code 3."""

    exit_code = 3

    def __init__(self, what: str, advice: str) -> None:
        self.what = what
        self.advice = advice
        super().__init__(f"{what}: {advice}")


class RunDirLocked(BBError):
    """Another ``bb`` process holds the run directory's lock and waiting was declined; exit
    code 4 (try again when it has finished)."""

    exit_code = 4
