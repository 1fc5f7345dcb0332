"""Benchmark of the fusion stage on synthetic turntable recordings: prints one table.

    python -m capture.bench_fusion [--views 36] [--width 640] [--height 480] [--shape blob]

Each recording is rendered in memory first (not timed), then fused; the table gives the fusion
time, the mean and 95th-percentile distance of the fused points to the ground-truth mesh
(Open3D ``RaycastingScene.compute_distance``) and the views' rotation errors against the true
poses. The budget is 10 s per 36-frame 640x480 recording on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import time

import numpy as np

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

HEAVY_NOISE = SensorModel(noise_sigma0=0.0005, noise_k=0.012, dropout_prob=0.05, flying_prob=0.6)
"""About 3.5 mm depth noise at 0.5 m, 5 % dropouts, many flying pixels."""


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


CASES = (
    Case("turntable angles", True, False, SensorModel(), False),
    Case("no angles (ICP + pose graph)", False, False, SensorModel(), False),
    Case("exact poses (refined)", False, True, SensorModel(), False),
    Case("noisy poses 1deg/3mm (refined)", False, True, SensorModel(), False, 1.0, 0.003),
    Case("heavy noise + occluder, angles", True, False, HEAVY_NOISE, True),
    Case("heavy noise + occluder, no angles", False, False, HEAVY_NOISE, True),
)


def truth_distance(fused: FusedCloud, vertices: np.ndarray, faces: np.ndarray,
                   first_pose: np.ndarray) -> np.ndarray:  # fmt: skip
    """(N,) distance (m) of each fused point to the mesh, compared in the first camera's frame.

    vertices: (V, 3) the mesh in the world frame of ``first_pose`` (4, 4) camera-to-world.
    """
    import open3d as o3d

    to_world = first_pose @ np.linalg.inv(fused.transform)
    pts = fused.points @ to_world[:3, :3].T + to_world[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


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
    for f in frames:
        pose = None
        if case.keep_poses:
            pose = f.pose @ _shake(rng, case.pose_noise_deg, case.pose_noise_m)
        angle = f.turntable_deg if case.keep_angles else None
        out.append(dataclasses.replace(f, turntable_deg=angle, pose=pose, meta={}))
    return out


def run_case(case: Case, args: argparse.Namespace, mesh: tuple[np.ndarray, np.ndarray]) -> dict:
    scene = TurntableScene(
        views=args.views, width=args.width, height=args.height, sensor=case.sensor,
        occluder=case.occluder, color=False, seed=args.seed,
    )  # fmt: skip
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    frames = strip(list(render_turntable(*mesh, scene)), case, rng)
    render_s = time.perf_counter() - t0
    poses = true_poses(scene)
    t0, c0 = time.perf_counter(), time.process_time()
    fused = fuse(frames, FusionConfig(points_target=args.points), true_poses=poses)
    fuse_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    vertices = place_on_disc(mesh[0], scene.object_size)
    dist = truth_distance(fused, vertices, mesh[1], poses[0])
    errors = [v.rotation_error_deg for v in fused.views if v.rotation_error_deg is not None]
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
        "fitness": float(fused.figures["fitness_mean"]),
        "zmin_mm": 1e3 * float(fused.points[:, 2].min()),
        "seconds": fused.figures["seconds"],
    }


COLUMNS = (
    ("recording", -34, ("case", "<34")),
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
)
"""(title, width (negative: left-aligned), (result key, format)) of each table column."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, default=36)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--points", type=int, default=2500)
    parser.add_argument("--shape", choices=("blob", "superquadric"), default="blob")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    mesh = shapes.blob() if args.shape == "blob" else shapes.superquadric()
    # Imported before the clock starts, as a pipeline run has them loaded already.
    for name in ("open3d", "scipy.ndimage", "scipy.sparse.linalg", "scipy.spatial"):
        importlib.import_module(name)
    print(
        f"fusion benchmark: {args.views} views {args.width}x{args.height}, shape {args.shape} "
        f"(15 cm, camera at 0.5 m), budget {BUDGET_S:.0f} s"
    )
    header = " ".join(f"{title:>{width}}" if width > 0 else f"{title:{-width}}"
                      for title, width, _ in COLUMNS)  # fmt: skip
    print(header + "  steps (s)")
    print("-" * (len(header) + 11))
    slow = False
    for case in CASES:
        r = run_case(case, args, mesh)
        steps = " ".join(f"{k}={v:.1f}" for k, v in r["seconds"].items() if k != "total")
        slow |= r["fuse_s"] > BUDGET_S
        row = " ".join(format(r[key], spec) for _, _, (key, spec) in COLUMNS)
        print(row + "  " + steps, flush=True)
    print(
        "fuse s: wall clock; cpu s: this process's CPU time (all threads); rotation errors in "
        "degrees; distances to the ground-truth mesh; zmin: lowest point above the disc"
    )
    print("over budget" if slow else f"all within {BUDGET_S:.0f} s")
    return 1 if slow else 0


if __name__ == "__main__":
    raise SystemExit(main())
