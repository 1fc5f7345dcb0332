"""The ``img-capture`` command line: replay a recording, mesh a point cloud, or scan live."""

from __future__ import annotations

import argparse
import logging
import math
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
    mode.add_argument(
        "--batch", nargs="+", metavar="INPUT",
        help="mesh many inputs (recordings, clouds, folders or globs of them) into one "
        "dataset in OUTDIR: vertices.npy (N, V, 3), faces.npy, manifest.jsonl, items/NAME/; "
        "a rerun skips what is done")
    p.add_argument("-o", "--output", metavar="OUTDIR", default="out",
                   help="output folder (with --batch: the dataset folder)")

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

    scene = p.add_argument_group(
        "odd scenes (the turntable is found as the plane the object stands on, the object as "
        "the blob on it nearest the image centre; these narrow the search)"
    )
    scene.add_argument("--min-depth", type=float, metavar="M",
                       help="ignore pixels nearer than M metres")  # fmt: skip
    scene.add_argument("--max-depth", type=float, metavar="M",
                       help="ignore pixels farther than M metres (e.g. a wall behind)")  # fmt: skip
    scene.add_argument(
        "--roi", metavar="X0,Y0,X1,Y1",
        help="pixel region of interest (end-exclusive); the object is looked for in its middle",
    )  # fmt: skip
    angles = scene.add_mutually_exclusive_group()
    angles.add_argument(
        "--angles", metavar="A0,A1,...",
        help="turntable angle of each frame in degrees, for recordings without them; a first "
        "guess that registration refines (within 20 degrees, either sense)",
    )  # fmt: skip
    angles.add_argument(
        "--turn-step", type=float, metavar="DEG",
        help="equal turn between frames in degrees (frame k at k*DEG); a first guess, as --angles",
    )  # fmt: skip

    batch = p.add_argument_group(
        "batch (exit 0: every item done; 3: some failed, each a row with its error; "
        "130: interrupted, the finished items kept)")
    batch.add_argument(
        "--workers", type=int, metavar="N",
        help="worker processes meshing at once (default 1; with --ray: the cluster's CPUs / "
        "--threads); each gets cores / N torch threads unless --threads says")
    batch.add_argument(
        "--ray", nargs="?", const="auto", metavar="auto|local|ADDRESS",
        help="run the items on a Ray cluster (pip install 'img-capture[ray]'): auto = the "
        "cluster this machine belongs to (`ray start --head`), local = start one here, or a "
        "cluster's address; inputs must be readable at the same path on every node")
    batch.add_argument(
        "--gpus-per-worker", type=float, metavar="F",
        help="GPUs each Ray worker asks for (default 1 with --device cuda, else 0)")
    batch.add_argument("--retry-failed", action="store_true",
                       help="mesh again the items that failed in an earlier run")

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

    out = p.add_argument_group("pictures of the result")
    out.add_argument("--no-preview", dest="preview", action="store_false",
                     help="do not draw preview.png (the mesh and cloud coloured by their distance, "
                     "each step's mesh, depth frames) in the output folder")
    out.add_argument("--rerun", nargs="?", const="", metavar="FILE.rrd",
                     help="log frames, poses, clouds and each step's meshes to a Rerun recording "
                     "FILE.rrd, or to a spawned viewer without FILE (needs the rerun extra)")

    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress (bars on a terminal, a line per quarter of each step "
                   "otherwise)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


MAX_EPOCHS_SCALE = 10.0
"""Largest ``--epochs-scale``: ten times the paper's training is far past where it converged."""


def check_options(args: argparse.Namespace) -> None:
    """Ranges argparse does not check, each refused with one message naming the option."""
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise CaptureError(message)

    need(args.threads >= 0, f"--threads must be >= 0, got {args.threads}")
    need(args.max_frames is None or args.max_frames >= 1,
         f"--max-frames must be >= 1, got {args.max_frames}")
    need(args.points_target >= 0, f"--points-target must be >= 0, got {args.points_target}")
    need(bool(args.points) or args.points_target > 0,
         "--points-target 0 (keep every point) applies to --points; fusion needs a size")
    need(0 < args.epochs_scale <= MAX_EPOCHS_SCALE,
         f"--epochs-scale must be > 0 and <= {MAX_EPOCHS_SCALE:g}, got {args.epochs_scale}")
    need(0 <= args.seed < 2**63, f"--seed must be in 0 .. 2^63-1, got {args.seed}")
    n = math.isqrt(max(args.ref_vertices - 2, 0) // 10)
    need(args.ref_vertices >= 12 and 10 * n * n + 2 == args.ref_vertices,
         f"--ref-vertices must be 10*n^2+2 (642, 2562, 10242, 36002, ...), got "
         f"{args.ref_vertices}")
    if not args.reference:
        from img_core.budget import check_reference_budget

        check_reference_budget(args.ref_vertices)  # up front: not after minutes of fusion
    need(args.views >= 3, f"--views must be >= 3, got {args.views}")
    batch_only = [name for name, given in (
        ("--workers", args.workers is not None), ("--ray", args.ray is not None),
        ("--gpus-per-worker", args.gpus_per_worker is not None),
        ("--retry-failed", args.retry_failed)) if given]
    need(bool(args.batch) or not batch_only, f"{', '.join(batch_only)} applies to --batch only")
    need(args.workers is None or 1 <= args.workers <= 1024,
         f"--workers must be 1 .. 1024, got {args.workers}")
    need(args.gpus_per_worker is None or 0 <= args.gpus_per_worker <= 64,
         f"--gpus-per-worker must be 0 .. 64, got {args.gpus_per_worker}")
    need(not (args.batch and args.truth), "--truth names one mesh; it does not apply to --batch")
    need(not (args.batch and args.rerun is not None),
         "--rerun logs one run; it does not apply to --batch (each item has its preview.png, "
         "the dataset a contact_sheet.png)")
    need(0 <= args.settle <= 3600, f"--settle must be 0 .. 3600 seconds, got {args.settle}")


def _run(args: argparse.Namespace) -> int:
    # Imported here so that `--help` stays fast and never imports torch or open3d.
    from capture import app

    check_options(args)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    if args.batch:
        from capture.batch.run import run_batch

        return run_batch(args, warn=lambda line: print(f"warning: {line}", file=sys.stderr))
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
        from capture.outputs.run_extras import run_extras

        with run_extras(args):  # the --rerun log, kept only when the run completes
            return _run(args)
    except (CaptureError, ImgError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        print(f"error: {str(exc) or 'interrupted; nothing was written'}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
