"""Write depth frames as bags: librealsense's ROS1/ROS2 layouts or a generic ROS layout.

Layouts (``WriteOptions.layout``):

* ``"realsense"``: what librealsense's recorder writes, so that librealsense (pyrealsense2,
  Open3D's ``RSBagReader``) plays the ROS1 file: ``/file_version``, device and sensor info,
  ``/device_0/sensor_0/Depth_0/{info, info/camera_info, tf/0, image/data, image/metadata}``,
  the depth scale on ``/device_0/sensor_0/option/Depth_Units/value`` and colour on
  ``/device_0/sensor_1/Color_0/...``. Images use the librealsense >= 2.49 wire form
  (``header.frame_id = "1"`` and a trailing float32 ``depth_units``) unless ``legacy_images``.
  In ROS2 the info topics are ``key=value;...`` std_msgs/String messages, as librealsense's
  ROS2 recorder writes them, and camera info sits on ``.../Depth_0/camera_info``.
* ``"generic"``: ``/camera/depth/image_rect_raw`` (16UC1 mm or 32FC1 m, or
  ``.../compressedDepth``) with ``/camera/depth/camera_info``, colour on
  ``/camera/color/image_raw``; optionally a second depth topic
  ``/camera/aligned_depth_to_color/image_raw``.

Both carry the turntable angle as std_msgs/Float64 on ``/turntable/angle_deg`` (see
:data:`capture.sources.baglayout.TURNTABLE_TOPIC`). Frames are written as they come: a
recording is never held in memory.
"""

from __future__ import annotations

import contextlib
import itertools
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from capture.errors import CaptureError
from capture.frames import DepthFrame, Intrinsics
from capture.sources import rosmsg
from capture.sources.baglayout import TURNTABLE_TOPIC

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.rosbag2 import Writer as Ros2Writer

Progress = Callable[[str, int, int], None]

DEVICE_INFO = {
    "Name": "Intel RealSense D435 (img-capture synthetic)",
    "Serial Number": "000000000001",
    "Firmware Version": "5.13.0.50",
    "Product Id": "0B07",
    "Product Line": "D400",
}
DEPTH_SENSOR, COLOR_SENSOR = "/device_0/sensor_0", "/device_0/sensor_1"
DEPTH_STREAM, COLOR_STREAM = f"{DEPTH_SENSOR}/Depth_0", f"{COLOR_SENSOR}/Color_0"
GENERIC_DEPTH, GENERIC_ALIGNED = "/camera/depth/image_rect_raw", "/camera/aligned_depth_to_color"
GENERIC_COLOR = "/camera/color/image_raw"
FILE_VERSION = 4
_NO_HASH = "RIHS01_" + "0" * 64
STATIC_NS = 1
"""Bag time of the static info messages: librealsense's ``TIME_MIN`` (ROS time 0 is invalid)."""


@dataclass(frozen=True)
class WriteOptions:
    """How to store frames."""

    layout: str = "realsense"
    """"realsense" (librealsense's recorder) or "generic" (a plain ROS camera driver)."""
    depth_unit: float | None = None
    """Metres per depth count (None: each frame's ``meta["depth_unit"]``, else 1 mm)."""
    depth_encoding: str = "16UC1"
    """Generic layout only: "16UC1" (millimetres) or "32FC1" (metres)."""
    compressed_depth: bool = False
    """Store depth as compressedDepth PNG CompressedImage ("16UC1; compressedDepth png")."""
    legacy_images: bool = False
    """RealSense ROS1 layout: images as librealsense < 2.49 wrote them (no depth_units tail)."""
    compression: str = "lz4"
    """ROS1 chunk compression: "none", "lz4" (roslz4-compatible) or "bz2" (librealsense 2.59
    crashes on bz2 bags: avoid it for files meant for pyrealsense2/Open3D)."""
    color: bool = True
    """Write the frames' colour images when they have them."""
    aligned_copy: bool = False
    """Generic layout only: also write the depth on an aligned_depth_to_color topic."""
    fps: float | None = None
    """Nominal frame rate for the stream info (None: from the first two timestamps)."""


