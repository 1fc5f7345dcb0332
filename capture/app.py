"""The jobs behind the CLI's modes: each goes source -> cloud -> iMG -> outputs."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from capture.errors import CaptureError
from capture.outputs.run_extras import rerun_of, write_run_preview
from capture.progress import Bars

log = logging.getLogger(__name__)


def _reference(args: argparse.Namespace):
    from img_core.budget import check_reference_budget
    from img_core.io import read_mesh
    from img_core.reference import icosphere_reference, mesh_reference

    if args.reference:
        vertices, faces = read_mesh(args.reference)
        check_reference_budget(len(vertices))
        return mesh_reference(vertices, faces)
    check_reference_budget(args.ref_vertices)  # before building it: a large one takes minutes
    return icosphere_reference(args.ref_vertices)


def mesh_points(points: np.ndarray, args: argparse.Namespace, progress: Bars):
    """Run iMG on ``points`` (N, 3) with the CLI's options; returns the Generation."""
    import img_core
    from img_core.config import scaled_epochs
    from img_core.geometry.holes import HoleConfig

    config = dataclasses.replace(img_core.ImgConfig(), precision=args.precision,
                                 holes=HoleConfig(enabled=args.fill_holes))
    reference, rerun = _reference(args), rerun_of(args)
    generation = img_core.generate(
        points,
        reference=reference,
        stages=args.stages.split(","),
        config=scaled_epochs(config, args.epochs_scale),
        seed=args.seed,
        device=args.device,
        progress=progress,
        observer=None if rerun is None else rerun.observer(reference.faces),
    )
    if rerun is not None:
        rerun.stages(generation, points)
    return generation


def mesh_report(generation, points: np.ndarray) -> dict[str, object]:
    """Report fields every mode shares: sizes, per-stage seconds/loss/quality."""
    from img_core.geometry import metrics

    faces = generation.faces
    # Distances in the centred frame (float64 centre): a cloud far from the origin keeps its
    # digits when the metrics turn coordinates into float32.
    centre = generation.normalization.centre
    points = np.asarray(points, dtype=np.float64) - centre
    stages = []
    for s in generation.stages:
        stages.append(
            {
                "name": s.name,
                "seconds": round(s.seconds, 3),
                "loss": s.loss,
                "cloud_to_mesh_mean": float(
                    metrics.point_to_mesh(points, s.vertices - centre, faces).mean()
                ),
                "self_intersections": s.self_intersections(faces),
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
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "device": generation.device, "precision": generation.precision},
    }


def write_mesh_outputs(stage_dir: Path, generation) -> None:
    """mesh.ply (the final stage) plus mesh_<stage>.ply for every earlier stage."""
    from img_core.io import write_mesh_ply

    write_mesh_ply(stage_dir / "mesh.ply", generation.vertices, generation.faces)
    for s in generation.stages[:-1]:
        write_mesh_ply(stage_dir / f"mesh_{s.name}.ply", s.vertices, generation.faces)


def reduce_points(points: np.ndarray, target: int) -> tuple[np.ndarray, dict[str, object]]:
    """A cloud larger than ``target`` farthest-point sampled down to it, as fusion reduces its
    cloud (0: keep every point); returns the points and the report's ``reduction`` entry.

    iMG is meant for a few thousand points: its Sinkhorn matching and local clouds grow with
    the count (300,000 points took minutes and gigabytes to no better mesh)."""
    n = len(points)
    facts: dict[str, object] = {"input_points": n, "points_target": target, "method": "none"}
    if target <= 0 or n <= target:
        return points, facts
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    kept = np.asarray(cloud.farthest_point_down_sample(target).points, dtype=np.float64)
    log.warning("reduced the cloud from %d to %d points (farthest-point sampling; "
                "--points-target 0 keeps all)", n, len(kept))
    return kept, {**facts, "method": "farthest_point", "kept_points": len(kept)}


TEST_PAUSE = "IMG_CAPTURE_TEST_PAUSE"
"""Test hook, an environment variable: the stage (reading, fusion, global, coarse, fine,
writing) at which a run logs ``test hook: paused at STAGE`` and sleeps up to a minute, so that
a test can interrupt it there. Unset in normal use."""


