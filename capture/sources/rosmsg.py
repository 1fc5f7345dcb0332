"""Decoding (and encoding) of the few ROS messages depth recordings use, from raw bag bytes.

Images are parsed by hand rather than through a typestore because RealSense bags from
librealsense >= 2.49 append a float32 ``depth_units`` after the pixel data (flagged by
``header.frame_id == "1"``), which a strict deserialiser rejects. Both wire formats are handled:
ROS1 (little-endian, packed) and CDR (ROS2: 4-byte encapsulation header, aligned fields).
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from capture.errors import RecordingError
from capture.frames import Intrinsics

#: Message type names as rosbags reports them, for ROS1 and ROS2 bags alike.
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
STRING = "std_msgs/msg/String"
#: librealsense's own ROS2 writer stores untyped payloads under these names.
RS_RAW_FRAME = "librealsense/raw_frame"
RS_CAMERA_INFO = "librealsense/camera_info"

DEPTH_ENCODINGS = {"16UC1": np.uint16, "mono16": np.uint16, "Z16": np.uint16, "32FC1": np.float32}
COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}
COMPRESSED_DEPTH_HEADER = 12
"""image_transport's compressedDepth ConfigHeader: int32 format + float32 depthParam[2]."""

STREAM_INFO_MSG = """# This message defines meta information for a stream
# The stream type is expressed in the topic name

uint32 fps        # The nominal streaming rate, defined in Hz
string encoding   # Stream's data format
bool is_recommended # Is this stream recommended by RealSense SDK
"""
"""librealsense's realsense_msgs/StreamInfo (its md5 must match librealsense's)."""


@lru_cache(maxsize=2)
def typestore(ros2: bool):
    """The rosbags typestore for ROS1 (Noetic) or ROS2 (Humble), plus realsense_msgs/StreamInfo."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(STREAM_INFO_MSG, "realsense_msgs/msg/StreamInfo"))
    return store


@dataclass(frozen=True)
class ImageMsg:
    """The fields of a sensor_msgs/Image or CompressedImage that matter here."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    """Image encoding, or the ``format`` string of a CompressedImage."""
    is_bigendian: bool
    step: int
    data: memoryview
    depth_units: float | None = None
    """librealsense >= 2.49's trailing depth scale (metres per count), when present."""
    compressed: bool = False


class _Cursor:
    """Reads ROS1 (packed) or CDR (aligned) primitives from a buffer."""

    def __init__(self, raw: bytes | memoryview, cdr: bool) -> None:
        self.buf = memoryview(raw)
        self.cdr = cdr
        self.pos = 0
        self.order = "<"
        if cdr:
            if len(self.buf) < 4:
                raise ValueError("CDR message shorter than its header")
            self.order = "<" if self.buf[1] & 1 else ">"
            self.buf = self.buf[4:]

    def _align(self, n: int) -> None:
        if self.cdr:
            self.pos += -self.pos % n

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            raise ValueError("message ends early")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def u32(self) -> int:
        self._align(4)
        return struct.unpack(self.order + "I", self.take(4))[0]

    def i32(self) -> int:
        self._align(4)
        return struct.unpack(self.order + "i", self.take(4))[0]

    def u8(self) -> int:
        return self.take(1)[0]

    def f32(self) -> float:
        self._align(4)
        return struct.unpack(self.order + "f", self.take(4))[0]

    def string(self) -> str:
        n = self.u32()
        raw = bytes(self.take(n))
        return (raw[:-1] if self.cdr and raw.endswith(b"\0") else raw).decode("utf-8", "replace")

    def remaining(self) -> int:
        return len(self.buf) - self.pos


def _header(cur: _Cursor) -> tuple[int, str]:
    if not cur.cdr:
        cur.u32()  # seq
    sec, nsec = cur.i32(), cur.u32()
    return sec * 1_000_000_000 + nsec, cur.string()


def parse_image(raw: bytes | memoryview, cdr: bool) -> ImageMsg:
    """Parse a serialised sensor_msgs/Image, tolerating librealsense's trailing depth_units."""
    cur = _Cursor(raw, cdr)
    stamp, frame_id = _header(cur)
    height, width = cur.u32(), cur.u32()
    encoding = cur.string()
    bigendian = bool(cur.u8())
    step = cur.u32()
    data = cur.take(cur.u32())
    units = None
    if not cdr and cur.remaining() >= 4:  # librealsense >= 2.49 (frame_id "1")
        units = cur.f32()
    return ImageMsg(stamp, frame_id, height, width, encoding, bigendian, step, data, units)


