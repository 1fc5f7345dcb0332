"""Benchmark of the fusion stage on turntable recordings with known truth: prints one table.

    python -m capture.bench_fusion [--views 36] [--width 640] [--height 480] [--shape blob]
                                   [--case TEXT ...] [--quick] [--data DIR] [--list]

Each recording is made first (not timed), then fused; the table gives the fusion time, the mean
and 95th-percentile distance of the fused points to the ground-truth mesh (Open3D
``RaycastingScene.compute_distance``) and the views' rotation errors against the true poses.
The first rows are the blob on an empty rig (budget 10 s per 36 frames at 640x480 on a 2-core
CPU); the rest are issue 37's harder recordings (budget 5 s): a wall, a big table, clutter and
a hand in the room, 6/8/12 views with and without angles, irregular angles given as nominal
ones, the Stanford bunny's real range scans (:mod:`capture.synth.stanford`: as pure turns, and
each where its registration puts it, with and without the disc; skipped without the data) and
librealsense-written files (skipped without ``capture.synth.librealsense``). A case whose
fusion fails prints its error in its row.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import FusionError
from capture.frames import DepthFrame
from capture.fusion import FusedCloud, FusionConfig, fuse
from capture.synth import (
    SensorModel,
    TurntableScene,
    place_on_disc,
    render_turntable,
    shapes,
    true_poses,
)

BUDGET_S = 10.0
"""Wall-clock budget of the original cases (36 frames of the 15 cm blob at 0.5 m)."""
ISSUE_BUDGET_S = 5.0
"""Issue 37's budget for the harder scenes: 36 frames at 640x480."""

HEAVY_NOISE = SensorModel(noise_sigma0=0.0005, noise_k=0.012, dropout_prob=0.05, flying_prob=0.6)
"""About 3.5 mm depth noise at 0.5 m, 5 % dropouts, many flying pixels."""

RIG = (
    ("camera_distance", 0.45), ("elevation_deg", 20.0), ("object_size", 0.1),
    ("disc_radius", 0.06),
)  # fmt: skip
"""Issue 37's rig: a 100 mm object on a 120 mm disc, the camera 0.45 m away and 20 degrees up."""
RIG_SENSOR = SensorModel(depth_unit=0.0001, max_range=4.0)
"""A D435-like camera in 0.1 mm units, reaching the wall."""
SCAN_SENSOR = SensorModel.ideal(depth_unit=0.0001)
"""The Stanford scans carry their scanner's noise: the camera only quantises."""
WALL = (("wall_distance", 1.6),)
TABLE = (("table_size", (1.2, 0.8)),)
CLUTTER = (*TABLE, ("clutter", 6))
ROOM = (*WALL, *TABLE, ("table_drop", 0.03), ("clutter", 6), ("hand", True))
REGISTERED = (("placement", "registered"), ("disc", False))
"""Each Stanford scan where bun.conf puts it (bun045, bun315 moved), no disc in view."""
IRREGULAR = (0.0, 34.0, 90.0, 180.0, 270.0, 315.0)
NOMINAL = (0.0, 45.0, 90.0, 180.0, 270.0, 315.0)


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    keep_angles: bool
    keep_poses: bool
    sensor: SensorModel
    occluder: bool
    pose_noise_deg: float = 0.0
    """Per-frame random rotation (1 sigma per axis, about the camera) added to the poses."""
    pose_noise_m: float = 0.0
    scene: tuple[tuple[str, Any], ...] = ()
    """TurntableScene fields set on top of the command line's (views, size, seed)."""
    given_angles: tuple[float, ...] | None = None
    """Angles handed to fusion instead of the true ones (a first guess), one per frame."""
    source: str = "render"
    """"render" (in memory), "stanford" (the real scans) or "librealsense-bag" / "-db3"
    (rendered, written by librealsense, read back by our sources)."""
    stanford: tuple[tuple[str, Any], ...] = ()
    """:class:`~capture.synth.stanford.StanfordConfig` fields of a "stanford" case."""

    @property
    def budget(self) -> float:
        return BUDGET_S if not self.scene and self.source == "render" else ISSUE_BUDGET_S


def _rig(*extra, views: int | None = None, angles: tuple[float, ...] | None = None):
    fields = [*RIG, *extra]
    if views is not None:
        fields.append(("views", views))
    if angles is not None:
        fields.append(("angles", angles))
    return tuple(fields)


