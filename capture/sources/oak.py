"""Luxonis OAK cameras through depthai v3: live (``oak://[DEVICE_ID]``) and message recordings.

* :class:`OakSource` streams a connected camera: StereoDepth aligned to the colour camera
  (CAM_A), depth as uint16 millimetres, intrinsics from the device calibration for the output
  size, colour registered to the depth.
* :class:`DepthaiRecordingSource` replays a depthai message recording (``.mcap`` written by
  ``dai.node.RecordMessage`` from a StereoDepth depth stream) through ``dai.node.ReplayMessage``
  in a host-only pipeline: no device needed. Intrinsics come from each frame's
  ``ImgTransformation``, which depthai records with the frame.
* :func:`write_depthai_recording` writes such a recording from any frames (host only), e.g.
  to make test recordings or to keep a live session in depthai's own format.

Both sources turn each ``dai.ImgFrame`` into a :class:`DepthFrame` with the one function
:func:`depth_frame_from_img`. ``import depthai`` happens only when a source opens.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from capture.errors import CaptureError, DeviceError, RecordingError
from capture.frames import DepthFrame, Intrinsics
from capture.sources.base import FrameSource, SourceOptions, register_source
from capture.sources.mcap_info import is_depthai_mcap, read_mcap_info

log = logging.getLogger(__name__)

DEPTH_UNIT = 0.001
"""StereoDepth's ``depth`` output counts millimetres."""
INSTALL_HINT = "install it with: pip install 'depthai>=3'"
USB_HINT = (
    "check the USB cable and udev rules: "
    'SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0666" in '
    "/etc/udev/rules.d/80-movidius.rules, then replug (see docs/live-scanning.md)"
)


def import_depthai(quiet: bool = False) -> Any:
    """The ``depthai`` module, or :class:`DeviceError` with an install hint.

    ``quiet``: hide depthai's import-time USB warning (host-only replay needs no USB).
    """
    try:
        if quiet and "DEPTHAI_LEVEL" not in os.environ:
            # depthai reads its log level once, at import; restore the environment afterwards.
            os.environ["DEPTHAI_LEVEL"] = "error"
            try:
                import depthai
            finally:
                os.environ.pop("DEPTHAI_LEVEL", None)
        else:
            import depthai
    except ImportError as exc:
        raise DeviceError(f"depthai is not installed; {INSTALL_HINT}") from exc
    return depthai


@dataclass(frozen=True)
class OakSettings:
    """Live OAK pipeline settings (from ``SourceOptions.extra``, keys as the field names)."""

    width: int = 640
    """Depth/colour output width (pixels); depth is aligned and resized to it."""
    height: int = 480
    """Depth/colour output height (pixels)."""
    fps: float = 15.0
    """Camera frame rate."""
    preset: str = "DEFAULT"
    """StereoDepth preset: DEFAULT, FACE, HIGH_DETAIL, ROBOTICS, ..."""
    mono_width: int = 640
    """Stereo pair resolution fed to StereoDepth (width)."""
    mono_height: int = 400
    """Stereo pair resolution fed to StereoDepth (height)."""
    color: bool = True
    """Also return the colour image registered to the depth."""
    timeout_s: float = 5.0
    """Give up (DeviceError) when no frame arrives for this long."""
    warmup_frames: int = 10
    """Frames dropped after start while auto-exposure settles."""


def _check_settings(extra: dict[str, object]) -> OakSettings:
    names = set(OakSettings.__dataclass_fields__)
    known = {k: v for k, v in extra.items() if k in names}
    try:
        s = OakSettings(**known)  # type: ignore[arg-type]
    except TypeError as exc:
        raise DeviceError(f"bad OAK settings {known}: {exc}") from exc
    if min(s.width, s.height, s.mono_width, s.mono_height) <= 0 or s.fps <= 0:
        raise DeviceError(f"OAK sizes and fps must be positive, got {s}")
    if s.timeout_s <= 0 or s.warmup_frames < 0:
        raise DeviceError("OAK timeout_s must be > 0 and warmup_frames >= 0")
    return s


def intrinsics_from_matrix(
    k: Any, width: int, height: int, model: str = "none", coeffs: Iterable[float] = ()
) -> Intrinsics:
    """:class:`Intrinsics` from a 3x3 camera matrix (nested lists or array)."""
    m = np.asarray(k, dtype=np.float64)
    coeffs = tuple(float(c) for c in coeffs)
    if not any(coeffs):
        model, coeffs = "none", ()
    fx, fy, cx, cy = (float(v) for v in (m[0, 0], m[1, 1], m[0, 2], m[1, 2]))
    return Intrinsics(int(width), int(height), fx, fy, cx, cy, model, coeffs)


