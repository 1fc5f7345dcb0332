"""Find the depth, camera-info, colour and turntable topics of a bag, whatever wrote it.

Understands librealsense's layout (``/device_0/sensor_0/Depth_0/image/data`` with
``.../info/camera_info`` in ROS1 or ``.../camera_info`` in ROS2, depth scale on
``.../option/Depth_Units/value``; librealsense >= 2.58 writes ROS2 depth as compressedDepth on
``.../image/data/compressedDepth``, colour on ``.../image/data/compressed``, the frame's own
timestamp in ``.../image/metadata``) and generic ROS layouts (any 16UC1/mono16/32FC1 Image or
compressedDepth topic, with a ``camera_info`` topic beside it).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from capture.errors import RecordingError
from capture.sources import rosmsg

TURNTABLE_TOPIC = "/turntable/angle_deg"
"""Where img-capture's own recordings (and the synthetic ones) store the turntable angle:
std_msgs/Float64 in degrees, one message per frame, stamped like the depth image."""

_RS_STREAM = re.compile(
    r"^((/device_\d+/sensor_\d+)/(Depth|Color)_(\d+))/image/data(/compressedDepth|/compressed)?$"
)
"""A librealsense stream's image topic; groups: stream, sensor, stream type, index."""
_IMAGE_TYPES = (rosmsg.IMAGE, rosmsg.COMPRESSED, rosmsg.RS_RAW_FRAME)
_INFO_TYPES = (rosmsg.CAMERA_INFO, rosmsg.RS_CAMERA_INFO, rosmsg.STRING)
_SCALAR_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32", rosmsg.STRING)


@dataclass(frozen=True)
class Topic:
    """One topic of a bag."""

    name: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class BagLayout:
    """What to read from a bag to make depth frames."""

    kind: str
    """"realsense" (librealsense's recorder) or "generic"."""
    depth: Topic
    info: Topic
    depth_encoding: str
    """Encoding of the depth images (16UC1, mono16, Z16, 32FC1) or the compressed format."""
    depth_unit_topic: Topic | None = None
    color: Topic | None = None
    angle: Topic | None = None
    metadata: Topic | None = None
    """librealsense ROS2: the depth stream's ``key=value;...`` frame metadata (its timestamp)."""


Peek = Callable[[Topic], "bytes | memoryview | None"]
"""Returns the raw bytes of a topic's first message (None when it has none)."""


def describe_topics(topics: Sequence[Topic]) -> str:
    """``"/a (sensor_msgs/msg/Image), /b (...)"`` for error messages."""
    return ", ".join(f"{t.name} ({t.msgtype})" for t in topics) or "(none)"


def _image_kind(topic: Topic, peek: Peek, ros2: bool) -> tuple[str, str] | None:
    """("depth" | "color" | "other", encoding) of an image topic, from its first message."""
    if topic.msgtype == rosmsg.RS_RAW_FRAME:
        m = _RS_STREAM.match(topic.name)
        # Untyped pixels: only librealsense's Z16 depth is decodable without its stream info.
        return ("depth", "Z16") if m and m.group(3) == "Depth" else ("other", "raw")
    raw = peek(topic)
    if raw is None:
        return None
    try:
        if topic.msgtype == rosmsg.COMPRESSED:
            msg = rosmsg.parse_compressed(raw, ros2)
            return ("depth" if "compressedDepth" in msg.encoding else "color"), msg.encoding
        msg = rosmsg.parse_image(raw, ros2)
    except ValueError:
        return None
    if msg.encoding in rosmsg.DEPTH_ENCODINGS:
        return "depth", msg.encoding
    if msg.encoding in rosmsg.COLOR_ENCODINGS:
        return "color", msg.encoding
    return "other", msg.encoding


