"""Progress callbacks ``(task, done, total)`` rendered as terminal bars for the CLI."""

from __future__ import annotations

import sys
from typing import Any


class Bars:
    """One tqdm bar per task name; a new task closes the previous bar. Silent when disabled."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled and sys.stderr is not None
        self._bar: Any = None
        self._task: str | None = None

    def __call__(self, task: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        if task != self._task:
            self.close()
            self._task = task
            self._bar = tqdm(total=total or None, desc=task, unit="step", leave=True,
                             dynamic_ncols=True, file=sys.stderr)
        if self._bar is not None:
            if total and self._bar.total != total:
                self._bar.total = total
            self._bar.n = done
            self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
        self._task = None
