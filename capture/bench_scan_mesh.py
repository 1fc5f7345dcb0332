"""Benchmark of whole scans: recording -> fused cloud -> isomorphic mesh, against the truth.

    python -m capture.bench_scan_mesh [--case NAME ...] [--epochs-scale 1.0] [--seed 0]

For each of ``capture.bench_fusion``'s cases named (default: a cluttered scene and the
Stanford scans), the recording is fused, iMG meshes the cloud (the CLI's defaults), and
Open3D's screened Poisson reconstruction (depth 8) meshes the same cloud for comparison. The
table gives the PM distance (mm) of each mesh to the true mesh, in the frame the true poses
give and after a rigid ICP alignment of the mesh to the truth (registration error aside).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from capture import bench_fusion
from capture.fusion import FusionConfig, fuse

DEFAULT_CASES = (
    "table + clutter, no angles",
    "room: wall table clutter hand",
    "stanford 6, no angles",
    "stanford 6 registered, no disc, no angles",
)


def _truth_in_output(fused, rec) -> np.ndarray:
    """(V, 3) the true mesh's vertices in the fused cloud's output frame."""
    to_out = fused.transform @ np.linalg.inv(rec.poses[fused.reference])
    return rec.vertices @ to_out[:3, :3].T + to_out[:3, 3]


def _aligned(vertices: np.ndarray, truth_v: np.ndarray, truth_f: np.ndarray) -> np.ndarray:
    """``vertices`` (V, 3) moved by the rigid motion (point-to-plane ICP) onto the truth."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(truth_v), o3d.utility.Vector3iVector(truth_f.astype(np.int32))
    )
    target = mesh.sample_points_uniformly(20000)
    target.estimate_normals()
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vertices))
    reg = o3d.pipelines.registration
    fit = reg.registration_icp(source, target, 0.005, np.eye(4),
                               reg.TransformationEstimationPointToPlane())  # fmt: skip
    t = np.asarray(fit.transformation)
    return vertices @ t[:3, :3].T + t[:3, 3]


def _poisson(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=8)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def run(case, args, mesh, cache) -> dict:
    import img_core
    from img_core.config import scaled_epochs
    from img_core.geometry import metrics

    rec = bench_fusion.recording(case, args, mesh, cache)
    frames = bench_fusion.strip(rec.frames, case, np.random.default_rng(args.seed))
    t0 = time.perf_counter()
    config = FusionConfig(trust_angles=case.given_angles is None)
    fused = fuse(frames, config, true_poses=list(rec.poses))
    fuse_s = time.perf_counter() - t0
    tv = _truth_in_output(fused, rec)
    t0 = time.perf_counter()
    gen = img_core.generate(fused.points, config=scaled_epochs(img_core.ImgConfig(),
                                                                args.epochs_scale),
                            seed=args.seed)  # fmt: skip
    mesh_s = time.perf_counter() - t0
    assert fused.normals is not None  # FusionConfig.normals is on by default
    pv, pf = _poisson(fused.points, fused.normals)
    row = {"case": case.name, "fuse_s": fuse_s, "mesh_s": mesh_s,
           "cloud": 1e3 * float(metrics.point_to_mesh(fused.points, tv, rec.faces).mean())}
    for name, (v, f) in (("img", (gen.vertices, gen.faces)), ("poisson", (pv, pf))):
        row[name] = 1e3 * metrics.pm_distance(v, f, tv, rec.faces).value
        row[name + "_aligned"] = 1e3 * metrics.pm_distance(_aligned(v, tv, rec.faces), f, tv,
                                                           rec.faces).value  # fmt: skip
    warnings = fused.figures.get("warnings", [])
    assert isinstance(warnings, list)  # fuse() stores a list
    row["warnings"] = len(warnings)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--case", action="append", help="a bench_fusion case (repeatable)")
    parser.add_argument("--epochs-scale", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", default=None, help="benchmark data folder (Stanford scans)")
    args = parser.parse_args(argv)
    args.views, args.width, args.height, args.points = 36, 640, 480, 2500
    from img_core.training.runtime import retain_freed_memory

    retain_freed_memory()
    from capture.synth.shapes import blob

    mesh = blob()
    names = args.case or list(DEFAULT_CASES)
    cases = [c for c in bench_fusion.CASES if c.name in names]
    print(f"scan -> mesh benchmark: 2,562-vertex iMG (epochs x{args.epochs_scale}) and Poisson "
          "depth 8 on the same fused cloud; PM distance to the true mesh in mm")  # fmt: skip
    head = (f"{'recording':44s} {'cloud':>6s} {'iMG':>6s} {'iMG al':>6s} {'Poiss':>6s} "
            f"{'Po al':>6s} {'fuse s':>6s} {'mesh s':>6s} warn")  # fmt: skip
    print(head)
    print("-" * len(head))
    cache: dict = {}
    for case in cases:
        try:
            r = run(case, args, mesh, cache)
        except Exception as err:  # a row per case, whatever fails
            print(f"{case.name:44s} {type(err).__name__}: {err}", flush=True)
            continue
        print(f"{r['case']:44s} {r['cloud']:6.3f} {r['img']:6.3f} {r['img_aligned']:6.3f} "
              f"{r['poisson']:6.3f} {r['poisson_aligned']:6.3f} {r['fuse_s']:6.2f} "
              f"{r['mesh_s']:6.1f} {r['warnings']:4d}", flush=True)  # fmt: skip
    print("cloud: fused cloud to truth (mean); al: after a rigid ICP alignment to the truth")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
