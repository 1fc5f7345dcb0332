"""The batch's items on a Ray cluster: one actor per worker, reused across items (warm), results
sent back to the driver, which writes the dataset. Ray places the actors; nothing here
schedules beyond keeping one item in flight per actor.

Inputs are read by the actors, so on a cluster of several machines they must lie on storage
every node sees under the same path.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterator
from typing import Any

from capture.batch.inputs import BatchItem
from capture.batch.work import ItemResult, mesh_item, start_worker
from capture.errors import CaptureError

log = logging.getLogger(__name__)


class MeshActor:
    """The actor's body (wrapped by ``ray.remote`` in :class:`RayPool`)."""

    def __init__(self, args: argparse.Namespace, threads: int) -> None:
        self.state = start_worker(args, threads)

    def mesh(self, item: BatchItem) -> tuple[ItemResult, float]:
        return mesh_item(self.state, item), self.state.warm_seconds


def import_ray():
    try:
        import ray
    except ImportError:
        raise CaptureError("--ray needs the ray extra: pip install 'img-capture[ray]'") from None
    return ray


def connect(address: str, cores: int):
    """Join the cluster at ``address`` ("auto": the one this machine runs; "local": start one
    inside this process with ``cores`` CPUs); returns (ray, whether we started it)."""
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    try:
        if address == "local":
            ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False,
                     logging_level=logging.WARNING, configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING,
                     configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        hint = " (start one with `ray start --head`, or use --ray local)" if address == "auto" \
            else ""
        raise CaptureError(f"cannot join the Ray cluster at {address}{hint}: "
                           f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") \
            from None
    return ray, True


class RayPool:
    """``workers`` actors of ``threads`` CPUs (and ``gpus`` GPUs) each."""

    def __init__(self, args: argparse.Namespace, address: str, workers: int | None,
                 threads: int, gpus: float, cores: int) -> None:
        self.ray, self.owned = connect(address, cores)
        cpus = float(self.ray.cluster_resources().get("CPU", 1.0))
        self.workers = workers or max(1, int(cpus // threads))
        self.args, self.threads, self.gpus = args, threads, gpus
        self.warm_seconds: dict[str, float] = {}
        self._actors: list[Any] = []
        self._remote = self.ray.remote(num_cpus=threads, num_gpus=gpus)(MeshActor)

    def _actor(self):
        actor = self._remote.remote(self.args, self.threads)
        self._actors.append(actor)
        return actor

    def run(self, items: list[BatchItem]) -> Iterator[ItemResult]:
        ray = self.ray
        waiting = list(reversed(items))
        idle = [self._actor() for _ in range(min(self.workers, len(items)))]
        flying: dict[Any, tuple[Any, BatchItem]] = {}
        while waiting or flying:
            while waiting and idle:
                actor, item = idle.pop(), waiting.pop()
                flying[actor.mesh.remote(item)] = (actor, item)
            ready, _ = ray.wait(list(flying), num_returns=1)
            for ref in ready:
                actor, item = flying.pop(ref)
                try:
                    result, warm = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    yield ItemResult(item.name, "failed", 0.0, False, "lost",
                                     error=f"the Ray worker failed while meshing it: "
                                           f"{type(exc).__name__} {first}".strip())
                    self._kill(actor)
                    idle.append(self._actor())
                    continue
                self.warm_seconds[result.worker] = warm
                idle.append(actor)
                yield result
        self.stop()

    def _kill(self, actor) -> None:
        try:
            self.ray.kill(actor)
        except Exception as exc:
            log.debug("ray.kill: %s", exc)
        if actor in self._actors:
            self._actors.remove(actor)

    def stop(self) -> None:
        for actor in list(self._actors):
            self._kill(actor)
        if self.owned and self.ray.is_initialized():
            self.ray.shutdown()
            self.owned = False
