"""The jobs behind the CLI's modes: each goes source -> cloud -> iMG -> outputs."""

from __future__ import annotations

import argparse
import logging
import platform
from pathlib import Path

import numpy as np

from capture.errors import CaptureError
from capture.progress import Bars

log = logging.getLogger(__name__)


def _reference(args: argparse.Namespace):
    from img_core.io import read_mesh
    from img_core.reference import icosphere_reference, mesh_reference

    if args.reference:
        return mesh_reference(*read_mesh(args.reference))
    return icosphere_reference(args.ref_vertices)


def mesh_points(points: np.ndarray, args: argparse.Namespace, progress: Bars):
    """Run iMG on ``points`` (N, 3) with the CLI's options; returns the Generation."""
    import img_core

    return img_core.generate(
        points,
        reference=_reference(args),
        stages=args.stages.split(","),
        seed=args.seed,
        device=args.device,
        progress=progress,
    )


def mesh_report(generation, points: np.ndarray) -> dict[str, object]:
    """Report fields every mode shares: sizes, per-stage seconds/loss/quality."""
    from img_core import metrics

    faces = generation.faces
    stages = []
    for s in generation.stages:
        stages.append(
            {
                "name": s.name,
                "seconds": round(s.seconds, 3),
                "loss": s.loss,
                "cloud_to_mesh_mean": float(
                    metrics.point_to_mesh(points, s.vertices, faces).mean()
                ),
                "self_intersections": int(metrics.self_intersections(s.vertices, faces)),
                **s.details,
            }
        )
    final = stages[-1]
    return {
        "input_points": int(points.shape[0]),
        "reference_vertices": int(generation.reference.n_vertices),
        "reference_faces": int(faces.shape[0]),
        "isomorphic": bool(
            metrics.is_isomorphic(faces, generation.reference.faces,
                                  generation.vertices.shape[0], generation.reference.n_vertices)
        ),
        "stages": stages,
        "final_loss": final["loss"],
        "pm_distance_cloud_to_mesh": final["cloud_to_mesh_mean"],
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
    }


def write_mesh_outputs(stage_dir: Path, generation) -> None:
    """mesh.ply (the final stage) plus mesh_<stage>.ply for every earlier stage."""
    from img_core.io import write_mesh_ply

    write_mesh_ply(stage_dir / "mesh.ply", generation.vertices, generation.faces)
    for s in generation.stages[:-1]:
        write_mesh_ply(stage_dir / f"mesh_{s.name}.ply", s.vertices, generation.faces)


def run_points(args: argparse.Namespace) -> int:
    from img_core.io import atomic_outputs, read_points, write_json

    points = read_points(args.points)
    bars = Bars(enabled=not args.quiet)
    try:
        generation = mesh_points(points, args, bars)
    finally:
        bars.close()
    report = {"mode": "points", "input": str(args.points), **mesh_report(generation, points)}
    with atomic_outputs(args.output) as stage:
        write_mesh_outputs(stage, generation)
        write_json(stage / "report.json", report)
    log.info("wrote %s", args.output)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    raise CaptureError("--replay is not implemented yet (capture pipeline pending)")


def run_live(args: argparse.Namespace) -> int:
    raise CaptureError("--live is not implemented yet (live capture pending)")
