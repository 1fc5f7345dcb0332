"""``img-capture --batch``: expand the inputs, skip what the dataset already holds, mesh the
rest on warm workers (processes here, or Ray actors), write each item as it finishes and the
stacked arrays as they grow."""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from capture.batch.dataset import DatasetWriter
from capture.batch.inputs import BatchItem, expand_inputs
from capture.batch.keys import content_digest, item_key, settings_of
from capture.batch.work import ItemResult
from capture.progress import ItemBar

log = logging.getLogger(__name__)

EXIT_SOME_FAILED = 3
"""Exit code of a batch that finished with at least one failed item (0: every item done)."""

COMMIT_EVERY_S = 10.0
"""Stacked arrays are rebuilt at most this often while items finish (and always at the end)."""


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a batch: the dataset was committed with the items finished so far."""


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def plan_threads(workers: int, threads: int, available: int) -> tuple[int, str | None]:
    """Torch threads per worker: ``threads`` when given, else the cores shared out; a warning
    when workers x threads oversubscribes the cores."""
    chosen = threads or max(1, available // workers)
    if workers * chosen > available:
        return chosen, (f"--workers {workers} x {chosen} threads = {workers * chosen} threads on "
                        f"{available} cores: items will run slower than they could")
    return chosen, None


def _entry(item: BatchItem, key: str, args: argparse.Namespace) -> dict[str, Any]:
    return {"name": item.name, "source": str(item.path), "kind": item.kind, "key": key,
            "seed": args.seed, "status": "pending", "error": None}


def _finished(entry: dict[str, Any], result: ItemResult) -> dict[str, Any]:
    entry = {**entry, "status": result.status, "error": result.error,
             "seconds": round(result.seconds, 3), "worker": result.worker,
             "first_on_worker": result.first,
             "finished": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    entry.update(result.fields)
    return entry


def _summary(entries: list[dict[str, Any]], results: list[ItemResult], pool, wall: float,
             reused: int) -> dict[str, Any]:
    done = [r for r in results if r.status == "done"]
    first = [r.seconds for r in done if r.first]
    later = [r.seconds for r in done if not r.first]
    return {
        "items": len(entries), "done": sum(e["status"] == "done" for e in entries),
        "failed": sum(e["status"] == "failed" for e in entries),
        "computed": len(results), "computed_failed": len(results) - len(done), "reused": reused,
        "wall_seconds": round(wall, 2),
        "meshes_per_hour": round(3600 * len(done) / wall, 1) if wall > 0 and done else None,
        "workers": getattr(pool, "workers", 0), "threads_per_worker": getattr(pool, "threads", 0),
        "worker_start_seconds": {k: round(v, 2) for k, v in
                                 getattr(pool, "warm_seconds", {}).items()},
        "first_item_seconds_median": round(statistics.median(first), 2) if first else None,
        "steady_item_seconds_median": round(statistics.median(later), 2) if later else None,
    }


def _pool(args: argparse.Namespace, todo: int, writer: DatasetWriter):
    available = cores()
    if args.ray:
        from capture.batch.ray_pool import RayPool

        threads = args.threads or 1
        gpus = args.gpus_per_worker if args.gpus_per_worker is not None else (
            1.0 if args.device == "cuda" else 0.0)
        return RayPool(args, args.ray, args.workers, threads, gpus, available)
    from capture.batch.pool import LocalPool

    workers = min(args.workers or 1, max(todo, 1))
    threads, warning = plan_threads(workers, args.threads, available)
    if warning:
        log.warning(warning)
    writer.ensure()
    return LocalPool(args, workers, threads, writer.items)


def run_batch(args: argparse.Namespace, warn=None) -> int:
    """Run the batch; returns 0 when every item is done, :data:`EXIT_SOME_FAILED` otherwise.
    ``warn`` receives warning lines meant for the user (the CLI prints them)."""
    say = warn or log.warning
    items, notes = expand_inputs(args.batch)
    for line in notes:
        say(line)
    writer = DatasetWriter(args.output)
    settings = settings_of(args)
    stored = writer.stored()
    by_key = {e.get("key"): name for name, e in stored.items() if e.get("status") == "done"}
    entries: dict[str, dict[str, Any]] = {}
    todo: list[BatchItem] = []
    reused = 0
    for item in items:
        key = item_key(item.kind, content_digest(item.path), settings)
        old = stored.get(item.name)
        if old is not None and old.get("key") == key and (
                old["status"] == "done" or not args.retry_failed):
            entries[item.name] = {**old, "source": str(item.path)}
            reused += 1
        elif key in by_key and old is None:  # the same input and settings under another name
            entry = {**stored[by_key[key]], "name": item.name, "source": str(item.path)}
            writer.copy_item(by_key[key], entry)
            entries[item.name] = entry
            reused += 1
        else:
            entries[item.name] = _entry(item, key, args)
            todo.append(item)
    if reused:
        log.info("%d of %d items already in %s; meshing %d", reused, len(items), args.output,
                 len(todo))

    def ordered() -> list[dict[str, Any]]:
        return [entries[i.name] for i in items if entries[i.name]["status"] != "pending"]

    results: list[ItemResult] = []
    t0 = time.perf_counter()
    bar = ItemBar(len(items), done=reused, enabled=not args.quiet,
                  failed=sum(e["status"] == "failed" for e in entries.values()))
    pool = None
    try:
        if todo:
            pool = _pool(args, len(todo), writer)
            for result in pool.run(todo):
                entry = _finished(entries[result.name], result)
                writer.write_item(entry, result.outputs,
                                  Path(result.staged) if result.staged else None)
                entries[result.name] = entry
                results.append(result)
                bar.step(failed=result.status == "failed", line=(
                    f"{result.name}: {result.error}" if result.error else None))
                if time.monotonic() - writer.last_commit >= COMMIT_EVERY_S:
                    writer.commit(ordered())
        summary = _summary(ordered(), results, pool, time.perf_counter() - t0, reused)
        writer.commit(ordered(), summary)
    except KeyboardInterrupt:
        if pool is not None:
            pool.stop()
        writer.clear_staging()
        # An item whose folder was swapped in just as Ctrl-C came is done on disk: count it.
        for name, old in writer.stored().items():
            if name in entries and entries[name]["status"] == "pending" and \
                    old.get("key") == entries[name]["key"]:
                entries[name] = old
        rows = writer.commit(ordered(), _summary(ordered(), results, pool,
                                                 time.perf_counter() - t0, reused))
        raise BatchInterrupted(f"interrupted; {args.output} holds the {rows} items finished "
                               "(run the same command again to go on)") from None
    finally:
        bar.close()
        if pool is not None:
            pool.stop()
    failed = sum(e["status"] == "failed" for e in entries.values())
    log.info("batch: %d done, %d failed, %d reused; %s", len(items) - failed, failed, reused,
             summary)
    return EXIT_SOME_FAILED if failed else 0
