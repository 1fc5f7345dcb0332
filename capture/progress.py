"""Progress callbacks ``(task, done, total)`` rendered for the CLI: bars on a terminal, a few
plain lines otherwise (a log file or a pipe, where a redrawn bar would write a line per step)."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


class Bars:
    """One tqdm bar per task name on a terminal; a new task closes the previous bar.

    When the stream is not a terminal, each task prints a line when it starts and each time it
    passes another ``every`` share of its total (and when it ends), with the seconds since it
    started. Silent when disabled.
    """

    def __init__(self, enabled: bool = True, stream: TextIO | None = None,
                 every: float = 0.25) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and self.stream is not None
        self.every = every
        self._bar: Any = None
        self._task: str | None = None
        self._started = 0.0
        self._shown = -1  # plain mode: the last share step printed

    def _terminal(self) -> bool:
        isatty = getattr(self.stream, "isatty", None)
        return bool(isatty and isatty())

    def __call__(self, task: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if task != self._task:
            self.close()
            self._task = task
            self._started = time.perf_counter()
            self._shown = -1
            if self._terminal():
                from tqdm import tqdm

                self._bar = tqdm(total=total or None, desc=task, unit="step", leave=True,
                                 dynamic_ncols=True, file=self.stream)
        if self._bar is not None:
            if total and self._bar.total != total:
                self._bar.total = total
            self._bar.n = done
            self._bar.refresh()
            return
        self._plain(task, done, total)

    def _plain(self, task: str, done: int, total: int) -> None:
        step = int(done / total / self.every) if total > 0 else 0
        if step <= self._shown:
            return
        self._shown = step
        count = f"{done}/{total}" if total > 0 else f"{done}"
        seconds = time.perf_counter() - self._started
        print(f"{task}: {count} ({seconds:.1f} s)", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
        self._task = None


class ItemBar:
    """The batch's progress over items, with an ETA and the count of failed items: a tqdm bar
    on a terminal, one line per finished item otherwise. Failed items' error lines are shown
    as they come (above the bar)."""

    def __init__(self, total: int, done: int = 0, failed: int = 0, enabled: bool = True,
                 stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.total, self.done, self.failed, self.start_done = total, done, failed, done
        self._started = time.perf_counter()
        self._bar: Any = None
        isatty = getattr(self.stream, "isatty", None)
        if enabled and isatty and isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, desc="meshes", unit="item",
                             dynamic_ncols=True, file=self.stream)
            self._bar.set_postfix(failed=failed)

    def step(self, failed: bool = False, line: str | None = None) -> None:
        self.done += 1
        self.failed += int(failed)
        if not self.enabled:
            return
        if self._bar is not None:
            if line:
                self._bar.write(f"failed: {line}", file=self.stream)
            self._bar.set_postfix(failed=self.failed)
            self._bar.update(1)
            return
        if line:
            print(f"failed: {line}", file=self.stream, flush=True)
        seconds = time.perf_counter() - self._started
        fresh = self.done - self.start_done
        left = self.total - self.done
        eta = f", ETA {seconds / fresh * left:.0f} s" if fresh and left else ""
        print(f"meshes: {self.done}/{self.total} ({self.failed} failed), {seconds:.0f} s{eta}",
              file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._bar = None
