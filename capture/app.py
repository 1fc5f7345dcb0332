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
from capture.outputs.run_extras import preview_image, rerun_of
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


def distance_measure():
    """The report's point-to-mesh distance and its name: Open3D's (the evaluation's reference
    implementation) when installed, else the steps' own exact query, so that ``--points``
    runs where Open3D is missing (it needs libusb; some platforms have no wheel)."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        from img_core.geometry.closest import point_to_mesh

        return point_to_mesh, "img_core.geometry.closest (Open3D not installed)"
    from img_core.geometry.metrics import point_to_mesh

    return point_to_mesh, "open3d RaycastingScene"


def mesh_report(generation, points: np.ndarray) -> dict[str, object]:
    """Report fields every mode shares: sizes, per-stage seconds/loss/quality."""
    from img_core.geometry import metrics

    point_to_mesh, measured_by = distance_measure()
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
                    point_to_mesh(points, s.vertices - centre, faces).mean()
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
        "distances_by": measured_by,
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "device": generation.device, "precision": generation.precision},
    }


def reduce_points(points: np.ndarray, target: int) -> tuple[np.ndarray, dict[str, object]]:
    """A cloud larger than ``target`` farthest-point sampled down to it, as fusion reduces its
    cloud (0: keep every point); returns the points and the report's ``reduction`` entry.

    iMG is meant for a few thousand points: its Sinkhorn matching and local clouds grow with
    the count (300,000 points took minutes and gigabytes to no better mesh)."""
    n = len(points)
    facts: dict[str, object] = {"input_points": n, "points_target": target, "method": "none"}
    if target <= 0 or n <= target:
        return points, facts
    try:
        import open3d as o3d
    except ImportError:
        kept = farthest_points(points, target)
    else:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        kept = np.asarray(cloud.farthest_point_down_sample(target).points, dtype=np.float64)
    log.warning("reduced the cloud from %d to %d points (farthest-point sampling; "
                "--points-target 0 keeps all)", n, len(kept))
    return kept, {**facts, "method": "farthest_point", "kept_points": len(kept)}


def farthest_points(points: np.ndarray, target: int) -> np.ndarray:
    """Farthest-point sampling from the first point, as Open3D's (used when it is missing):
    each next point is the one farthest from those already kept; returned in input order."""
    p = np.asarray(points, dtype=np.float64)
    chosen = np.empty(target, dtype=np.int64)
    chosen[0] = 0
    nearest = np.full(len(p), np.inf)
    for k in range(1, target):
        d = p - p[chosen[k - 1]]
        np.minimum(nearest, np.einsum("ij,ij->i", d, d), out=nearest)
        chosen[k] = int(nearest.argmax())
    return p[np.sort(chosen)]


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


@dataclasses.dataclass(frozen=True)
class ItemOutputs:
    """What one run writes, as arrays: the single modes write it to OUTDIR, the batch to
    ``items/NAME/`` (computed in a worker process, so plain arrays that pickle cheaply).

    ``meshes``: (stage name, (V, 3) vertices) in stage order, the last one the final mesh;
    ``cloud``: the fused cloud's points and normals (recordings only)."""

    report: dict[str, object]
    faces: np.ndarray
    meshes: list[tuple[str, np.ndarray]]
    cloud: tuple[np.ndarray, np.ndarray | None] | None = None
    preview: np.ndarray | None = None
    """preview.png's pixels (H, W, 3) uint8; None with ``--no-preview``."""
    thumbnail: np.ndarray | None = None
    """The final mesh's small render for a batch's contact sheet."""

    @property
    def vertices(self) -> np.ndarray:
        return self.meshes[-1][1]


def write_outputs(stage_dir: Path, outputs: ItemOutputs) -> None:
    """cloud.ply (recordings), mesh.ply (the final stage), mesh_<stage>.ply for every earlier
    stage, then report.json (last: a folder with a report is complete)."""
    from img_core.io import write_json, write_mesh_ply, write_points_ply

    if outputs.cloud is not None:
        write_points_ply(stage_dir / "cloud.ply", *outputs.cloud)
    write_mesh_ply(stage_dir / "mesh.ply", outputs.vertices, outputs.faces)
    for name, vertices in outputs.meshes[:-1]:
        write_mesh_ply(stage_dir / f"mesh_{name}.ply", vertices, outputs.faces)
    if outputs.preview is not None:
        from capture.outputs.preview import write_png
        from capture.outputs.run_extras import PREVIEW

        write_png(stage_dir / PREVIEW, outputs.preview)
    pause_for_tests("writing")
    write_json(stage_dir / "report.json", outputs.report)


