"""omslam's one error type: what went wrong, and with which file."""

from __future__ import annotations

from pathlib import Path


class OmslamError(Exception):
    """A problem with the user's input or output, reported as one line ``PATH: PROBLEM``.

    The CLI prints it without a traceback and exits with code 2.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(str(self))

    def __str__(self) -> str:
        return self.problem if self.path is None else f"{self.path}: {self.problem}"