def _check_options(opts: WriteOptions) -> None:
    if opts.layout not in ("realsense", "generic"):
        raise CaptureError(f"layout must be 'realsense' or 'generic', got {opts.layout!r}")
    if opts.depth_encoding not in ("16UC1", "32FC1"):
        raise CaptureError(f"depth_encoding must be 16UC1 or 32FC1, got {opts.depth_encoding!r}")
    if opts.compression not in ("none", "lz4", "bz2"):
        raise CaptureError(f"compression must be none, lz4 or bz2, got {opts.compression!r}")
    if opts.layout == "realsense" and opts.depth_encoding != "16UC1":
        raise CaptureError("the realsense layout stores 16-bit depth only (depth_encoding 16UC1)")
    if opts.compressed_depth and opts.depth_encoding != "16UC1":
        raise CaptureError("compressed_depth needs depth_encoding 16UC1")


class BagSink:
    """A bag being written (ROS1 ``.bag``; ROS2 ``.db3``, ``.mcap`` or a folder).

    Writes to a temporary name and moves the result into place on :meth:`close`, so a failed
    write leaves nothing behind. Also usable on its own to craft test recordings.
    """

    def __init__(self, path: str | Path, compression: str = "lz4") -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        self.ros2 = suffix != ".bag"
        self.store = rosmsg.typestore(self.ros2)
        # Written inside a hidden folder beside the target, under the target's own name (ROS2
        # names its storage file after the bag folder), then moved into place by close().
        self._tmpdir = self.path.parent / f".{self.path.name}.partial"
        if self._tmpdir.exists():
            shutil.rmtree(self._tmpdir)
        self._tmpdir.mkdir(parents=True)
        self._tmp = self._tmpdir / self.path.name
        self._writer: Ros1Writer | Ros2Writer
        if self.ros2:
            from rosbags.rosbag2 import Writer as Writer2
            from rosbags.rosbag2.enums import StoragePlugin

            plugin = StoragePlugin.MCAP if suffix == ".mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(self._tmp, version=9, storage_plugin=plugin)
        else:
            from rosbags.rosbag1 import Writer as Writer1

            self._writer = writer1 = Writer1(self._tmp)
            if compression != "none":
                writer1.set_compression(Writer1.CompressionFormat[compression.upper()])
            if compression == "lz4":
                writer1.compressor = _roslz4
        self._writer.open()
        self._conns: dict[str, Connection] = {}

    def msg(self, msgtype: str, **fields):
        """A message object of the sink's typestore."""
        return self.store.types[msgtype](**fields)

    def serialize(self, message, msgtype: str) -> bytes:
        ser = self.store.serialize_cdr if self.ros2 else self.store.serialize_ros1
        return bytes(ser(message, msgtype))

    def write_raw(self, topic: str, msgtype: str, t_ns: int, data: bytes) -> None:
        """Write already serialised ``data`` on ``topic`` at bag time ``t_ns``."""
        conn = self._conns.get(topic)
        if conn is None:
            if msgtype in self.store.types:
                conn = self._writer.add_connection(topic, msgtype, typestore=self.store)
            elif self.ros2:  # an untyped payload, as librealsense's ROS2 recorder writes
                from rosbags.rosbag2 import Writer as Writer2

                assert isinstance(self._writer, Writer2)  # as __init__ made it for self.ros2
                conn = self._writer.add_connection(topic, msgtype, msgdef="", rihs01=_NO_HASH)
            else:
                from rosbags.rosbag1 import Writer as Writer1

                assert isinstance(self._writer, Writer1)  # as __init__ made it for not self.ros2
                conn = self._writer.add_connection(topic, msgtype, msgdef="", md5sum="*")
            self._conns[topic] = conn
        self._writer.write(conn, int(t_ns), data)

    def write(self, topic: str, msgtype: str, t_ns: int, **fields) -> None:
        """Serialise and write one message built from ``fields``."""
        self.write_raw(topic, msgtype, t_ns, self.serialize(self.msg(msgtype, **fields), msgtype))

    def close(self) -> Path:
        """Finish the bag and move it to :attr:`path`; returns the path."""
        self._writer.close()
        if self.path.exists():
            shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
        if self.ros2 and self.path.suffix.lower() in (".db3", ".mcap"):
            # A single storage file, readable without metadata.yaml.
            (inner,) = [p for p in self._tmp.iterdir() if p.suffix == self.path.suffix.lower()]
            inner.rename(self.path)
        else:
            self._tmp.rename(self.path)
        shutil.rmtree(self._tmpdir)
        return self.path

    def abort(self) -> None:
        """Drop the partial bag."""
        with contextlib.suppress(Exception):  # a broken writer: its output goes anyway
            self._writer.abort()
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    # -- helpers for common messages -------------------------------------------------------
    def stamp(self, t_ns: int):
        return self.msg("builtin_interfaces/msg/Time", sec=t_ns // 10**9, nanosec=t_ns % 10**9)

    def header(self, t_ns: int, frame_id: str, seq: int = 0):
        if self.ros2:
            return self.msg("std_msgs/msg/Header", stamp=self.stamp(t_ns), frame_id=frame_id)
        return self.msg("std_msgs/msg/Header", seq=seq, stamp=self.stamp(t_ns), frame_id=frame_id)

    def write_camera_info(self, topic: str, t_ns: int, k: Intrinsics, model: str) -> None:
        kmat = np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], dtype=np.float64)
        pmat = np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0], dtype=np.float64)
        dist = np.zeros(5) if not k.distortion else np.asarray(k.distortion, dtype=np.float64)
        arrays = {"d": dist, "k": kmat, "r": np.eye(3).ravel(), "p": pmat}
        if not self.ros2:
            arrays = {key.upper(): val for key, val in arrays.items()}
        roi = self.msg(
            "sensor_msgs/msg/RegionOfInterest",
            x_offset=0,
            y_offset=0,
            height=0,
            width=0,
            do_rectify=False,
        )
        self.write(
            topic,
            rosmsg.CAMERA_INFO,
            t_ns,
            header=self.header(t_ns, "camera"),
            height=k.height,
            width=k.width,
            distortion_model=model,
            binning_x=0,
            binning_y=0,
            roi=roi,
            **arrays,
        )

    def write_text(self, topic: str, t_ns: int, text: str) -> None:
        self.write(topic, rosmsg.STRING, t_ns, data=text)


