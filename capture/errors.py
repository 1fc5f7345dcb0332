"""Errors raised by the capture package; the CLI turns each into one ``error: ...`` line."""

from __future__ import annotations


class CaptureError(Exception):
    """Base class: a problem with a recording, a device or the fusion of its frames."""


class RecordingError(CaptureError):
    """A recording is missing, unreadable, truncated or lacks what we need (depth, intrinsics)."""


class DeviceError(CaptureError):
    """A live device (camera, turntable controller) is absent or stopped answering."""


class FusionError(CaptureError):
    """The frames could not be fused into a usable point cloud (too few valid points, ...)."""
