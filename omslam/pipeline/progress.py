"""Progress reporting that the caller passes in (the CLI passes a rich Progress)."""

from __future__ import annotations

from typing import Any, Protocol


class ProgressLike(Protocol):
    """What the pipeline calls: rich's Progress has this shape."""

    def add_task(self, description: str, *args: Any, **kwargs: Any) -> Any: ...

    def advance(self, task_id: Any, advance: float = 1) -> None: ...

    def update(self, task_id: Any, *, description: str) -> None: ...


class NoProgress:
    """Reports nothing (library use, tests, benchmarks)."""

    def add_task(self, description: str, *args: Any, **kwargs: Any) -> int:
        return 0

    def advance(self, task_id: Any, advance: float = 1) -> None:
        return None

    def update(self, task_id: Any, *, description: str) -> None:
        return None


NO_PROGRESS = NoProgress()
