"""The pictures a CLI run adds to its outputs: ``preview.png`` and the ``--rerun`` log.

The glue between the CLI's options and :mod:`capture.outputs.preview` /
:mod:`capture.outputs.rerun_log`, so that each mode in :mod:`capture.app` needs one call.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from capture.outputs.preview import PreviewInputs

log = logging.getLogger(__name__)

PREVIEW = "preview.png"


def rerun_of(args: argparse.Namespace) -> Any:
    """The run's :class:`~capture.outputs.rerun_log.RerunLog`, or None without ``--rerun``."""
    return getattr(args, "rerun_log", None)


@contextlib.contextmanager
def run_extras(args: argparse.Namespace) -> Iterator[None]:
    """Around one run: opens the ``--rerun`` log (kept on ``args.rerun_log``), closes it
    when the run ends (the file kept only when the run completes)."""
    target = getattr(args, "rerun", None)
    if target is None:
        yield
        return
    from capture.outputs.rerun_log import rerun_log

    with rerun_log(target, True) as recording:
        args.rerun_log = recording
        try:
            yield
        finally:
            args.rerun_log = None


def preview_inputs(args: argparse.Namespace, report: dict[str, Any], generation: Any,
                   points: np.ndarray, fused: Any = None,
                   truth: tuple[np.ndarray, np.ndarray] | None = None) -> PreviewInputs:
    """A :class:`PreviewInputs` from a run's report, :class:`Generation`, cloud (N, 3) and,
    for recordings, its :class:`FusedCloud` and truth mesh in the output frame."""
    # The run's seconds as the report has them: fusion (recordings) plus every iMG step.
    seconds = sum(float(s["seconds"]) for s in report.get("stages", []))
    seconds += float(report.get("fusion", {}).get("seconds", {}).get("total", 0.0))
    frames = () if fused is None else tuple(
        (g.depth, g.mask) for g in fused.glimpses if g.depth is not None)
    truth_pm = report.get("truth", {}).get("pm_distance_m") if truth is not None else None
    return PreviewInputs(
        name=Path(str(report.get("input", "cloud"))).name,
        vertices=generation.vertices, faces=generation.faces, cloud=np.asarray(points),
        stages=tuple((s.name, s.vertices) for s in generation.stages),
        seconds=seconds, pm_cloud_to_mesh=report.get("pm_distance_cloud_to_mesh"),
        frames=frames, truth=truth, truth_pm=truth_pm,
    )


def preview_image(args: argparse.Namespace, report: dict[str, Any], generation: Any,
                  points: np.ndarray, fused: Any = None,
                  truth: tuple[np.ndarray, np.ndarray] | None = None,
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """``preview.png``'s pixels and the batch's thumbnail of the run, or None with
    ``--no-preview`` (drawn where the run's arrays are, written with the other outputs)."""
    if not getattr(args, "preview", True):
        return None
    try:
        import open3d  # noqa: F401 - the meshes are ray cast with it
    except ImportError:
        log.warning("preview.png not drawn: drawing meshes needs Open3D, which is not installed")
        return None
    from capture.outputs.preview import render_sheet, thumbnail

    t0 = time.perf_counter()
    inputs = preview_inputs(args, report, generation, points, fused, truth)
    pictures = render_sheet(inputs).image, thumbnail(inputs)
    log.info("preview drawn in %.2f s", time.perf_counter() - t0)
    return pictures