def pause_for_tests(stage: str) -> None:
    if os.environ.get(TEST_PAUSE) == stage:
        log.warning("test hook: paused at %s", stage)
        time.sleep(60.0)


class _PausingProgress:
    """Progress callback that also calls :func:`pause_for_tests` once per stage."""

    def __init__(self, inner: Bars) -> None:
        self.inner = inner
        self.seen: set[str] = set()

    def __call__(self, task: str, done: int, total: int) -> None:
        self.inner(task, done, total)
        stage = task.split(" ")[0]
        if task == "fuse views":
            stage = "fusion" if total and done >= total else "reading"
        if stage not in self.seen:
            self.seen.add(stage)
            pause_for_tests(stage)

    def close(self) -> None:
        self.inner.close()


def progress_bars(args: argparse.Namespace):
    """The CLI's progress (:class:`Bars`), with the test hook when :data:`TEST_PAUSE` is set."""
    bars = Bars(enabled=not args.quiet)
    return _PausingProgress(bars) if os.environ.get(TEST_PAUSE) else bars


def run_points(args: argparse.Namespace) -> int:
    from img_core.io import atomic_outputs, check_outdir, read_points, write_json
    from img_core.validate import check_cloud

    check_outdir(args.output)
    points, reduction = reduce_points(check_cloud(read_points(args.points)), args.points_target)
    pause_for_tests("reading")
    bars = progress_bars(args)
    try:
        generation = mesh_points(points, args, bars)
    finally:
        bars.close()
    report = {"mode": "points", "input": str(args.points), "reduction": reduction,
              **mesh_report(generation, points)}
    with atomic_outputs(args.output) as stage:
        write_mesh_outputs(stage, generation)
        write_run_preview(stage, args, report, generation, points)
        pause_for_tests("writing")
        write_json(stage / "report.json", report)
    log.info("wrote %s", args.output)
    return 0


def fusion_config(args: argparse.Namespace):
    """The :class:`FusionConfig` the scene options ask for (checked: a bad value is an error)."""
    from capture.fusion import FusionConfig
    from capture.scene_options import parse_roi

    guessed = getattr(args, "angles", None) is not None or getattr(args, "turn_step", None)
    return FusionConfig(
        points_target=args.points_target,
        min_depth=getattr(args, "min_depth", None),
        max_depth=getattr(args, "max_depth", None),
        roi=parse_roi(getattr(args, "roi", None)),
        trust_angles=not guessed,
    )


def fuse_recording(location: str, args: argparse.Namespace, bars: Bars, frames=None):
    """Read (or take) frames and fuse them; returns (FusedCloud, source description, truth)."""
    from capture.fusion import fuse
    from capture.scene_options import given_angles, with_angles
    from capture.sources import SourceOptions, open_source
    from capture.synth.truth import load_truth

    config = fusion_config(args)
    angles = given_angles(getattr(args, "angles", None), getattr(args, "turn_step", None))
    truth = load_truth(location) if frames is None else None
    true_poses = None if truth is None else list(truth.camera_to_object)
    rerun = rerun_of(args)
    logged = (lambda f: f) if rerun is None else rerun.frames
    if frames is not None:
        cloud = fuse(logged(with_angles(frames, angles)), config, bars, None)
        if rerun is not None:
            rerun.fused(cloud)
        return cloud, {"source": "live"}, None
    options = SourceOptions(depth_topic=args.depth_topic, max_frames=args.max_frames)
    with open_source(location, options) as source:
        # sized: fusion's bar has a total
        cloud = fuse(logged(with_angles(source, angles)), config, bars, true_poses)
        described = source.describe()
    if rerun is not None:
        rerun.fused(cloud)
    return cloud, described, truth