def _roslz4(data: bytes) -> bytes:
    """LZ4 frames as ROS's roslz4 (and so librealsense) decodes them.

    rosbags' default LZ4 frames store the content size and link blocks, which roslz4 rejects
    ("ROSLZ4_DATA_ERROR"); roslz4 wants independent blocks and a content checksum.
    """
    import lz4.frame

    return lz4.frame.compress(data, store_size=False, block_linked=False, content_checksum=True)


def depth_counts(frame: DepthFrame, unit: float) -> np.ndarray:
    """(H, W) uint16 depth counts of ``frame`` (reuses the renderer's raw counts when exact)."""
    raw = frame.meta.get("depth_raw")
    if isinstance(raw, np.ndarray) and frame.meta.get("depth_unit") == unit:
        return raw.astype(np.uint16, copy=False)
    d = np.nan_to_num(frame.depth, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(d / unit), 0, 65535).astype(np.uint16)


def _fps(first: DepthFrame, second: DepthFrame | None, opts: WriteOptions) -> int:
    if opts.fps:
        return max(1, round(opts.fps))
    if second is None or second.timestamp <= first.timestamp:
        return 30
    return max(1, round(1.0 / (second.timestamp - first.timestamp)))


def write_recording(
    path: str | Path,
    frames: Iterable[DepthFrame],
    options: WriteOptions | None = None,
    progress: Progress | None = None,
    total: int = 0,
) -> Path:
    """Write ``frames`` to ``path`` (``.bag``: ROS1; ``.db3``/``.mcap``/folder: ROS2).

    Returns the path written. Raises :class:`CaptureError` on bad options or no frames.
    """
    opts = options or WriteOptions()
    path = Path(path)
    _check_options(opts)
    it = iter(frames)
    head = list(itertools.islice(it, 2))
    if not head:
        raise CaptureError("no frames to write")
    # meta holds what the source put there (a number); float() below checks it
    unit: Any = opts.depth_unit or head[0].meta.get("depth_unit") or 0.001
    fps = _fps(head[0], head[1] if len(head) > 1 else None, opts)
    period_ns = round(1e9 / fps)
    sink = BagSink(path, opts.compression)
    try:
        writer = _RealSenseLayout if opts.layout == "realsense" else _GenericLayout
        layout = writer(sink, opts, float(unit), fps, head[0])
        for n, frame in enumerate(itertools.chain(head, it)):
            # Frames start one period after the static info, as librealsense expects.
            t_ns = period_ns + round(frame.timestamp * 1e9)
            layout.frame(frame, n, t_ns)
            if frame.turntable_deg is not None:
                sink.write(TURNTABLE_TOPIC, "std_msgs/msg/Float64", t_ns, data=frame.turntable_deg)
            if progress is not None:
                progress("write", n + 1, total)
    except BaseException:
        sink.abort()
        raise
    return sink.close()


