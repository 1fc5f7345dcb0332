"""Warm worker processes on this machine: each starts once (imports, kernels) and meshes item
after item, at most one in flight per worker.

A worker that dies (killed, out of memory, a crash in native code) breaks the pool: the items
it may have been meshing are tried once more in a fresh pool, and an item in flight at two
breaks is a failed row. Workers ignore Ctrl-C; the driver stops them.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import signal
import sys
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from capture.batch.inputs import BatchItem
from capture.batch.work import ItemResult, WorkerState, mesh_item, start_worker

_STATE: WorkerState | None = None
"""The worker process's own state (set by :func:`_start`; only ever inside a worker)."""


def _die_with_the_driver() -> None:
    """Linux: have the kernel kill this worker when the driver dies (killed, or a crash), so
    that no orphan goes on meshing for minutes; elsewhere the worker ends after its item."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the driver died before the request took effect
        os._exit(1)


def _start(args: argparse.Namespace, threads: int) -> None:
    global _STATE
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_the_driver()
    _STATE = start_worker(args, threads)


def _mesh(item: BatchItem, stage_in: Path) -> tuple[ItemResult, float]:
    assert _STATE is not None
    return mesh_item(_STATE, item, stage_in), _STATE.warm_seconds


class LocalPool:
    """``workers`` processes of ``threads`` torch threads each."""

    def __init__(self, args: argparse.Namespace, workers: int, threads: int,
                 stage_in: Path) -> None:
        self.args = args
        self.stage_in = stage_in
        self.workers = workers
        self.threads = threads
        self.warm_seconds: dict[str, float] = {}
        self._pool: ProcessPoolExecutor | None = None

    def _fresh(self) -> ProcessPoolExecutor:
        self.stop()
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_start, initargs=(self.args, self.threads))
        return self._pool

    def run(self, items: list[BatchItem]) -> Iterator[ItemResult]:
        waiting = list(reversed(items))
        breaks: dict[str, int] = {}
        pool = self._fresh()
        flying: dict[Future, BatchItem] = {}
        while waiting or flying:
            while waiting and len(flying) < self.workers:
                item = waiting.pop()
                flying[pool.submit(_mesh, item, self.stage_in)] = item
            finished, _ = wait(flying, return_when=FIRST_COMPLETED)
            broken = []
            for future in finished:
                item = flying.pop(future)
                try:
                    result, warm = future.result()
                except BrokenProcessPool:
                    broken.append(item)
                    continue
                self.warm_seconds[result.worker] = warm
                yield result
            if broken:
                broken += list(flying.values())  # the pool is gone: these are lost too
                flying.clear()
                for item in broken:
                    breaks[item.name] = breaks.get(item.name, 0) + 1
                    if breaks[item.name] >= 2:
                        yield ItemResult(item.name, "failed", 0.0, False, "lost",
                                         error="the worker process died while meshing it "
                                               "(killed, out of memory, or a crash)")
                    else:
                        waiting.append(item)
                pool = self._fresh()
        self.stop()

    def stop(self) -> None:
        """End the workers now (an item in flight is abandoned; nothing of it is written)."""
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        # The executor has no public way to end a running call; its processes are terminated.
        for process in list(getattr(pool, "_processes", {}).values()):
            if process.is_alive():
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