def truth_in_output_frame(path: str, cloud, truth) -> tuple[np.ndarray, np.ndarray]:
    """The ``--truth`` mesh in the fused cloud's output frame.

    A synthetic recording's truth poses give the exact object -> output transform; any other
    truth mesh must already be in the output frame (upright, turntable-centred, metres).
    """
    from img_core.io import read_mesh

    v, f = read_mesh(path)
    if truth is not None:
        out_from_obj = cloud.transform @ np.linalg.inv(truth.camera_to_object[cloud.reference])
        v = v @ out_from_obj[:3, :3].T + out_from_obj[:3, 3]
    return v, f


def replay_report(cloud, described, generation, args, truth) -> dict[str, object]:
    from img_core.geometry import metrics

    report: dict[str, object] = {
        "mode": "replay" if args.replay else "live",
        "input": str(args.replay or args.camera),
        "recording": described,
        "unit": "m",
        "frame": "upright turntable-centred: origin on the turntable axis at the disc, +z up",
        "output_from_first_camera": np.asarray(cloud.transform).tolist(),
        "frames_read": cloud.frames_read,
        "frames_used": cloud.frames_used,
        "fusion": {
            **cloud.figures,
            "views": [dataclasses.asdict(v) for v in cloud.views],
        },
        **mesh_report(generation, cloud.points),
    }
    if args.truth:
        tv, tf = truth_in_output_frame(args.truth, cloud, truth)
        pm = metrics.pm_distance(generation.vertices, generation.faces, tv, tf)
        report["truth"] = {
            "mesh": str(args.truth),
            "pm_distance_m": pm.value,
            "mesh_to_truth_m": pm.mesh_to_truth,
            "truth_to_mesh_m": pm.truth_to_mesh,
            "cloud_to_truth_mean_m": float(metrics.point_to_mesh(cloud.points, tv, tf).mean()),
            "stages_pm_distance_m": {
                s.name: metrics.pm_distance(s.vertices, generation.faces, tv, tf).value
                for s in generation.stages
            },
        }
    return report


def run_replay(args: argparse.Namespace, frames=None) -> int:
    from img_core.io import atomic_outputs, check_outdir, write_json, write_points_ply

    if args.truth and not Path(args.truth).is_file():
        raise CaptureError(f"truth mesh not found: {args.truth}")
    check_outdir(args.output)
    bars = progress_bars(args)
    try:
        cloud, described, truth = fuse_recording(args.replay, args, bars, frames)
        bars.close()
        for line in cloud.figures.get("warnings", []):
            sys.stderr.write(f"warning: {line}\n")
        generation = mesh_points(cloud.points, args, bars)
    finally:
        bars.close()
    report = replay_report(cloud, described, generation, args, truth)
    with atomic_outputs(args.output) as stage:
        write_points_ply(stage / "cloud.ply", cloud.points, cloud.normals)
        write_mesh_outputs(stage, generation)
        write_run_preview(stage, args, report, generation, cloud.points, cloud,
                          truth_in_output_frame(args.truth, cloud, truth) if args.truth else None)
        pause_for_tests("writing")
        write_json(stage / "report.json", report)
    return 0


def run_live(args: argparse.Namespace) -> int:
    """Scan with a camera on a turntable rig, then fuse and mesh what was captured.

    When the rig or camera fails mid-scan the views taken so far are kept (and recorded with
    ``--record``); they are meshed when there are enough of them.
    """
    import sys

    from capture.live import run_live_scan
    from capture.rig.base import open_rig
    from capture.sources import SourceOptions, open_source

    bars = Bars(enabled=not args.quiet)
    with open_source(args.camera, SourceOptions(max_frames=args.max_frames)) as camera:
        rig = open_rig(args.rig, sys.stderr, sys.stdin)
        try:
            rerun = rerun_of(args)
            scan = run_live_scan(camera, rig, args.views, record=args.record, progress=bars,
                                 settle_s=args.settle,
                                 on_frame=None if rerun is None else rerun.captured)
        finally:
            rig.close()
            bars.close()
    if scan.error is not None:
        log.warning("scan stopped early after %d views: %s", len(scan.frames), scan.error)
    if len(scan.frames) < 3:
        raise scan.error or CaptureError(f"only {len(scan.frames)} views captured; need 3")
    return run_replay(args, frames=scan.frames)
