"""Write depth frames through librealsense's own recorder (pyrealsense2's ``rs.recorder``).

A ``software_device`` with a depth sensor (and a colour sensor when the frames carry colour and
``color`` is set) streams the frames into ``rs.recorder``, as librealsense's own examples do, so
the file is exactly what librealsense writes: ROS2 ``.db3`` from pyrealsense2 2.58 on
(compressedDepth PNG depth and PNG colour unless ``compress=False``), ROS1 before that, whatever
the file is called. The depth unit goes into the depth sensor's ``Depth_Units`` option. Such a
recording carries no turntable angles: fusion then registers its views by ICP.
"""

from __future__ import annotations

import gc
import itertools
import logging
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from capture.errors import CaptureError
from capture.frames import DepthFrame, Intrinsics
from capture.synth.writers import depth_counts

log = logging.getLogger(__name__)

FRAME_GAP_S = 0.01
"""Least wall time between two frames sent to the recorder. librealsense stamps ROS2 messages
with their arrival time; readers pair colour with depth by it, so the colour of one frame must
arrive much nearer its depth than the next frame does (a camera's frames are 33 ms apart)."""

_DISTORTION = {
    "none": "none",
    "plumb_bob": "brown_conrady",
    "brown_conrady": "brown_conrady",
    "inverse_brown_conrady": "inverse_brown_conrady",
    "modified_brown_conrady": "modified_brown_conrady",
    "kannala_brandt4": "kannala_brandt4",
    "ftheta": "ftheta",
}
"""Our distortion model names -> ``rs.distortion`` members."""


def _pyrealsense2():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise CaptureError(
            "writing through librealsense needs pyrealsense2: pip install pyrealsense2"
        ) from None
    return rs


def _rs_intrinsics(rs, k: Intrinsics):
    model = _DISTORTION.get(k.distortion_model.lower())
    if model is None:
        raise CaptureError(f"librealsense has no distortion model {k.distortion_model!r}")
    coeffs = [float(c) for c in k.distortion][:5]
    out = rs.intrinsics()
    out.width, out.height = k.width, k.height
    out.fx, out.fy, out.ppx, out.ppy = k.fx, k.fy, k.cx, k.cy
    out.model = getattr(rs.distortion, model)
    out.coeffs = coeffs + [0.0] * (5 - len(coeffs))
    return out


def _fps(first: DepthFrame, second: DepthFrame | None) -> int:
    if second is None or second.timestamp <= first.timestamp:
        return 30
    return max(1, round(1.0 / (second.timestamp - first.timestamp)))


class _Stream:
    """One software sensor streaming one video profile; :meth:`send` waits for each frame to
    pass the recorder (librealsense records in the sensor's frame callback)."""

    def __init__(self, rs, device, name, stream, fmt, bpp, k: Intrinsics, fps, uid) -> None:
        self.rs, self.bpp, self.width = rs, bpp, k.width
        self.sensor = device.add_sensor(name)
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = stream, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = k.width, k.height, fps, bpp, fmt
        vs.intrinsics = _rs_intrinsics(rs, k)
        self.profile = self.sensor.add_video_stream(vs).as_video_stream_profile()
        self._arrived = threading.Semaphore(0)

    def start(self) -> None:
        self.sensor.open(self.profile)
        self.sensor.start(lambda _frame: self._arrived.release())

    def send(self, pixels: np.ndarray, frame: DepthFrame, unit: float | None, timeout_s: float):
        rs = self.rs
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(pixels)
        f.bpp, f.stride = self.bpp, self.bpp * self.width
        f.timestamp = frame.timestamp * 1000.0  # librealsense timestamps are milliseconds
        f.domain = rs.timestamp_domain.global_time
        f.frame_number = frame.index
        f.profile = self.profile
        if unit is not None:
            f.depth_units = unit
        self.sensor.on_video_frame(f)
        if not self._arrived.acquire(timeout=timeout_s):
            raise CaptureError(
                f"librealsense did not take frame {frame.index} within {timeout_s} s"
            )

    def stop(self) -> None:
        self.sensor.stop()
        self.sensor.close()


def write_with_librealsense(
    frames: Iterable[DepthFrame],
    path: str | Path,
    depth_unit: float = 0.0001,
    *,
    compress: bool = True,
    color: bool = True,
    timeout_s: float = 10.0,
) -> Path:
    """Record ``frames`` to ``path`` with librealsense's recorder; returns the path.

    ``depth_unit``: metres per depth count (the ``Depth_Units`` option; 0.0001 is a D405's, 0.001
    a D435's). ``compress``: librealsense's recorder compression (ROS2: compressedDepth/PNG
    topics). ``color``: also record the frames' colour images when they have them. The frames'
    intrinsics (and distortion) are the first frame's. Raises :class:`CaptureError` without
    pyrealsense2, without frames, or when librealsense refuses the file name (2.58 and later
    write ``.db3`` only).
    """
    rs = _pyrealsense2()
    if not depth_unit > 0:
        raise CaptureError(f"depth_unit must be > 0, got {depth_unit}")
    path = Path(path)
    it = iter(frames)
    head = list(itertools.islice(it, 2))
    if not head:
        raise CaptureError("no frames to write")
    first = head[0]
    k, fps = first.intrinsics, _fps(first, head[1] if len(head) > 1 else None)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)  # the ROS2 writer would otherwise add to an old database
    device = rs.software_device()
    depth = _Stream(rs, device, "Depth", rs.stream.depth, rs.format.z16, 2, k, fps, 0)
    depth.sensor.add_read_only_option(rs.option.depth_units, float(depth_unit))
    streams = [depth]
    colour = None
    if color and first.color is not None:
        colour = _Stream(rs, device, "Color", rs.stream.color, rs.format.rgb8, 3, k, fps, 1)
        streams.append(colour)
    try:
        recorder = rs.recorder(str(path), device, compress)
    except RuntimeError as err:
        raise CaptureError(f"librealsense cannot record to {path}: {err}") from None
    started: list[_Stream] = []
    try:
        for s in streams:
            s.start()
            started.append(s)
        t_start = time.monotonic()
        for n, frame in enumerate(itertools.chain(head, it)):
            time.sleep(max(0.0, t_start + n * FRAME_GAP_S - time.monotonic()))
            if (frame.depth.shape[1], frame.depth.shape[0]) != (k.width, k.height):
                raise CaptureError(
                    f"frame {frame.index} is {frame.depth.shape[1]}x{frame.depth.shape[0]}, "
                    f"the recording {k.width}x{k.height}"
                )
            depth.send(depth_counts(frame, depth_unit), frame, depth_unit, timeout_s)
            if colour is not None and frame.color is not None:
                colour.send(frame.color, frame, None, timeout_s)
    finally:
        for s in started:
            s.stop()
        # librealsense finishes the file when the recorder is destroyed (it flushes its queue).
        del recorder, started, streams, depth, colour
        gc.collect()
    if not path.is_file() or path.stat().st_size == 0:
        raise CaptureError(f"librealsense wrote nothing to {path}")
    log.info("librealsense recorded %s", path)
    return path
