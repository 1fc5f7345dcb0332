"""The ``img-capture`` command line: replay a recording, mesh a point cloud, or scan live."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from capture.errors import CaptureError
from img_core.errors import ImgError
from img_core.training.runtime import retain_freed_memory

log = logging.getLogger("img_capture")

DEFAULT_STAGES = "global,coarse,fine"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="img-capture",
        description=(
            "Turn a depth scan of an object on a turntable into an isomorphic mesh: the same "
            "reference icosphere deformed onto the object (iMG)."
        ),
    )
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--replay",
        metavar="RECORDING",
        help="replay a recording (.bag, .db3, .mcap, .r3d, Stray Scanner folder) and mesh it",
    )
    mode.add_argument(
        "--points", metavar="CLOUD",
        help="mesh a point cloud file (.ply, .pcd, .xyz, .xyzn, .pts; .obj, .off, .stl: their "
        "vertices)")
    mode.add_argument(
        "--live", action="store_true", help="scan live with an OAK camera on a turntable rig"
    )
    p.add_argument("-o", "--output", metavar="OUTDIR", default="out", help="output folder")

    mesh = p.add_argument_group("isomorphic mesh (iMG)")
    mesh.add_argument(
        "--ref-vertices",
        type=int,
        default=2562,
        metavar="N",
        help="reference icosphere vertices, 10*n^2+2 (2562, 36002, ...)",
    )
    mesh.add_argument(
        "--reference", metavar="MESH", help="use this genus-0 mesh as the reference instead"
    )
    mesh.add_argument(
        "--stages", default=DEFAULT_STAGES, help=f"stages to run (default {DEFAULT_STAGES})"
    )
    mesh.add_argument("--seed", type=int, default=0, help="random seed (same seed, same mesh)")
    mesh.add_argument(
        "--epochs-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="multiply every stage's training steps by F (e.g. 0.1 for a quick preview)",
    )
    mesh.add_argument(
        "--threads",
        type=int,
        default=0,
        metavar="N",
        help="CPU threads for torch (default 0: torch's choice, one per core; "
        "1 when other work shares the CPU)",
    )
    mesh.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto", help="torch device"
    )
    mesh.add_argument(
        "--no-fill-holes",
        dest="fill_holes",
        action="store_false",
        help="leave the mesh where the mapping put it over flat holes of the cloud (by default "
        "a hole such as the missing bottom of a turntable scan, which the mesh dents into, is "
        "spanned flat after every stage)",
    )
    mesh.add_argument(
        "--precision",
        choices=("auto", "float32", "bfloat16"),
        default="auto",
        help="arithmetic of the MLPs' hidden layers while training (default auto: bfloat16 on "
        "a CPU with AMX, about 1.7x faster; float32 otherwise); meshes are evaluated in float32",
    )

    rec = p.add_argument_group("recordings and fusion")
    rec.add_argument("--depth-topic", metavar="TOPIC", help="depth topic when a bag has several")
    rec.add_argument(
        "--points-target", type=int, default=2500, metavar="N", help="points in the fused cloud"
    )
    rec.add_argument(
        "--truth", metavar="MESH", help="ground-truth mesh: report the PM distance to it"
    )
    rec.add_argument("--max-frames", type=int, metavar="N", help="read at most N frames")

    live = p.add_argument_group("live scanning")
    live.add_argument(
        "--camera",
        default="oak://",
        metavar="URI",
        help="oak:// or oak://DEVICE_ID, or a depthai .mcap recording to replay as the camera",
    )
    live.add_argument(
        "--rig",
        default="manual",
        metavar="RIG",
        help="turntable: manual | timed:DEG_PER_S | serial:PORT[,baud=...,steps_per_deg=...]",
    )
    live.add_argument("--views", type=int, default=36, metavar="N", help="views per revolution")
    live.add_argument(
        "--settle", type=float, default=1.0, metavar="S",
        help="seconds to wait after each turn before grabbing a frame",
    )
    live.add_argument(
        "--record", metavar="PATH", help="also save the captured frames (.bag or .db3)"
    )

    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress (bars on a terminal, a line per quarter of each step "
                   "otherwise)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def _run(args: argparse.Namespace) -> int:
    # Imported here so that `--help` stays fast and never imports torch or open3d.
    from capture import app

    if args.threads < 0:
        raise CaptureError(f"--threads must be >= 0, got {args.threads}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    if args.points:
        return app.run_points(args)
    if args.replay:
        return app.run_replay(args)
    return app.run_live(args)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    retain_freed_memory()  # faster training steps; see img_core.runtime
    try:
        return _run(args)
    except (CaptureError, ImgError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted; nothing was written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