def parse_compressed(raw: bytes | memoryview, cdr: bool) -> ImageMsg:
    """Parse a serialised sensor_msgs/CompressedImage (size unknown until decoded: 0 x 0)."""
    cur = _Cursor(raw, cdr)
    stamp, frame_id = _header(cur)
    fmt = cur.string()
    data = cur.take(cur.u32())
    return ImageMsg(stamp, frame_id, 0, 0, fmt, False, 0, data, compressed=True)


def serialize_image(
    store,
    stamp_ns: int,
    frame_id: str,
    pixels: np.ndarray,
    encoding: str,
    cdr: bool,
    seq: int = 0,
    depth_units: float | None = None,
) -> bytes:
    """Serialise (H, W) or (H, W, C) ``pixels`` as a sensor_msgs/Image.

    ``depth_units`` (ROS1 only) appends librealsense >= 2.49's trailing float32.
    """
    msgs = store.types
    pixels = np.ascontiguousarray(pixels)
    if pixels.dtype not in (np.uint8, np.uint16, np.float32):
        raise ValueError(f"image pixels must be uint8, uint16 or float32, got {pixels.dtype}")
    h, w = pixels.shape[:2]
    stamp = msgs["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    header = (
        msgs["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        if cdr
        else msgs["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
    )
    msg = msgs[IMAGE](
        header=header,
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=pixels.nbytes // h,
        data=pixels.view(np.uint8).reshape(-1),
    )
    out = store.serialize_cdr(msg, IMAGE) if cdr else store.serialize_ros1(msg, IMAGE)
    if depth_units is not None:
        out = bytes(out) + struct.pack("<f", depth_units)
    return bytes(out)


def image_array(msg: ImageMsg) -> np.ndarray:
    """(H, W) or (H, W, C) pixels of an uncompressed image, honouring ``step`` and endianness."""
    enc = msg.encoding
    if enc in DEPTH_ENCODINGS:
        dtype, channels = np.dtype(DEPTH_ENCODINGS[enc]), 1
    elif enc in COLOR_ENCODINGS or enc in ("mono8", "8UC1"):
        dtype, channels = np.dtype(np.uint8), COLOR_ENCODINGS.get(enc, (1, False))[0]
    else:
        raise ValueError(f"unsupported image encoding {enc!r}")
    if msg.is_bigendian:
        dtype = dtype.newbyteorder(">")
    row = msg.width * channels * dtype.itemsize
    step = msg.step or row
    if step < row or len(msg.data) < step * (msg.height - 1) + row:
        raise ValueError(
            f"image data ({len(msg.data)} bytes) too short for {msg.width}x{msg.height} {enc}"
        )
    rows = np.frombuffer(msg.data, np.uint8, count=min(len(msg.data), step * msg.height))
    if len(rows) < step * msg.height:  # a last row without its padding
        rows = np.concatenate([rows, np.zeros(step * msg.height - len(rows), np.uint8)])
    rows = rows.reshape(msg.height, step)[:, :row]
    arr = np.ascontiguousarray(rows).view(dtype).reshape(msg.height, msg.width, channels)
    arr = arr.astype(dtype.newbyteorder("="), copy=False)
    return arr[..., 0] if channels == 1 else arr


def depth_metres(pixels: np.ndarray, depth_unit: float) -> np.ndarray:
    """(H, W) float32 metres from raw counts (uint16) or float metres; invalid -> 0."""
    if pixels.dtype == np.uint16:
        return pixels.astype(np.float32) * np.float32(depth_unit)
    out = pixels.astype(np.float32, copy=True)
    out[~np.isfinite(out) | (out < 0)] = 0.0
    return out


def color_rgb(pixels: np.ndarray, encoding: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an rgb8/bgr8/rgba8/bgra8 image."""
    bgr = COLOR_ENCODINGS[encoding][1]
    rgb = pixels[..., :3]
    return np.ascontiguousarray(rgb[..., ::-1] if bgr else rgb)


def decode_compressed(msg: ImageMsg) -> np.ndarray:
    """Pixels of a CompressedImage: compressedDepth (16UC1 counts or 32FC1 metres) or png/jpeg.

    Returns (H, W) uint16 / float32 for depth, (H, W, 3) uint8 RGB for colour.
    """
    from PIL import Image

    fmt = msg.encoding
    data = bytes(msg.data)
    if "compressedDepth" in fmt:
        if len(data) <= COMPRESSED_DEPTH_HEADER:
            raise ValueError("compressedDepth message has no PNG after its 12-byte header")
        _, quant_a, quant_b = struct.unpack("<iff", data[:COMPRESSED_DEPTH_HEADER])
        with Image.open(io.BytesIO(data[COMPRESSED_DEPTH_HEADER:])) as img:
            counts = np.asarray(img).astype(np.uint16)
        if fmt.strip().startswith("32FC1"):
            # image_transport quantises inverse depth: d = A / (q - B), q = 0 invalid.
            q = counts.astype(np.float32)
            with np.errstate(divide="ignore"):
                return np.where(q > 0, quant_a / (q - quant_b), 0.0).astype(np.float32)
        return counts
    with Image.open(io.BytesIO(data)) as img:
        arr = np.asarray(img.convert("RGB"))
    # ROS "bgr8; jpeg compressed bgr8" images are encoded from BGR buffers as if they were RGB.
    return np.ascontiguousarray(arr[..., ::-1]) if fmt.startswith("bgr8") else arr


def encode_compressed_depth(counts: np.ndarray) -> bytes:
    """compressedDepth payload for (H, W) uint16 counts: zeroed 12-byte header + 16-bit PNG."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(counts, dtype=np.uint16)).save(buf, format="PNG")
    return struct.pack("<iff", 0, 0.0, 0.0) + buf.getvalue()


def parse_kv(text: str) -> dict[str, str]:
    """``"a=1;b=x;..."`` -> ``{"a": "1", "b": "x"}`` (librealsense ROS2 info strings)."""
    out: dict[str, str] = {}
    for part in text.split(";"):
        key, sep, value = part.partition("=")
        if sep:
            out[key.strip()] = value.strip()
    return out


def decode_text(raw: bytes | memoryview, msgtype: str, cdr: bool) -> str:
    """The text of a std_msgs/String, or of an untyped librealsense string payload."""
    if msgtype == STRING:
        return _Cursor(raw, cdr).string()
    return bytes(raw).rstrip(b"\0").decode("utf-8", "replace")


def decode_scalar(raw: bytes | memoryview, msgtype: str, cdr: bool) -> float:
    """A std_msgs/Float32/Float64/String (or untyped string) payload as a float."""
    if msgtype == "std_msgs/msg/Float64":
        cur = _Cursor(raw, cdr)
        cur._align(8)
        return struct.unpack(cur.order + "d", cur.take(8))[0]
    if msgtype == "std_msgs/msg/Float32":
        return _Cursor(raw, cdr).f32()
    return float(decode_text(raw, msgtype, cdr).strip())


_DISTORTION_NAMES = {
    "none": "none",
    "brown conrady": "brown_conrady",
    "inverse brown conrady": "inverse_brown_conrady",
    "modified brown conrady": "modified_brown_conrady",
    "ftheta": "ftheta",
    "kannala brandt4": "kannala_brandt4",
}


def _intrinsics(width, height, fx, fy, cx, cy, model: str, coeffs) -> Intrinsics:
    coeffs = tuple(float(c) for c in coeffs)
    name = model.strip()
    name = _DISTORTION_NAMES.get(name.lower(), name.lower().replace(" ", "_") or "none")
    if not any(coeffs):
        name, coeffs = "none", ()
    if not (fx > 0 and fy > 0 and width > 0 and height > 0):
        raise RecordingError(
            f"camera info has no usable intrinsics (size {width}x{height}, fx={fx}, fy={fy})"
        )
    return Intrinsics(
        int(width), int(height), float(fx), float(fy), float(cx), float(cy), name, coeffs
    )


def parse_camera_info(raw: bytes | memoryview, msgtype: str, ros2: bool) -> Intrinsics:
    """Intrinsics from a sensor_msgs/CameraInfo or a librealsense ``width=..;fx=..`` string."""
    if msgtype == CAMERA_INFO:
        store = typestore(ros2)
        msg = store.deserialize_cdr(raw, msgtype) if ros2 else store.deserialize_ros1(raw, msgtype)
        k = np.asarray(msg.k if ros2 else msg.K, dtype=np.float64)
        d = np.asarray(msg.d if ros2 else msg.D, dtype=np.float64)
        return _intrinsics(msg.width, msg.height, k[0], k[4], k[2], k[5], msg.distortion_model, d)
    kv = parse_kv(decode_text(raw, msgtype, ros2))
    try:
        coeffs = [float(c) for c in kv.get("coeffs", "").split(",") if c.strip()]
        return _intrinsics(
            int(float(kv["width"])),
            int(float(kv["height"])),
            float(kv["fx"]),
            float(kv["fy"]),
            float(kv["ppx"]),
            float(kv["ppy"]),
            kv.get("model", "none"),
            coeffs,
        )
    except (KeyError, ValueError) as err:
        raise RecordingError(f"camera info string lacks or garbles {err}") from None
