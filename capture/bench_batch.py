"""Benchmark of the batch mode: meshes per hour on a local pool and on a local Ray cluster.

    python -m capture.bench_batch [--items 8] [--epochs-scale 1.0] [--modes workers1,workers2,ray]

Writes ``--items`` clouds (2,500 points sampled off procedural shapes: rounded boxes and blobs
of varied proportions), then runs ``img-capture --batch`` on them once per mode, as a user
would (a fresh process, a fresh dataset folder, the CLI's default mesh settings unless
``--epochs-scale`` says), and prints one table row per mode from the run's ``summary.json``:
wall seconds, meshes per hour, worker start-up (imports and the kernels' warm-up), the first
item's and the later items' median seconds, and the overhead against the local pool of the
same worker count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from capture.synth.shapes import blob, superquadric

MODES = {
    "workers1": ["--workers", "1"],
    "workers2": ["--workers", "2"],
    "ray": ["--ray", "local"],
}


def _sample(vertices: np.ndarray, faces: np.ndarray, n: int, rng) -> np.ndarray:
    """``n`` points uniformly on the triangle mesh (area-weighted)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b - a)[tri] + v[:, None] * (c - a)[tri]


def write_inputs(folder: Path, count: int, points: int = 2500) -> list[Path]:
    """``count`` clouds in metres (about 10 cm objects), alternately boxes and blobs."""
    from img_core.io import write_points_ply

    rng = np.random.default_rng(0)
    paths = []
    for i in range(count):
        if i % 2 == 0:
            axes = tuple(float(x) for x in rng.uniform(0.6, 1.0, 3))
            v, f = superquadric(float(rng.uniform(2.5, 5.0)), axes)  # type: ignore[arg-type]
        else:
            v, f = blob(4)
            v = v * rng.uniform(0.8, 1.2, 3)
        cloud = _sample(v * 0.05, f, points, rng)
        path = folder / f"shape{i:02d}.ply"
        write_points_ply(path, cloud)
        paths.append(path)
    return paths


def run_mode(mode: str, inputs: list[Path], out: Path, extra: list[str]) -> dict:
    command = [sys.executable, "-m", "capture.cli", "--batch", *map(str, inputs), "-o",
               str(out), "-q", *MODES[mode], *extra]
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{mode}: exit {done.returncode}: {done.stderr.strip()[-400:]}")
    summary = json.loads((out / "summary.json").read_text())
    summary["process_seconds"] = wall
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m capture.bench_batch", description=__doc__)
    p.add_argument("--items", type=int, default=8)
    p.add_argument("--epochs-scale", type=float, default=1.0)
    p.add_argument("--ref-vertices", type=int, default=2562)
    p.add_argument("--modes", default="workers1,workers2,ray")
    args = p.parse_args(argv)
    modes = args.modes.split(",")
    extra = ["--epochs-scale", str(args.epochs_scale), "--ref-vertices", str(args.ref_vertices)]
    rows = {}
    with tempfile.TemporaryDirectory(prefix="img-bench-batch-") as tmp:
        inputs = write_inputs(Path(tmp), args.items)
        for mode in modes:
            rows[mode] = run_mode(mode, inputs, Path(tmp) / mode, extra)
            print(f"{mode}: done in {rows[mode]['process_seconds']:.0f} s", file=sys.stderr)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{args.items} clouds of 2,500 points, {args.ref_vertices}-vertex reference, "
          f"epochs x{args.epochs_scale:g}")
    print()
    print("| mode | workers x threads | wall s | meshes/h | worker start s | first item s "
          "| later items s (median) | vs local pool |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for mode, s in rows.items():
        starts = list(s["worker_start_seconds"].values())
        base = rows.get(f"workers{s['workers']}")
        vs = "" if base is None or base is s else \
            f"{s['process_seconds'] - base['process_seconds']:+.0f} s"
        print(f"| {mode} | {s['workers']} x {s['threads_per_worker']} | "
              f"{s['process_seconds']:.0f} | {3600 * s['done'] / s['process_seconds']:.1f} | "
              f"{np.median(starts) if starts else float('nan'):.1f} | "
              f"{s['first_item_seconds_median'] or float('nan'):.1f} | "
              f"{s['steady_item_seconds_median'] or float('nan'):.1f} | {vs} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