def _outputs(args: argparse.Namespace, generation, report: dict[str, object], points,
             fused=None, truth=None) -> ItemOutputs:
    """The run's outputs; the preview is drawn here, where the run's arrays still are."""
    pictures = preview_image(args, report, generation, points, fused, truth)
    return ItemOutputs(report=report, faces=np.asarray(generation.faces),
                       meshes=[(s.name, np.asarray(s.vertices)) for s in generation.stages],
                       cloud=None if fused is None else (fused.points, fused.normals),
                       preview=pictures[0] if pictures else None,
                       thumbnail=pictures[1] if pictures else None)


def mesh_cloud_file(path: str | Path, args: argparse.Namespace, progress) -> ItemOutputs:
    """``--points``: read, check and reduce the cloud, then mesh it."""
    from img_core.io import read_points
    from img_core.validate import check_cloud

    points, reduction = reduce_points(check_cloud(read_points(path)), args.points_target)
    pause_for_tests("reading")
    generation = mesh_points(points, args, progress)
    report = {"mode": "points", "input": str(path), "reduction": reduction,
              **mesh_report(generation, points)}
    return _outputs(args, generation, report, points)


def run_points(args: argparse.Namespace) -> int:
    from img_core.io import atomic_outputs, check_outdir

    check_outdir(args.output)
    bars = progress_bars(args)
    try:
        outputs = mesh_cloud_file(args.points, args, bars)
    finally:
        bars.close()
    with atomic_outputs(args.output) as stage:
        write_outputs(stage, outputs)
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


def fuse_recording(location: str | None, args: argparse.Namespace, bars: Bars, frames=None):
    """Read (or take) frames and fuse them; returns (FusedCloud, source description, truth)."""
    from capture.fusion import fuse
    from capture.scene_options import given_angles, with_angles
    from capture.sources import SourceOptions, open_source
    from capture.synth.truth import load_truth

    config = fusion_config(args)
    angles = given_angles(getattr(args, "angles", None), getattr(args, "turn_step", None))
    truth = load_truth(location) if frames is None and location is not None else None
    true_poses = None if truth is None else list(truth.camera_to_object)
    rerun = rerun_of(args)
    logged = (lambda f: f) if rerun is None else rerun.frames
    if frames is not None:
        cloud = fuse(logged(with_angles(frames, angles)), config, bars, None)
        if rerun is not None:
            rerun.fused(cloud)
        return cloud, {"source": "live"}, None
    if location is None:
        raise CaptureError("no recording to replay")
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


def mesh_recording(location: str | None, args: argparse.Namespace, progress,
                   frames=None, warn=None) -> ItemOutputs:
    """``--replay`` / ``--live``: fuse the recording (or the captured ``frames``), then mesh
    the cloud. ``warn`` receives each of fusion's warning lines."""
    cloud, described, truth = fuse_recording(location, args, progress, frames)
    if hasattr(progress, "close"):
        progress.close()
    for line in cloud.figures.get("warnings", []):
        if warn is not None:
            warn(line)
    generation = mesh_points(cloud.points, args, progress)
    report = replay_report(cloud, described, generation, args, truth)
    truth_mesh = truth_in_output_frame(args.truth, cloud, truth) if args.truth else None
    return _outputs(args, generation, report, cloud.points, cloud, truth_mesh)


def _stderr_warning(line: str) -> None:
    sys.stderr.write(f"warning: {line}\n")


def run_replay(args: argparse.Namespace, frames=None) -> int:
    from img_core.io import atomic_outputs, check_outdir

    if args.truth and not Path(args.truth).is_file():
        raise CaptureError(f"truth mesh not found: {args.truth}")
    check_outdir(args.output)
    bars = progress_bars(args)
    try:
        outputs = mesh_recording(args.replay, args, bars, frames, warn=_stderr_warning)
    finally:
        bars.close()
    with atomic_outputs(args.output) as stage:
        write_outputs(stage, outputs)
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
