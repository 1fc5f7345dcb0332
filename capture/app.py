"""The jobs behind the CLI's modes: each goes source -> cloud -> iMG -> outputs."""

from __future__ import annotations

import argparse

from capture.errors import CaptureError


def run_points(args: argparse.Namespace) -> int:
    raise CaptureError("--points is not implemented yet (img_core pipeline pending)")


def run_replay(args: argparse.Namespace) -> int:
    raise CaptureError("--replay is not implemented yet (capture pipeline pending)")


def run_live(args: argparse.Namespace) -> int:
    raise CaptureError("--live is not implemented yet (live capture pending)")