_PLAIN = SensorModel()
CASES = (
    Case("turntable angles", True, False, _PLAIN, False),
    Case("no angles (ICP + pose graph)", False, False, _PLAIN, False),
    Case("exact poses (refined)", False, True, _PLAIN, False),
    Case("noisy poses 1deg/3mm (refined)", False, True, _PLAIN, False, 1.0, 0.003),
    Case("heavy noise + occluder, angles", True, False, HEAVY_NOISE, True),
    Case("heavy noise + occluder, no angles", False, False, HEAVY_NOISE, True),
    Case("wall 1.6 m, angles", True, False, RIG_SENSOR, False, scene=_rig(*WALL)),
    Case("wall 1.6 m, no angles", False, False, RIG_SENSOR, False, scene=_rig(*WALL)),
    Case("big table, no angles", False, False, RIG_SENSOR, False, scene=_rig(*TABLE)),
    Case("table + clutter, no angles", False, False, RIG_SENSOR, False, scene=_rig(*CLUTTER)),
    Case("room: wall table clutter hand", False, False, RIG_SENSOR, False, scene=_rig(*ROOM)),
    *(
        Case(f"{n} views, {'angles' if a else 'no angles'}", a, False, RIG_SENSOR, False,
             scene=_rig(views=n))
        for n in (6, 8, 12) for a in (True, False)
    ),
    Case("6 irregular, nominal angles", True, False, RIG_SENSOR, False,
         scene=_rig(angles=IRREGULAR), given_angles=NOMINAL),
    Case("6 irregular, no angles", False, False, RIG_SENSOR, False, scene=_rig(angles=IRREGULAR)),
    Case("stanford 6, no angles", False, False, SCAN_SENSOR, False, source="stanford"),
    Case("stanford 6, nominal angles", True, False, SCAN_SENSOR, False, source="stanford",
         given_angles=NOMINAL),
    Case("stanford 6 registered, no disc, no angles", False, False, SCAN_SENSOR, False,
         source="stanford", stanford=REGISTERED),
    Case("stanford 6 registered, no disc, nominal angles", True, False, SCAN_SENSOR, False,
         source="stanford", stanford=REGISTERED, given_angles=NOMINAL),
    Case("stanford 6 registered, disc, no angles", False, False, SCAN_SENSOR, False,
         source="stanford", stanford=(("placement", "registered"),)),
    Case("librealsense .db3, wall, no angles", False, False, RIG_SENSOR, False,
         scene=_rig(*WALL), source="librealsense-db3"),
)  # fmt: skip


class UnavailableError(Exception):
    """A case that cannot run here (no data, no librealsense writer); the row says why."""


def truth_distance(fused: FusedCloud, vertices: np.ndarray, faces: np.ndarray,
                   first_pose: np.ndarray) -> np.ndarray:  # fmt: skip
    """(N,) distance (m) of each fused point to the mesh, compared in the first camera's frame.

    vertices: (V, 3) the mesh in the world frame of ``first_pose`` (4, 4) camera-to-world.
    """
    import open3d as o3d

    to_world = first_pose @ np.linalg.inv(fused.transform)
    pts = fused.points @ to_world[:3, :3].T + to_world[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    # call-overload: Open3D's stub makes Tensor's dtype and device required; they default.
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)),  # type: ignore[call-overload]
        o3d.core.Tensor(faces.astype(np.uint32)),  # type: ignore[call-overload]
    )
    query = o3d.core.Tensor(pts.astype(np.float32))  # type: ignore[call-overload]
    return scene.compute_distance(query).numpy()


