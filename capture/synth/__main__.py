"""``python -m capture.synth MESH -o scan.bag``: write a synthetic turntable recording."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from capture.errors import CaptureError
from capture.synth.recording import BUILTIN_SHAPES, load_mesh, synthesize
from capture.synth.render import TurntableScene
from capture.synth.sensor import SensorModel
from capture.synth.writers import WriteOptions

NOISE = {
    "none": SensorModel.ideal(),
    "low": SensorModel(noise_k=0.002, flying_prob=0.1, dropout_prob=0.002),
    "realistic": SensorModel(),
    "high": SensorModel(noise_k=0.008, flying_prob=0.5, dropout_prob=0.05),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m capture.synth",
        description="Render a depth-camera turntable scan of a mesh and write it as a bag, "
        "with the true mesh (MESH.truth.ply) and poses (MESH.poses.json) beside it.",
    )
    p.add_argument(
        "mesh", help=f"mesh file (PLY, OFF, OBJ, STL) or one of: {', '.join(BUILTIN_SHAPES)}"
    )
    p.add_argument(
        "-o", "--output", required=True, help="scan.bag, scan.db3, scan.mcap or a folder"
    )
    p.add_argument("--views", type=int, default=36, help="frames per revolution (default 36)")
    p.add_argument(
        "--angles",
        help="comma-separated turntable angles in degrees, one view each "
        "(e.g. 0,34,90,180,270,315); overrides --views",
    )
    p.add_argument("--size", default="640x480", help="image size WxH (default 640x480)")
    p.add_argument("--noise", choices=list(NOISE), default="realistic", help="sensor model")
    p.add_argument(
        "--depth-unit", type=float, default=0.001, help="metres per count (0.001/0.0001)"
    )
    p.add_argument(
        "--object-size", type=float, default=0.15, help="largest extent of the object (m)"
    )
    p.add_argument("--distance", type=float, default=0.5, help="camera distance (m)")
    p.add_argument("--elevation", type=float, default=25.0, help="camera elevation (degrees)")
    p.add_argument("--disc-radius", type=float, default=0.15, help="turntable disc radius (m)")
    p.add_argument("--occluder", action="store_true", help="add a pole between camera and object")
    p.add_argument(
        "--wall", type=float, metavar="M", help="a wall this far behind the turntable axis (m)"
    )
    p.add_argument(
        "--table",
        nargs="?",
        const="1.2x0.8",
        metavar="WxD",
        help="a table top under the turntable, W x D metres (default 1.2x0.8)",
    )
    p.add_argument(
        "--table-drop",
        type=float,
        default=0.0,
        help="table top this far below the disc's bottom, on a turntable base (m)",
    )
    p.add_argument(
        "--clutter", type=int, default=0, metavar="N", help="N boxes/cylinders beside the disc"
    )
    p.add_argument("--hand", action="store_true", help="a hand reaching in beside the object")
    p.add_argument(
        "--max-range",
        type=float,
        help="sensor range limit (m; default 1.5, or 4 with --wall)",
    )
    p.add_argument("--no-angles", action="store_true", help="do not record the turntable angles")
    p.add_argument("--no-color", action="store_true", help="depth only")
    p.add_argument("--layout", choices=["realsense", "generic"], default="realsense")
    p.add_argument("--compressed-depth", action="store_true", help="compressedDepth PNG images")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    return p


def _size(text: str, name: str = "--size", kind: type = int) -> tuple:
    try:
        w, h = (kind(x) for x in text.lower().split("x"))
    except ValueError:
        raise CaptureError(f"{name} must look like 640x480, got {text!r}") from None
    return w, h


def _angles(text: str | None) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        angles = tuple(float(a) for a in text.split(","))
    except ValueError:
        raise CaptureError(f"--angles must be comma-separated degrees, got {text!r}") from None
    return angles


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        width, height = _size(args.size)
        table = None if args.table is None else _size(args.table, "--table", float)
        max_range = args.max_range or (4.0 if args.wall is not None else 1.5)
        scene = TurntableScene(
            views=args.views,
            angles=_angles(args.angles),
            width=width,
            height=height,
            camera_distance=args.distance,
            elevation_deg=args.elevation,
            object_size=args.object_size,
            disc_radius=args.disc_radius,
            occluder=args.occluder,
            wall_distance=args.wall,
            table_size=table,
            table_drop=args.table_drop,
            clutter=args.clutter,
            hand=args.hand,
            color=not args.no_color,
            sensor=replace(NOISE[args.noise], depth_unit=args.depth_unit, max_range=max_range),
            seed=args.seed,
        )
        options = WriteOptions(layout=args.layout, compressed_depth=args.compressed_depth)
        vertices, faces = load_mesh(args.mesh)
        out = synthesize(vertices, faces, args.output, scene, options, angles=not args.no_angles)
    except CaptureError as err:
        sys.stderr.write(f"error: {err}\n")
        return 1
    sys.stdout.write(
        f"wrote {out.recording} ({scene.views} views), {out.truth_mesh}, {out.poses}\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