class _RealSenseLayout:
    """librealsense's topic tree (ROS1: typed messages; ROS2: key=value strings)."""

    def __init__(self, sink: BagSink, opts: WriteOptions, unit: float, fps: int, first) -> None:
        self.sink, self.opts, self.unit = sink, opts, unit
        self.color = opts.color and first.color is not None
        k = first.intrinsics
        streams = [(DEPTH_SENSOR, DEPTH_STREAM, "Stereo Module", "mono16", "Z16")]
        if self.color:
            streams.append((COLOR_SENSOR, COLOR_STREAM, "RGB Camera", "rgb8", "RGB8"))
        if sink.ros2:
            sink.write_text("/file_version", STATIC_NS, str(FILE_VERSION))
            for key, value in DEVICE_INFO.items():
                sink.write_text("/device_0/info", STATIC_NS, f"{key}={value}")
        else:
            sink.write("/file_version", "std_msgs/msg/UInt32", STATIC_NS, data=FILE_VERSION)
            for key, value in DEVICE_INFO.items():
                sink.write(
                    "/device_0/info",
                    "diagnostic_msgs/msg/KeyValue",
                    STATIC_NS,
                    key=key,
                    value=value,
                )
        for sensor, stream, name, ros_enc, rs_enc in streams:
            self._stream_info(sensor, stream, name, ros_enc, rs_enc, fps, k)
        self._option(DEPTH_SENSOR, "Depth_Units", unit, "Number of meters in one depth unit")

    def _stream_info(self, sensor, stream, name, ros_enc, rs_enc, fps, k: Intrinsics) -> None:
        sink = self.sink
        if sink.ros2:
            sink.write_text(f"{sensor}/info", STATIC_NS, f"Name={name}")
            sink.write_text(
                f"{stream}/info", STATIC_NS, f"is_recommended=true;encoding={rs_enc};fps={fps}"
            )
            coeffs = ",".join(["0"] * 5)
            sink.write_text(
                f"{stream}/camera_info",
                STATIC_NS,
                f"width={k.width};height={k.height};fx={k.fx!r};ppx={k.cx!r};fy={k.fy!r};"
                f"ppy={k.cy!r};model=None;coeffs={coeffs}",
            )
            sink.write_text(
                f"{stream}/tf/ref_0", STATIC_NS, "rotation=1,0,0,0,1,0,0,0,1;translation=0,0,0"
            )
            return
        sink.write(
            f"{sensor}/info", "diagnostic_msgs/msg/KeyValue", STATIC_NS, key="Name", value=name
        )
        sink.write(
            f"{stream}/info",
            "realsense_msgs/msg/StreamInfo",
            STATIC_NS,
            fps=fps,
            encoding=ros_enc,
            is_recommended=True,
        )
        sink.write_camera_info(f"{stream}/info/camera_info", STATIC_NS, k, "None")
        vec = sink.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        quat = sink.msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
        sink.write(
            f"{stream}/tf/0",
            "geometry_msgs/msg/Transform",
            STATIC_NS,
            translation=vec,
            rotation=quat,
        )

    def _option(self, sensor: str, name: str, value: float, description: str) -> None:
        sink = self.sink
        if sink.ros2:
            sink.write_text(f"{sensor}/option/{name}/value", STATIC_NS, f"{value:.6f}")
            sink.write_text(f"{sensor}/option/{name}/description", STATIC_NS, description)
        else:
            sink.write(
                f"{sensor}/option/{name}/value", "std_msgs/msg/Float32", STATIC_NS, data=value
            )
            sink.write_text(f"{sensor}/option/{name}/description", STATIC_NS, description)

    def frame(self, frame: DepthFrame, n: int, t_ns: int) -> None:
        counts = depth_counts(frame, self.unit)
        self._image(f"{DEPTH_STREAM}/image", "Depth", counts, "mono16", n, t_ns, self.unit)
        if self.color and frame.color is not None:
            self._image(f"{COLOR_STREAM}/image", "Color", frame.color, "rgb8", n, t_ns, 0.0)

    def _image(self, prefix, stream_name, pixels, encoding, n, t_ns, units) -> None:
        sink, legacy = self.sink, self.opts.legacy_images
        if sink.ros2:
            if self.opts.compressed_depth and stream_name == "Depth":
                _write_compressed_depth(sink, f"{prefix}/data", t_ns, stream_name, pixels)
            else:
                enc = "16UC1" if encoding == "mono16" else encoding
                sink.write_raw(
                    f"{prefix}/data",
                    rosmsg.IMAGE,
                    t_ns,
                    rosmsg.serialize_image(sink.store, t_ns, stream_name, pixels, enc, cdr=True),
                )
            sink.write_text(
                f"{prefix}/metadata",
                t_ns,
                f"Frame number={n + 1};timestamp_domain=System Time;"
                f"system_time={t_ns // 10**6};timestamp={t_ns / 1e6!r};",
            )
            return
        data = rosmsg.serialize_image(
            sink.store,
            t_ns,
            "0" if legacy else "1",
            pixels,
            encoding,
            cdr=False,
            seq=n + 1,
            depth_units=None if legacy else units,
        )
        sink.write_raw(f"{prefix}/data", rosmsg.IMAGE, t_ns, data)
        for key, value in (
            ("system_time", str(t_ns // 10**6)),
            ("timestamp_domain", "System Time"),
        ):
            sink.write(
                f"{prefix}/metadata", "diagnostic_msgs/msg/KeyValue", t_ns, key=key, value=value
            )


def _write_compressed_depth(sink: BagSink, topic: str, t_ns: int, frame_id: str, counts) -> None:
    data = np.frombuffer(rosmsg.encode_compressed_depth(counts), np.uint8)
    sink.write(
        topic,
        rosmsg.COMPRESSED,
        t_ns,
        header=sink.header(t_ns, frame_id),
        format="16UC1; compressedDepth png",
        data=data,
    )


class _GenericLayout:
    """A plain ROS camera driver's topics (realsense-ros style names)."""

    def __init__(self, sink: BagSink, opts: WriteOptions, unit: float, fps: int, first) -> None:
        self.sink, self.opts = sink, opts
        self.color = opts.color and first.color is not None
        self.k = first.intrinsics

    def frame(self, frame: DepthFrame, n: int, t_ns: int) -> None:
        sink, opts = self.sink, self.opts
        frame_id = "camera_depth_optical_frame"
        if opts.depth_encoding == "32FC1":
            pixels = np.nan_to_num(frame.depth, nan=0.0).astype(np.float32)
        else:
            pixels = depth_counts(frame, 0.001)  # ROS convention: 16UC1 depth is millimetres
        targets = [GENERIC_DEPTH] + ([f"{GENERIC_ALIGNED}/image_raw"] if opts.aligned_copy else [])
        for topic in targets:
            info = topic.rsplit("/", 1)[0] + "/camera_info"
            sink.write_camera_info(info, t_ns, frame.intrinsics, "plumb_bob")
            if opts.compressed_depth:
                _write_compressed_depth(sink, f"{topic}/compressedDepth", t_ns, frame_id, pixels)
            else:
                sink.write_raw(
                    topic,
                    rosmsg.IMAGE,
                    t_ns,
                    rosmsg.serialize_image(
                        sink.store, t_ns, frame_id, pixels, opts.depth_encoding, sink.ros2, seq=n
                    ),
                )
        if self.color and frame.color is not None:
            sink.write_camera_info("/camera/color/camera_info", t_ns, frame.intrinsics, "plumb_bob")
            sink.write_raw(
                GENERIC_COLOR,
                rosmsg.IMAGE,
                t_ns,
                rosmsg.serialize_image(
                    sink.store,
                    t_ns,
                    "camera_color_optical_frame",
                    frame.color,
                    "rgb8",
                    sink.ros2,
                    seq=n,
                ),
            )
