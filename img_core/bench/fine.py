"""Fine local mapping on its own: R2 from global + coarse once per shape, then the fine stage
with several options and seeds. Prints one table: PM distance (mm) and self-intersections of R2
and R3, local meshes, seconds.

    python -m img_core.bench.fine --shapes rabbit,box,noisybox --seeds 1,2,3 \\
        --variant "" --variant "holdout=0" --variant "beta_3=2"

A variant is a comma-separated list of FineConfig fields (Python literals). Shapes: the
benchmark's (rabbit, maxplanck, box, ellipsoid, roundbox), plus noisybox (the authors' noised
box cloud), scan (their iPhone scan of the printed box) and SHAPE:DELTA:SIGMA (the benchmark's
noise, e.g. rabbit:40:3). ``--cache DIR`` keeps each shape's R2 there, so later runs skip
global and coarse mapping.
"""

from __future__ import annotations

import argparse
import ast
import time
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from img_core.api import generate
from img_core.bench import data as bd
from img_core.bench.run import noisy
from img_core.geometry.intersections import self_intersections
from img_core.geometry.metrics import pm_distance
from img_core.geometry.normalize import fit_normalization
from img_core.reference import icosphere_reference
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.stage import fine_mapping
from img_core.training.runtime import retain_freed_memory


def _variant(text: str) -> dict[str, Any]:
    names = {f.name for f in fields(FineConfig)}
    out: dict[str, Any] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, _, value = item.partition("=")
        if key.strip() not in names:
            raise SystemExit(f"error: unknown FineConfig field {key.strip()!r}")
        out[key.strip()] = ast.literal_eval(value.strip())
    return out


def _shape(name: str, data_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if name.count(":") == 2:
        base, delta, sigma = name.split(":")
        s = bd.load_shape(base, data_dir)
        return noisy(s, float(delta), float(sigma), 0), s.truth_vertices, s.truth_faces
    if name == "noisybox":
        box = bd.load_shape("box", data_dir)
        cloud = bd.load_authors_noisy_box(data_dir)
        if cloud is None:
            raise SystemExit(f"error: {bd.AUTHORS_NOISY_BOX} not found under {data_dir}")
        return cloud, box.truth_vertices, box.truth_faces
    if name == "scan":
        scan = bd.load_scan_box(data_dir)
        if scan is None:
            raise SystemExit(f"error: {bd.SCAN_BOX} not found under {data_dir}")
        return scan.points, scan.truth_vertices, scan.truth_faces
    s = bd.load_shape(name, data_dir)
    return s.points, s.truth_vertices, s.truth_faces


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", default="rabbit,box,noisybox")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--ref-vertices", type=int, default=2562)
    ap.add_argument("--variant", action="append", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=None, help="folder of cached R2 meshes")
    args = ap.parse_args(argv)
    retain_freed_memory()  # as img-capture does (img_core.training.runtime)
    torch.set_num_threads(args.threads)
    variants = args.variant or [""]
    seeds = [int(s) for s in args.seeds.split(",")]
    data_dir = bd.default_data_dir()
    ref = icosphere_reference(args.ref_vertices)
    print(f"{'shape':9} {'variant':28} {'R2 PM':>7} {'R3 PM':>13} {'R2 SI':>6} {'R3 SI':>9} "
          f"{'N_F':>4} {'fine s':>7}")
    for name in args.shapes.split(","):
        points, tv, tf = _shape(name, data_dir)
        norm = fit_normalization(points)
        cached = args.cache / f"r2_{name.replace(':', '_')}_{args.ref_vertices}.npy" \
            if args.cache else None
        if cached is not None and cached.is_file():
            r2_world = np.load(cached)
        else:
            gen = generate(points, ref, ("global", "coarse"), seed=0, device="cpu")
            r2_world = gen.stage("coarse").vertices
            if cached is not None:
                cached.parent.mkdir(parents=True, exist_ok=True)
                np.save(cached, r2_world)
        r2 = norm.apply(r2_world)
        pm2 = pm_distance(r2_world, ref.faces, tv, tf).value
        si2 = self_intersections(r2_world, ref.faces)
        for text in variants:
            cfg = FineConfig(**_variant(text))
            pms, sis, secs, nfs = [], [], [], []
            for seed in seeds:
                t0 = time.perf_counter()
                res = fine_mapping(norm.apply(points), ref, r2, cfg,
                                   generator=torch.Generator().manual_seed(seed))
                secs.append(time.perf_counter() - t0)
                r3 = norm.invert(res.vertices)
                pms.append(pm_distance(r3, ref.faces, tv, tf).value)
                sis.append(self_intersections(r3, ref.faces))
                nfs.append(res.n_local)
            pm3 = f"{np.mean(pms):.3f}+-{np.std(pms):.3f}"
            print(f"{name:9} {text or '(defaults)':28} {pm2:7.3f} {pm3:>13} {si2:6d} "
                  f"{max(sis):9d} {int(np.mean(nfs)):4d} {np.mean(secs):7.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
