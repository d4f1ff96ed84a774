"""User-facing input errors: one line that names the file and the problem; the CLI exits with status 2."""

from __future__ import annotations

from os import PathLike


class InputError(Exception):
    """Bad user input (malformed file, impossible value, missing image, ...).

    ``str(err)`` is a single line ``"<file>: <problem>"``; the CLI prints it and exits with status 2.
    """

    def __init__(self, path: str | PathLike | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = " ".join(str(problem).split())  # always one line
        super().__init__(self.problem if self.path is None else f"{self.path}: {self.problem}")