def _frame_intrinsics(msg: Any) -> Intrinsics | None:
    """Intrinsics recorded in a frame's ImgTransformation, None when it carries none."""
    tr = msg.getTransformation()
    w, h = msg.getWidth(), msg.getHeight()
    if tuple(tr.getSize()) != (w, h):
        return None
    k = np.asarray(tr.getIntrinsicMatrix(), dtype=np.float64)
    if not np.all(np.isfinite(k)) or k[0, 0] <= 1.0 or k[1, 1] <= 1.0:
        return None  # a default (identity) transformation: nothing was recorded
    model = str(tr.getDistortionModel().name).lower()
    return intrinsics_from_matrix(k, w, h, model, tr.getDistortionCoefficients())


def depth_frame_from_img(
    msg: Any,
    index: int,
    intrinsics: Intrinsics | None = None,
    color: np.ndarray | None = None,
    t0: float = 0.0,
) -> DepthFrame:
    """A :class:`DepthFrame` from a depthai depth ``ImgFrame`` (RAW16 millimetres).

    ``intrinsics``: the camera model (None: from the frame's ImgTransformation).
    ``t0``: subtracted from the frame's timestamp (s). Raises RecordingError for non-depth
    frames or frames without intrinsics.
    """
    if not hasattr(msg, "getFrame") or not hasattr(msg, "getTransformation"):
        raise RecordingError(f"expected depthai ImgFrame depth messages, got {type(msg).__name__}")
    raw = np.asarray(msg.getFrame())
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise RecordingError(
            f"depthai frame {index} is not 16-bit depth (dtype {raw.dtype}, shape {raw.shape})"
        )
    h, w = raw.shape
    k = intrinsics or _frame_intrinsics(msg)
    if k is None:
        raise RecordingError(f"depthai frame {index} carries no camera intrinsics")
    if (k.width, k.height) != (w, h):
        k = k.scaled(w, h)
    ts = msg.getTimestamp().total_seconds() - t0
    meta = {
        "depth_unit": DEPTH_UNIT,
        "depth_raw": raw,
        "sequence": int(msg.getSequenceNum()),
        "source": "depthai",
    }
    depth = raw.astype(np.float32) * np.float32(DEPTH_UNIT)
    return DepthFrame(depth=depth, intrinsics=k, timestamp=ts, index=index, color=color, meta=meta)


def img_from_depth_frame(dai: Any, frame: DepthFrame) -> Any:
    """The depthai ``ImgFrame`` (RAW16 mm, intrinsics in its ImgTransformation) of ``frame``."""
    raw = frame.meta.get("depth_raw")
    if not (isinstance(raw, np.ndarray) and frame.meta.get("depth_unit") == DEPTH_UNIT):
        d = np.nan_to_num(frame.depth, nan=0.0, posinf=0.0, neginf=0.0)
        raw = np.clip(np.rint(d / DEPTH_UNIT), 0, 65535)
    raw = np.ascontiguousarray(raw, dtype=np.uint16)
    h, w = raw.shape
    k = frame.intrinsics
    msg = dai.ImgFrame()
    msg.setFrame(raw)
    msg.setType(dai.ImgFrame.Type.RAW16)
    msg.setWidth(w)
    msg.setHeight(h)
    msg.setSequenceNum(int(frame.index))
    msg.setTimestamp(datetime.timedelta(seconds=float(frame.timestamp)))
    msg.setTimestampDevice(datetime.timedelta(seconds=float(frame.timestamp)))
    coeffs = list(k.distortion) or [0.0] * 5
    msg.setTransformation(
        dai.ImgTransformation(w, h, k.matrix.tolist(), dai.CameraModel.Perspective, coeffs)
    )
    return msg


def write_depthai_recording(frames: Iterable[DepthFrame], path: str | Path) -> int:
    """Write ``frames`` as a depthai message recording (``RecordMessage`` ``.mcap``), host only.

    Depth only (colour, poses and turntable angles are not part of depthai's depth message).
    Returns the number of frames written; raises CaptureError when depthai kept fewer.
    """
    dai = import_depthai(quiet=True)
    path = Path(path)
    if path.suffix.lower() != ".mcap":
        raise CaptureError(f"a depthai recording must end in .mcap, got {path.name}")
    path.parent.mkdir(parents=True, exist_ok=True)
    pipeline = dai.Pipeline(False)
    rec = pipeline.create(dai.node.RecordMessage)
    rec.setRecordFile(path)
    # Send straight into the node's (blocking) input so that we can see when it is drained:
    # stopping the pipeline drops whatever the recorder has not taken yet.
    sink = rec.input
    pipeline.start()
    n = 0
    try:
        for frame in frames:
            sink.send(img_from_depth_frame(dai, frame))
            n += 1
        deadline = time.monotonic() + 30.0
        while sink.getSize() > 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)  # the last message taken is being written
    finally:
        pipeline.stop()
        pipeline.wait()
    info = read_mcap_info(path)
    kept = info.message_count if info is not None else None
    if kept != n:
        raise CaptureError(f"depthai recorder kept {kept} of {n} frames in {path}")
    return n