def _shake(rng: np.random.Generator, deg: float, metres: float) -> np.ndarray:
    """(4, 4) a small random rigid motion: odometry error of one frame."""
    import open3d as o3d

    out = np.eye(4)
    out[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz(rng.normal(0, np.radians(deg), 3))
    out[:3, 3] = rng.normal(0, metres, 3)
    return out


def strip(frames: list[DepthFrame], case: Case, rng: np.random.Generator) -> list[DepthFrame]:
    """The frames as a recording without angles and/or poses (or with noisy ones) gives them."""
    out = []
    for i, f in enumerate(frames):
        pose = None
        if case.keep_poses:
            pose = f.pose @ _shake(rng, case.pose_noise_deg, case.pose_noise_m)
        angle = f.turntable_deg if case.keep_angles else None
        if case.keep_angles and case.given_angles is not None:
            angle = case.given_angles[i]
        out.append(dataclasses.replace(f, turntable_deg=angle, pose=pose, meta={}))
    return out


@dataclasses.dataclass(frozen=True)
class Recording:
    """What a case fuses and what it is scored against."""

    frames: list[DepthFrame]
    """With their true angles and poses; :func:`strip` takes away what the case hides."""
    poses: np.ndarray
    """(N, 4, 4) true camera-to-object poses."""
    vertices: np.ndarray
    """(V, 3) the truth mesh in the object frame."""
    faces: np.ndarray


def _render(
    case: Case, args: argparse.Namespace, mesh: tuple[np.ndarray, np.ndarray]
) -> tuple[Recording, TurntableScene]:
    scene = TurntableScene(
        views=args.views, width=args.width, height=args.height, sensor=case.sensor,
        occluder=case.occluder, color=False, seed=args.seed,
    )  # fmt: skip
    scene = dataclasses.replace(scene, **dict(case.scene))
    frames = list(render_turntable(*mesh, scene))
    truth = place_on_disc(mesh[0], scene.object_size)
    return Recording(frames, true_poses(scene), truth, mesh[1]), scene


def _stanford(case: Case, args: argparse.Namespace, cache: dict) -> Recording:
    from capture.synth import stanford

    key = ("stanford", case.sensor, case.stanford)
    if key not in cache:
        if not stanford.has_stanford_data(args.data):
            where = args.data or stanford.default_data_dir()
            raise UnavailableError(f"no Stanford scans under {where}")
        config = stanford.StanfordConfig(width=args.width, height=args.height, color=False,
                                         sensor=case.sensor, seed=args.seed)  # fmt: skip
        config = dataclasses.replace(config, **dict(case.stanford))
        rec = stanford.convert(args.data, config)
        assert rec.scene.angles is not None  # convert() sets the fitted angles
        truths = zip(rec.frames, rec.scene.angles, rec.camera_to_object)
        frames = [dataclasses.replace(f, turntable_deg=a, pose=p) for f, a, p in truths]
        cache[key] = Recording(frames, rec.camera_to_object, rec.truth_vertices, rec.truth_faces)
    return cache[key]


def _librealsense(case: Case, args: argparse.Namespace, mesh) -> Recording:
    """Render, write with librealsense's own recorder, read back with our sources."""
    try:
        from capture.synth.librealsense import write_with_librealsense
    except ImportError as err:
        raise UnavailableError(f"capture.synth.librealsense not available ({err})") from None
    from capture.errors import CaptureError
    from capture.sources import open_source

    rec, scene = _render(case, args, mesh)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-fusion-") as tmp:
            path = Path(tmp) / f"scan.{case.source.rsplit('-', 1)[1]}"
            written = write_with_librealsense(rec.frames, path, scene.sensor.depth_unit) or path
            with open_source(written) as src:
                frames = list(src.frames())
    except CaptureError as err:
        raise UnavailableError(f"librealsense recording failed: {err}") from None
    if len(frames) != len(rec.frames):
        got = f"{len(frames)} of {len(rec.frames)}"
        raise UnavailableError(f"librealsense recording holds {got} frames")
    frames = [dataclasses.replace(f, turntable_deg=t.turntable_deg, pose=t.pose)
              for f, t in zip(frames, rec.frames)]  # fmt: skip
    return dataclasses.replace(rec, frames=frames)


def recording(case: Case, args: argparse.Namespace, mesh, cache: dict) -> Recording:
    """The case's :class:`Recording`; :class:`UnavailableError` when it cannot be made here."""
    if case.source == "stanford":
        return _stanford(case, args, cache)
    if case.source.startswith("librealsense-"):
        return _librealsense(case, args, mesh)
    return _render(case, args, mesh)[0]


def run_case(case: Case, args: argparse.Namespace, mesh: tuple[np.ndarray, np.ndarray],
             cache: dict | None = None) -> dict:  # fmt: skip
    """Fuse one case; a row dict, with ``error`` set (and no figures) when fusion fails."""
    t0 = time.perf_counter()
    rec = recording(case, args, mesh, {} if cache is None else cache)
    rng = np.random.default_rng(args.seed)
    frames = strip(rec.frames, case, rng)
    render_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        # Given angles are a user's first guess (as --angles gives them), not a rig's record.
        config = FusionConfig(points_target=args.points,
                              trust_angles=case.given_angles is None)  # fmt: skip
        fused = fuse(frames, config, true_poses=list(rec.poses))
    except FusionError as err:
        return {"case": case.name, "error": f"FusionError: {err}",
                "fuse_s": time.perf_counter() - t0}  # fmt: skip
    fuse_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    dist = truth_distance(fused, rec.vertices, rec.faces, rec.poses[fused.reference])
    errors = [v.rotation_error_deg for v in fused.views if v.rotation_error_deg is not None]
    fitness = fused.figures["fitness_mean"]
    assert isinstance(fitness, float)  # fuse() stores a float
    return {
        "case": case.name,
        "mode": fused.figures["mode"],
        "render_s": render_s,
        "fuse_s": fuse_s,
        "cpu_s": cpu_s,
        "used": f"{fused.frames_used}/{fused.frames_read}",
        "points": len(fused.points),
        "mean_mm": 1e3 * float(dist.mean()),
        "p95_mm": 1e3 * float(np.percentile(dist, 95)),
        "rot_mean": float(np.mean(errors)),
        "rot_max": float(np.max(errors)),
        "fitness": fitness,
        "zmin_mm": 1e3 * float(fused.points[:, 2].min()),
        "warned": "warn" if fused.figures.get("warnings") else "-",
        "seconds": fused.figures["seconds"],
    }


COLUMNS = (
    ("recording", -36, ("case", "<36")),
    ("mode", -9, ("mode", "<9")),
    ("fuse s", 6, ("fuse_s", "6.2f")),
    ("cpu s", 5, ("cpu_s", "5.1f")),
    ("views", 6, ("used", ">6")),
    ("pts", 5, ("points", "5d")),
    ("mean mm", 7, ("mean_mm", "7.3f")),
    ("p95 mm", 6, ("p95_mm", "6.3f")),
    ("rot mean", 8, ("rot_mean", "8.3f")),
    ("rot max", 7, ("rot_max", "7.3f")),
    ("fit", 5, ("fitness", "5.2f")),
    ("zmin mm", 7, ("zmin_mm", "7.2f")),
    ("flag", 4, ("warned", ">4")),
)
"""(title, width (negative: left-aligned), (result key, format)) of each table column."""


def _selected(cases: tuple[Case, ...], names: list[str] | None) -> list[Case]:
    if not names:
        return list(cases)
    return [c for c in cases if any(n.lower() in c.name.lower() for n in names)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, default=36)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--points", type=int, default=2500)
    parser.add_argument("--shape", choices=("blob", "superquadric"), default="blob")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--case", action="append", metavar="TEXT",
                        help="run the cases whose name holds TEXT (repeatable)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="320x240 images, a quick look")
    parser.add_argument("--data", type=Path, help="benchmark data folder (Stanford scans)")
    parser.add_argument("--list", action="store_true", help="list the cases and stop")
    args = parser.parse_args(argv)
    if args.quick:
        args.width, args.height = 320, 240
    cases = _selected(CASES, args.case)
    if args.list or not cases:
        print("\n".join(c.name for c in CASES))
        return 0 if args.list else 1
    mesh = shapes.blob() if args.shape == "blob" else shapes.superquadric()
    # Imported before the clock starts, as a pipeline run has them loaded already.
    for name in ("open3d", "scipy.ndimage", "scipy.sparse.linalg", "scipy.spatial"):
        importlib.import_module(name)
    print(
        f"fusion benchmark: {args.views} views {args.width}x{args.height}, shape {args.shape} "
        f"(15 cm, camera at 0.5 m), budget {BUDGET_S:.0f} s; issue-37 rows: 10 cm on a 12 cm "
        f"disc, camera 0.45 m, 20 deg up, 0.1 mm units, budget {ISSUE_BUDGET_S:.0f} s"
    )
    header = " ".join(f"{title:>{width}}" if width > 0 else f"{title:{-width}}"
                      for title, width, _ in COLUMNS)  # fmt: skip
    print(header + "  steps (s)")
    print("-" * (len(header) + 11))
    slow = False
    cache: dict = {}
    for case in cases:
        try:
            r = run_case(case, args, mesh, cache)
        except UnavailableError as why:
            print(f"{case.name:<{-COLUMNS[0][1]}} skipped: {why}", flush=True)
            continue
        if "error" in r:
            print(f"{case.name:<{-COLUMNS[0][1]}} {r['error']} ({r['fuse_s']:.1f} s)", flush=True)
            continue
        steps = " ".join(f"{k}={v:.1f}" for k, v in r["seconds"].items() if k != "total")
        slow |= r["fuse_s"] > case.budget
        row = " ".join(format(r[key], spec) for _, _, (key, spec) in COLUMNS)
        print(row + "  " + steps, flush=True)
    print(
        "fuse s: wall clock; cpu s: this process's CPU time (all threads); rotation errors in "
        "degrees; distances to the ground-truth mesh; zmin: lowest point above the disc; "
        "flag: fusion warned that some views are uncertain (report.json fusion.warnings)"
    )
    print("over budget" if slow else "all within budget")
    return 1 if slow else 0


if __name__ == "__main__":
    raise SystemExit(main())
