"""User-facing errors: one line that names the file and the problem.

:class:`InputError` is bad input (the CLI exits with status 2); :class:`OutputError` is an output that could
not be written (disk full, no permission, a folder in use by another run; exit status 1). Both survive
pickling, so an error raised in a DataLoader worker or a DDP rank reaches the user as the same one line.
"""

from __future__ import annotations

from os import PathLike


class SnapsegError(Exception):
    """``str(err)`` is a single line ``"<file>: <problem>"`` (or ``"<problem>"`` without a file)."""

    exit_status = 1

    def __init__(self, path: str | PathLike | None, problem: str | None = None):
        if problem is None:  # rebuilt from a message alone: torch re-raises a worker's error as type(msg)
            path, problem = None, _original_line(str(path), type(self).__name__)
        self.path = None if path is None else str(path)
        self.problem = " ".join(str(problem).split())  # always one line
        super().__init__(self.problem if self.path is None else f"{self.path}: {self.problem}")

    def __reduce__(self):  # rebuilt from (path, problem), not from the formatted message
        return type(self), (self.path, self.problem)


class InputError(SnapsegError):
    """Bad user input (malformed file, impossible value, missing image, ...): exit status 2."""

    exit_status = 2


class OutputError(SnapsegError):
    """An output that cannot be written (disk full, file size limit, permission, folder locked): exit 1."""

    exit_status = 1


def _original_line(message: str, name: str) -> str:
    """The error's own line from a DataLoader worker's re-raise message ("Caught X in DataLoader worker
    process N. Original Traceback ... <module>.X: <line>"), else the message itself."""
    marker = f"{name}: "
    for line in reversed(message.strip().splitlines()):
        if marker in line and not line.startswith(" "):
            return line.split(marker, 1)[1]
    return message