@register_source
class DepthaiRecordingSource(FrameSource):
    """A depthai message recording (``.mcap`` from RecordMessage), replayed without a device."""

    suffixes: ClassVar[tuple[str, ...]] = (".mcap",)
    name: ClassVar[str] = "depthai-recording"

    @classmethod
    def accepts(cls, location: str | Path) -> bool:
        text = str(location)
        if "://" in text or Path(text).suffix.lower() != ".mcap":
            return False
        # ROS2 bags are .mcap too (profile "ros2"): claim only what depthai wrote.
        return is_depthai_mcap(text)

    def __init__(self, location: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(location, options)
        self._count: int | None = None
        self._opened = False
        self._it: Iterator[DepthFrame] | None = None

    def open(self) -> None:
        path = Path(self.location)
        if not path.is_file():
            raise RecordingError(f"recording not found: {path}")
        info = read_mcap_info(path)
        if info is None:
            raise RecordingError(f"not an MCAP file: {path}")
        if not is_depthai_mcap(path):
            raise RecordingError(f"{path.name} is an MCAP file but not a depthai recording")
        bad = [s for s in info.schemas if s != "dai.proto.img_frame.ImgFrame"]
        if bad:
            raise RecordingError(f"depthai recording {path.name} holds {bad[0]}, not depth frames")
        if info.message_count is None:
            raise RecordingError(
                f"depthai recording {path.name} is incomplete (no MCAP summary: it was not "
                "closed properly) and depthai cannot replay it"
            )
        self._count = info.message_count
        self._opened = True

    def __len__(self) -> int:
        n = self._count or 0
        cap = self.options.max_frames
        return min(n, cap) if cap is not None else n

    def describe(self) -> dict[str, object]:
        return {**super().describe(), "format": "depthai RecordMessage mcap", "frames": len(self)}

    def frames(self) -> Iterator[DepthFrame]:
        if not self._opened:
            self.open()
        dai = import_depthai(quiet=True)
        count = self._count or 0
        cap = self.options.max_frames
        limit = count if cap is None else min(count, cap)
        pipeline = dai.Pipeline(False)
        replay = pipeline.create(dai.node.ReplayMessage)
        replay.setReplayFile(Path(self.location))
        # A non-looping replay closes its queue when the file ends, dropping what the host has
        # not read yet; looping and stopping after the known count keeps every frame. A high
        # fps lets the blocking queue, not the recorded timing, pace the replay.
        replay.setLoop(True)
        replay.setFps(1000.0)
        queue = replay.out.createOutputQueue(maxSize=2, blocking=True)
        t0: float | None = None
        pipeline.start()
        try:
            for n in range(limit):
                try:
                    msg = queue.get(datetime.timedelta(seconds=10))
                except dai.MessageQueue.QueueException:
                    msg = None  # the replay node failed and closed its queue
                if msg is None:
                    raise RecordingError(
                        f"depthai replay of {Path(self.location).name} stopped at frame {n} "
                        f"of {count}"
                    )
                if t0 is None:
                    t0 = msg.getTimestamp().total_seconds()
                yield depth_frame_from_img(msg, n, t0=t0)
        finally:
            pipeline.stop()
            pipeline.wait()

    def grab(self) -> DepthFrame:
        """The next frame, as a live camera would give it (for ``--live`` from a recording)."""
        if self._it is None:
            self._it = self.frames()
        try:
            return next(self._it)
        except StopIteration:
            raise DeviceError(f"depthai recording {self.location} has no more frames") from None

    def close(self) -> None:
        if self._it is not None:
            with contextlib.suppress(Exception):
                self._it.close()  # type: ignore[attr-defined]
            self._it = None


def _device_id(location: str | Path) -> str | None:
    text = str(location)
    rest = text.split("://", 1)[1] if "://" in text else ""
    return rest.strip("/") or None


@register_source
class OakSource(FrameSource):
    """A connected OAK camera: ``oak://`` (the first one found) or ``oak://DEVICE_ID``.

    Iterating streams frames until ``max_frames``; :meth:`grab` returns one fresh frame (the
    turntable loop calls it after each rotation has settled).
    """

    schemes: ClassVar[tuple[str, ...]] = ("oak",)
    name: ClassVar[str] = "oak"

    def __init__(self, location: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(location, options)
        self.settings = _check_settings(dict(self.options.extra))
        self.device_id = _device_id(location)
        self._dai: Any = None
        self._pipeline: Any = None
        self._queue: Any = None
        self._intrinsics: Intrinsics | None = None
        self._info: dict[str, object] = {}
        self._n = 0
        self._t0: float | None = None

    def open(self) -> None:
        dai = import_depthai()
        self._dai = dai
        try:
            found = dai.Device.getAllAvailableDevices()
        except RuntimeError as exc:
            raise DeviceError(f"cannot list OAK devices ({exc}); {USB_HINT}") from exc
        if not found:
            raise DeviceError(f"no OAK device connected; {USB_HINT}")
        ids = [d.getDeviceId() for d in found]
        if (
            self.device_id is not None
            and self.device_id not in ids
            and not any(self.device_id == d.name for d in found)
        ):
            raise DeviceError(
                f"OAK device {self.device_id} not found (connected: {', '.join(ids)}); {USB_HINT}"
            )
        try:
            device = dai.Device(dai.DeviceInfo(self.device_id)) if self.device_id else dai.Device()
            self._start(dai, device)
        except RuntimeError as exc:
            self.close()
            raise DeviceError(f"cannot start the OAK camera: {exc}; {USB_HINT}") from exc

    def _start(self, dai: Any, device: Any) -> None:
        s = self.settings
        socket = dai.CameraBoardSocket
        pipeline = dai.Pipeline(device)
        self._pipeline = pipeline
        left = pipeline.create(dai.node.Camera).build(socket.CAM_B)
        right = pipeline.create(dai.node.Camera).build(socket.CAM_C)
        preset = getattr(dai.node.StereoDepth.PresetMode, s.preset.upper(), None)
        if preset is None:
            raise DeviceError(f"unknown StereoDepth preset {s.preset!r}")
        stereo = pipeline.create(dai.node.StereoDepth).build(
            left.requestOutput((s.mono_width, s.mono_height), fps=s.fps),
            right.requestOutput((s.mono_width, s.mono_height), fps=s.fps),
            presetMode=preset,
        )
        stereo.setLeftRightCheck(True)
        stereo.setSubpixel(True)
        stereo.setDepthAlign(socket.CAM_A)
        stereo.setOutputSize(s.width, s.height)
        sync = pipeline.create(dai.node.Sync)
        stereo.depth.link(sync.inputs["depth"])
        if s.color:
            cam = pipeline.create(dai.node.Camera).build(socket.CAM_A)
            rgb = cam.requestOutput((s.width, s.height), dai.ImgFrame.Type.RGB888i, fps=s.fps)
            rgb.link(sync.inputs["color"])
        self._queue = sync.out.createOutputQueue(maxSize=4, blocking=False)
        calib = device.readCalibration()
        k = calib.getCameraIntrinsics(socket.CAM_A, s.width, s.height)
        # StereoDepth aligns and rectifies depth onto CAM_A's undistorted image, so no
        # distortion applies to the aligned depth.
        self._intrinsics = intrinsics_from_matrix(k, s.width, s.height)
        self._info = {"device_id": device.getDeviceId(), "device_name": str(device.getDeviceName())}
        pipeline.start()
        for _ in range(s.warmup_frames):
            self._next_group()
        log.info("OAK %s streaming %dx%d", self._info["device_id"], s.width, s.height)

    def _next_group(self) -> Any:
        if self._queue is None:
            raise DeviceError("the OAK camera is not open")
        try:
            group = self._queue.get(datetime.timedelta(seconds=self.settings.timeout_s))
        except (RuntimeError, self._dai.MessageQueue.QueueException) as exc:
            raise DeviceError(f"the OAK camera stopped: {exc}; {USB_HINT}") from exc
        if group is None:
            raise DeviceError(
                f"no frame from the OAK camera within {self.settings.timeout_s} s; {USB_HINT}"
            )
        return group

    def _convert(self, group: Any) -> DepthFrame:
        depth = group["depth"]
        color = None
        if self.settings.color:
            color = np.asarray(group["color"].getCvFrame())[..., ::-1].copy()  # BGR -> RGB
        if self._t0 is None:
            self._t0 = depth.getTimestamp().total_seconds()
        frame = depth_frame_from_img(depth, self._n, self._intrinsics, color, t0=self._t0)
        self._n += 1
        return frame

    def grab(self) -> DepthFrame:
        """One fresh frame: drops frames queued while the turntable moved, then waits."""
        if self._queue is None:
            raise DeviceError("the OAK camera is not open")
        while self._queue.has():
            self._queue.tryGet()
        return self._convert(self._next_group())

    def frames(self) -> Iterator[DepthFrame]:
        cap = self.options.max_frames
        while cap is None or self._n < cap:
            yield self._convert(self._next_group())

    def describe(self) -> dict[str, object]:
        s = self.settings
        size = [s.width, s.height]
        return {**super().describe(), "format": "OAK live", "size": size, **self._info}

    def close(self) -> None:
        if self._pipeline is not None:
            with contextlib.suppress(Exception):
                self._pipeline.stop()
                self._pipeline.wait()
        self._pipeline = self._queue = None