def _pick_depth(candidates: list[Topic], requested: str | None, topics: Sequence[Topic]) -> Topic:
    if requested is not None:
        match = [t for t in candidates if t.name == requested]
        if match:
            return match[0]
        known = [t for t in topics if t.name == requested]
        why = "is not a depth image topic" if known else "is not in the recording"
        raise RecordingError(
            f"depth topic {requested} {why}; depth topics found: {describe_topics(candidates)}"
        )
    if len(candidates) == 1:
        return candidates[0]
    realsense = [t for t in candidates if _RS_STREAM.match(t.name)]
    if realsense:
        return sorted(realsense, key=lambda t: t.name)[0]
    named = [t for t in candidates if "depth" in t.name.lower() and "aligned" not in t.name]
    if len(named) == 1:
        return named[0]
    raise RecordingError(
        f"several depth topics: {', '.join(t.name for t in candidates)}; "
        "pick one with --depth-topic"
    )


def _prefixes(name: str) -> list[str]:
    parts = name.strip("/").split("/")
    return ["/" + "/".join(parts[:i]) for i in range(len(parts) - 1, 0, -1)]


def find_info(image: Topic, topics: Sequence[Topic]) -> Topic | None:
    """The camera-info topic nearest to ``image`` in the topic tree (or the only one).

    For a librealsense stream its stream-level info comes first: librealsense >= 2.58 also writes
    a CameraInfo per frame on ``.../image/camera_info``, but that one calls every distortion model
    "plumb_bob", while the stream's ``.../camera_info`` string names the real one.
    """
    by_name = {t.name: t for t in topics if t.msgtype in _INFO_TYPES}
    m = _RS_STREAM.match(image.name)
    prefixes = ([m.group(1)] if m else []) + _prefixes(image.name)
    for prefix in prefixes:
        for name in (f"{prefix}/camera_info", f"{prefix}/info/camera_info"):
            if name in by_name:
                return by_name[name]
    infos = [t for t in topics if t.msgtype == rosmsg.CAMERA_INFO]
    return infos[0] if len(infos) == 1 else None


def find_layout(
    topics: Sequence[Topic], peek: Peek, ros2: bool, depth_topic: str | None, where: str
) -> BagLayout:
    """Choose the topics to read; raise :class:`RecordingError` naming what is missing."""
    kinds: dict[str, tuple[str, str]] = {}
    for t in topics:
        if t.msgtype in _IMAGE_TYPES and (k := _image_kind(t, peek, ros2)) is not None:
            kinds[t.name] = k
    depths = [t for t in topics if kinds.get(t.name, ("",))[0] == "depth"]
    if not depths:
        raise RecordingError(
            f"no depth image topic in {where}; topics found: {describe_topics(topics)}"
        )
    depth = _pick_depth(depths, depth_topic, topics)
    if depth.count == 0:
        raise RecordingError(f"depth topic {depth.name} in {where} has no messages")
    info = find_info(depth, topics)
    if info is None:
        raise RecordingError(
            f"no camera intrinsics (camera_info) for depth topic {depth.name} in {where}; "
            f"topics found: {describe_topics(topics)}"
        )
    m = _RS_STREAM.match(depth.name)
    kind = "realsense" if m else "generic"
    unit = None
    metadata = None
    if m:
        unit_name = f"{m.group(2)}/option/Depth_Units/value"
        unit = next((t for t in topics if t.name == unit_name), None)
        meta_name = f"{m.group(1)}/image/metadata"
        metadata = next(
            (t for t in topics if t.name == meta_name and t.msgtype == rosmsg.STRING), None
        )
    colors = [t for t in topics if kinds.get(t.name, ("",))[0] == "color"]
    color = None
    if m:
        color = next((t for t in colors if _RS_STREAM.match(t.name)), None)
    elif len(colors) == 1:
        color = colors[0]
    else:
        color = next((t for t in colors if "color" in t.name.lower()), None)
    angle = next(
        (t for t in topics if t.name.endswith(TURNTABLE_TOPIC) and t.msgtype in _SCALAR_TYPES),
        None,
    )
    return BagLayout(kind, depth, info, kinds[depth.name][1], unit, color, angle, metadata)
