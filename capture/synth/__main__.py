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
    p.add_argument("--occluder", action="store_true", help="add a pole between camera and object")
    p.add_argument("--no-color", action="store_true", help="depth only")
    p.add_argument("--layout", choices=["realsense", "generic"], default="realsense")
    p.add_argument("--compressed-depth", action="store_true", help="compressedDepth PNG images")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    return p


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise CaptureError(f"--size must look like 640x480, got {text!r}") from None
    return w, h


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        width, height = _size(args.size)
        scene = TurntableScene(
            views=args.views,
            width=width,
            height=height,
            camera_distance=args.distance,
            elevation_deg=args.elevation,
            object_size=args.object_size,
            occluder=args.occluder,
            color=not args.no_color,
            sensor=replace(NOISE[args.noise], depth_unit=args.depth_unit),
            seed=args.seed,
        )
        options = WriteOptions(layout=args.layout, compressed_depth=args.compressed_depth)
        vertices, faces = load_mesh(args.mesh)
        out = synthesize(vertices, faces, args.output, scene, options)
    except CaptureError as err:
        sys.stderr.write(f"error: {err}\n")
        return 1
    sys.stdout.write(
        f"wrote {out.recording} ({scene.views} views), {out.truth_mesh}, {out.poses}\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
