"""Benchmark of img_core.transport.sinkhorn: speed and cost against the exact assignment.

Run ``python -m img_core.bench.sinkhorn [--threads N]``; prints a table. The exact reference
is scipy's linear_sum_assignment on Euclidean distances (seconds per 2,500-point problem).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from img_core.transport.sinkhorn import SinkhornConfig, match, match_batched, plan_cost

BUNNY = "meshes/bunny.off"
"""The Stanford bunny, under the benchmark data folder (``bench_data.default_data_dir``)."""


def _exact(x: torch.Tensor, y: torch.Tensor) -> float:
    d = cdist(x.double().numpy(), y.double().numpy())
    rows, cols = linear_sum_assignment(d)
    return float(d[rows, cols].mean())


def _ms(call: Callable[[], object], repeat: int) -> str:
    """'wall/cpu' median milliseconds; CPU time (all threads) is the fairer figure on a
    machine shared with other jobs."""
    wall, cpu = [], []
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        call()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return f"{1e3 * np.median(wall):.0f}/{1e3 * np.median(cpu):.0f}"


def _sphere(n: int, gen: torch.Generator) -> torch.Tensor:
    p = torch.randn(n, 3, generator=gen)
    return p / p.norm(dim=1, keepdim=True)


def _unit(points: torch.Tensor) -> torch.Tensor:
    centred = points - points.mean(0)
    return centred / centred.norm(dim=1).max()


def _bunny(n: int, gen: torch.Generator) -> torch.Tensor | None:
    from img_core.bench.data import default_data_dir

    path = default_data_dir() / BUNNY
    if not path.is_file():
        return None
    import trimesh

    vertices = torch.tensor(np.asarray(trimesh.load(path, process=False).vertices),  # type: ignore[attr-defined]
                            dtype=torch.float32)
    pick = torch.randperm(len(vertices), generator=gen)[:n]
    return _unit(vertices[pick])


def _pairs(n: int, gen: torch.Generator) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    x = _sphere(n, gen)
    pairs = [("sphere->ellipsoid", x, _sphere(n, gen) * torch.tensor([1.5, 1.0, 0.6]))]
    bunny = _bunny(n, gen)
    if bunny is not None:
        pairs.append(("sphere->bunny", x, bunny))
        noisy = bunny[torch.randperm(n, generator=gen)] + 0.01 * torch.randn(n, 3, generator=gen)
        pairs.append(("bunny->noisy bunny", bunny, noisy))
    noisy = x[torch.randperm(n, generator=gen)] + 0.01 * torch.randn(n, 3, generator=gen)
    pairs.append(("sphere->noisy sphere", x, noisy))
    return pairs


def _global_rows(config: SinkhornConfig, n: int, repeat: int, gen: torch.Generator) -> list[str]:
    header = (f"{'pair (N=M=' + str(n) + ')':<22} {'cold ms':>9} {'it':>4} {'warm ms':>9} "
              f"{'it':>4} {'exact':>7} {'plan':>6} {'argmax':>6} {'hard':>6} {'warm':>6} "
              f"{'dense ms':>10}")
    rows = [header, "-" * len(header)]
    argmax_only = dataclasses.replace(config, one_to_one=False)
    dense = dataclasses.replace(config, dense_limit=n * n)
    for name, x, y in _pairs(n, gen):
        cold = match(x, y, config)
        cold_ms = _ms(lambda x=x, y=y: match(x, y, config), repeat)  # type: ignore[misc]
        moved = x + 0.002 * torch.randn(x.shape, generator=gen)  # one training step
        warm = match(moved, y, config, warm=cold.state)
        warm_ms = _ms(lambda m=moved, y=y, s=cold.state: match(m, y, config, warm=s), repeat)  # type: ignore[misc]
        dense_ms = _ms(lambda x=x, y=y: match(x, y, dense), 1)  # type: ignore[misc]
        exact = _exact(x, y)
        rows.append(
            f"{name:<22} {cold_ms:>9} {cold.state.iterations:4d} {warm_ms:>9} "
            f"{warm.state.iterations:4d} {exact:7.4f} "
            f"{plan_cost(x, y, cold.state, config) / exact:6.3f} "
            f"{match(x, y, argmax_only).cost / exact:6.3f} {cold.cost / exact:6.3f} "
            f"{warm.cost / _exact(moved, y):6.3f} {dense_ms:>10}"
        )
    return rows


def _batched_rows(config: SinkhornConfig, repeat: int, gen: torch.Generator) -> list[str]:
    header = f"{'local problems':<22} {'batched ms':>10} {'hard/exact':>10} {'loop ms':>10}"
    rows = [header, "-" * len(header)]
    for count, size in [(32, 150), (300, 30)]:
        sizes = torch.randint(int(size * 0.7), int(size * 1.3) + 1, (count,), generator=gen)
        xs, ys = [], []
        for s in sizes.tolist():
            patch = torch.rand(s, 3, generator=gen) * torch.tensor([1.0, 1.0, 0.05])
            xs.append(patch)
            ys.append(patch * 1.1 + 0.02 * torch.randn(s, 3, generator=gen) + 0.05)
        index = match_batched(xs, ys, config)
        ratio = np.mean([
            float((x - y[i]).norm(dim=1).mean()) / _exact(x, y)
            for x, y, i in zip(xs, ys, index)
        ])
        batched_ms = _ms(lambda xs=xs, ys=ys: match_batched(xs, ys, config), repeat)  # type: ignore[misc]
        loop_ms = _ms(lambda xs=xs, ys=ys: [match(x, y, config) for x, y in zip(xs, ys)], 1)  # type: ignore[misc]
        rows.append(f"{f'{count} x ~{size} points':<22} {batched_ms:>10} {ratio:10.3f} "
                    f"{loop_ms:>10}")
    return rows


def run(n: int = 2500, repeat: int = 5, config: SinkhornConfig | None = None) -> str:
    """Time and score the solver; returns the printed table."""
    config = config or SinkhornConfig()
    gen = torch.Generator().manual_seed(0)
    note = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"torch {torch.__version__} with {torch.get_num_threads()} threads, "
            f"load average {os.getloadavg()[0]:.1f}")
    lines = [
        f"img_core.transport.sinkhorn benchmark ({note})",
        "ratios = mean pair distance / exact Euclidean assignment (scipy); plan = soft plan, "
        "argmax = row argmax, hard = one-to-one; warm = after a 0.002 perturbation; "
        "times are wall/CPU ms (medians); dense = the dense solver on the same pair",
        "",
        *_global_rows(config, n, repeat, gen),
        "",
        *_batched_rows(config, repeat, gen),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--points", type=int, default=2500)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(run(n=args.points))
