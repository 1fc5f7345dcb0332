"""One batch item, meshed inside a worker process exactly as the single modes mesh one input.

The worker returns plain arrays and one error line, never raises for a bad input: one bad
input is a failed row, not the end of the batch.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from capture.batch.inputs import BatchItem
from capture.errors import CaptureError
from img_core.errors import ImgError

log = logging.getLogger(__name__)


@dataclass
class ItemResult:
    """What a worker sends back: ``outputs`` (:class:`capture.app.ItemOutputs`) when done,
    ``error`` (one line) when failed; ``seconds`` the item's wall time in the worker;
    ``first`` whether it was that worker's first item (it pays the start-up costs)."""

    name: str
    status: str
    seconds: float
    first: bool
    worker: str
    error: str | None = None
    outputs: object | None = None
    fields: dict[str, object] = field(default_factory=dict)
    """The manifest's figures of a done item (points, distance, ...): small, always sent."""
    staged: str | None = None
    """The staging folder a local worker wrote the outputs to (then ``outputs`` is None)."""


@dataclass
class WorkerState:
    """A worker's settings, kept for its life: the command's options and its thread count."""

    args: argparse.Namespace
    threads: int
    items_done: int = 0
    started: float = field(default_factory=time.perf_counter)
    warm_seconds: float = 0.0


def start_worker(args: argparse.Namespace, threads: int) -> WorkerState:
    """Set up a worker process: threads, logging, imports and the compiled kernels, once,
    before its first item (reported as ``warm_seconds``)."""
    t0 = time.perf_counter()
    import torch

    from capture import app  # noqa: F401 - the imports every item needs, paid once
    from img_core.training.runtime import retain_freed_memory

    torch.set_num_threads(max(1, threads))
    retain_freed_memory()
    logging.getLogger().setLevel(logging.ERROR)
    try:
        warm_up()
    except Exception as exc:
        log.debug("warm-up failed: %s", exc)
    state = WorkerState(args=args, threads=threads)
    state.warm_seconds = time.perf_counter() - t0
    return state


def warm_up() -> None:
    """Solve two Sinkhorn matchings large enough for the multiscale numba kernels (a cold
    one, then a warm one that reuses its support), so that the kernels are loaded from their
    on-disk cache, or compiled into it once for every worker of the install, before the
    first item rather than inside it."""
    import torch

    from img_core.transport.sinkhorn import match

    g = torch.Generator().manual_seed(0)
    x = torch.randn(1100, 3, generator=g)
    y = torch.randn(1100, 3, generator=g)
    state = match(x, y).state
    match(x * 1.01, y, warm=state)


def _item_args(args: argparse.Namespace, item: BatchItem) -> argparse.Namespace:
    values = dict(vars(args))
    values.update(points=None, replay=None, truth=None, quiet=True, rerun=None, rerun_log=None)
    values["points" if item.kind == "cloud" else "replay"] = str(item.path)
    return argparse.Namespace(**values)


def _quiet(task: str, done: int, total: int) -> None:
    """Per-item progress is not shown: the batch's bar counts items."""


def manifest_fields(outputs, warnings: list[str]) -> dict[str, object]:
    """A done item's figures for its manifest row, from its report."""
    from capture.batch.dataset import faces_digest

    report = outputs.report
    return {
        "points": report.get("input_points"),
        "vertices": report.get("reference_vertices"),
        "cloud_to_mesh_mean": report.get("pm_distance_cloud_to_mesh"),
        "self_intersections": report["stages"][-1].get("self_intersections"),
        "frame": report.get("frame", "the input cloud's frame and units"),
        "warnings": [w[:300] for w in warnings[:5]],
        "faces_digest": faces_digest(outputs.faces),
    }


def mesh_item(state: WorkerState, item: BatchItem, stage_in: Path | None = None
              ) -> ItemResult:
    """Mesh one item; a bad input (or any failure but an interrupt) is a failed result.

    With ``stage_in`` (the dataset's items folder, on a local pool) the outputs are written
    to a staging folder there and only the small result is returned."""
    from capture import app

    first = state.items_done == 0
    state.items_done += 1
    worker = f"{os.uname().nodename}:{os.getpid()}"
    t0 = time.perf_counter()
    args = _item_args(state.args, item)
    warnings: list[str] = []
    try:
        if not item.path.exists():
            raise CaptureError(f"input not found: {item.path}")
        if item.kind == "cloud":
            outputs = app.mesh_cloud_file(item.path, args, _quiet)
        else:
            outputs = app.mesh_recording(str(item.path), args, _quiet, warn=warnings.append)
    except (CaptureError, ImgError) as exc:
        return ItemResult(item.name, "failed", time.perf_counter() - t0, first, worker,
                          error=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:
        log.debug("item %s crashed:\n%s", item.name, traceback.format_exc())
        line = f"internal error: {type(exc).__name__}: {exc}".splitlines()[0]
        return ItemResult(item.name, "failed", time.perf_counter() - t0, first, worker,
                          error=line)
    fields = manifest_fields(outputs, warnings)
    if stage_in is not None:
        from capture.batch.dataset import stage_item

        staged = stage_item(stage_in, item.name, outputs)
        return ItemResult(item.name, "done", time.perf_counter() - t0, first, worker,
                          fields=fields, staged=str(staged))
    return ItemResult(item.name, "done", time.perf_counter() - t0, first, worker,
                      outputs=outputs, fields=fields)
