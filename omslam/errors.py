"""omslam's errors: what went wrong, and with which file or setting.

``InputError`` names a file or folder; ``ConfigError`` names a configuration field
(``stride``, ``graph.robust``): the CLI shows the flag that sets it. Both print as one line,
``WHERE: PROBLEM``, and the CLI exits with code 2 without a traceback.
"""

from __future__ import annotations

from pathlib import Path


class OmslamError(Exception):
    """A problem with the user's input, output or settings, reported as one line ``WHERE: PROBLEM``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(str(self))

    def __str__(self) -> str:
        return self.problem if self.path is None else f"{self.path}: {self.problem}"


class InputError(OmslamError):
    """A file or folder that cannot be read or written, or does not hold what it should."""


class ConfigError(OmslamError):
    """A setting with a bad value; ``field`` is its dotted name in the run configuration (or the
    name of the function argument for library calls outside a run)."""

    def __init__(self, field: str, problem: str):
        self.field = field
        super().__init__(field, problem)


class UntrustedCheckpoint(InputError):
    """A checkpoint whose unpickling would run code (it holds objects, not only tensors); loading it
    needs the ``objects.trust_checkpoint`` setting."""


class CacheWarning(UserWarning):
    """A run's cache that is not used: an entry that does not load (a truncated or foreign file),
    or a cache made from other data. What it held is computed again."""
