"""What ROS1 and ROS2 bag sources share: topic discovery, lazy decoding, frame assembly."""

from __future__ import annotations

import abc
import logging
from collections import deque
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np

from capture.errors import CaptureError, RecordingError
from capture.frames import DepthFrame, Intrinsics
from capture.sources import rosmsg
from capture.sources.baglayout import BagLayout, Topic, find_info, find_layout
from capture.sources.base import FrameSource, SourceOptions

if TYPE_CHECKING:
    from rosbags.interfaces import Connection

log = logging.getLogger(__name__)

MATCH_TOLERANCE_NS = 50_000_000
"""Colour images and turntable angles within 50 ms of a depth image belong to it."""


class BagReader(Protocol):
    """What we use of a rosbags reader (``rosbags.rosbag1.Reader``, ``rosbags.rosbag2.Reader``)."""

    @property
    def connections(self) -> list[Connection]: ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def messages(
        self, connections: Collection[Connection] = ...
    ) -> Iterator[tuple[Connection, int, bytes]]: ...


@dataclass
class _Near:
    """The latest colour images, turntable angles and frame metadata, as (bag time, value)."""

    colors: deque[tuple[int, bytes]]
    angles: deque[tuple[int, float]]
    metadata: deque[tuple[int, bytes]]


@dataclass
class _Counts:
    """Frames emitted so far: the first one's stamp (ns), how many, how many with depth > 0."""

    first_stamp: int | None = None
    count: int = 0
    valid: int = 0


class BagSource(FrameSource):
    """A bag read through rosbags; subclasses say how to open it and which wire format it uses."""

    ros2: ClassVar[bool] = False
    format_name: ClassVar[str] = "bag"

    def __init__(self, location: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(location, options)
        self._reader: BagReader | None = None
        self._conns: dict[str, list[Connection]] = {}
        self.layout: BagLayout | None = None
        self.topics: list[Topic] = []
        self.intrinsics: Intrinsics | None = None
        self.depth_unit: float | None = None
        self._color_ok = False

    # -- subclass hooks -------------------------------------------------------------------
    @abc.abstractmethod
    def _check_file(self, path: Path) -> None:
        """Raise :class:`RecordingError` when ``path`` is plainly not this kind of bag."""

    @abc.abstractmethod
    def _make_reader(self, path: Path) -> BagReader:
        """A rosbags reader (not yet opened) for ``path``."""

    # -- state set by open() --------------------------------------------------------------
    @property
    def _open_reader(self) -> BagReader:
        if self._reader is None:
            raise RecordingError(f"recording {self.where} is not open")
        return self._reader

    @property
    def _layout(self) -> BagLayout:
        if self.layout is None:
            raise RecordingError(f"recording {self.where} is not open")
        return self.layout

    @property
    def _intrinsics(self) -> Intrinsics:
        if self.intrinsics is None:
            raise RecordingError(f"no camera intrinsics read from {self.where}")
        return self.intrinsics

    # -- opening --------------------------------------------------------------------------
    @property
    def where(self) -> str:
        return str(self.location)

    def open(self) -> None:
        if self._reader is not None:
            return
        path = Path(self.location)
        if not path.exists():
            raise RecordingError(f"recording not found: {path}")
        self._check_file(path)
        reader = self._make_reader(path)
        try:
            reader.open()
        except Exception as err:  # rosbags raises many types for damaged files
            raise RecordingError(
                f"cannot read {path} as a {self.format_name} (truncated or damaged?): {err}"
            ) from None
        self._reader = reader
        try:
            self._discover()
        except RecordingError:
            self.close()
            raise
        except Exception as err:  # fields of unexpected types in a damaged file
            self.close()
            raise RecordingError(f"truncated or damaged recording {self.where}: "
                                 f"{type(err).__name__}: {err}") from None
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._reader is not None:
            reader, self._reader = self._reader, None
            try:
                reader.close()
            except Exception as err:  # closing a damaged bag must not mask the real error
                log.debug("closing %s: %s", self.location, err)

    def _discover(self) -> None:
        conns = sorted(self._open_reader.connections, key=lambda c: c.topic)
        self._conns = {k: list(g) for k, g in groupby(conns, key=lambda c: c.topic)}
        self.topics = [
            Topic(name, cs[0].msgtype, sum(getattr(c, "msgcount", 0) for c in cs))
            for name, cs in self._conns.items()
        ]
        self.layout = lay = find_layout(
            self.topics, self._peek, self.ros2, self.options.depth_topic, self.where
        )
        self.intrinsics = rosmsg.parse_camera_info(
            self._first(lay.info), lay.info.msgtype, self.ros2
        )
        if lay.depth_unit_topic is not None and (raw := self._peek(lay.depth_unit_topic)):
            try:
                unit = rosmsg.decode_scalar(raw, lay.depth_unit_topic.msgtype, self.ros2)
            except (ValueError, UnicodeDecodeError) as err:
                raise RecordingError(f"unreadable depth unit on {lay.depth_unit_topic.name} in "
                                     f"{self.where}: {err}") from None
            if not (np.isfinite(unit) and unit > 0):
                raise RecordingError(f"depth unit on {lay.depth_unit_topic.name} in "
                                     f"{self.where} must be a positive number, got {unit}")
            self.depth_unit = _float32_clean(unit)
        elif lay.depth_encoding != "32FC1" and not lay.depth_encoding.startswith("32FC1"):
            self.depth_unit = 0.001  # ROS convention for 16-bit depth: millimetres
        self._color_ok = self._color_registered()

    def _color_registered(self) -> bool:
        """Colour is attached only when it is registered to depth (same size and camera)."""
        lay = self._layout
        if lay.color is None:
            return False
        info = find_info(lay.color, self.topics)
        if info is None or info == lay.info:
            return False
        try:
            color_k = rosmsg.parse_camera_info(self._first(info), info.msgtype, self.ros2)
        except RecordingError:
            return False
        k = self._intrinsics
        same = (color_k.width, color_k.height) == (k.width, k.height) and np.allclose(
            [color_k.fx, color_k.fy, color_k.cx, color_k.cy], [k.fx, k.fy, k.cx, k.cy], rtol=1e-4
        )
        if not same:
            log.info("colour topic %s is not registered to depth: not attached", lay.color.name)
        return bool(same)

    def _peek(self, topic: Topic) -> bytes | None:
        try:
            for _, _, raw in self._open_reader.messages(connections=self._conns[topic.name]):
                return raw
        except Exception as err:
            raise RecordingError(f"truncated or damaged recording {self.where}: {err}") from None
        return None

    def _first(self, topic: Topic) -> bytes:
        raw = self._peek(topic)
        if raw is None:
            raise RecordingError(f"topic {topic.name} in {self.where} has no messages")
        return raw

    # -- reading --------------------------------------------------------------------------
    def __len__(self) -> int:
        if self.layout is None:
            return 0
        n = self.layout.depth.count
        return min(n, self.options.max_frames) if self.options.max_frames else n

    def describe(self) -> dict[str, object]:
        out = super().describe()
        out["format"] = self.format_name
        if self.layout is not None:
            lay, k = self.layout, self._intrinsics
            out.update(
                layout=lay.kind,
                depth_topic=lay.depth.name,
                depth_encoding=lay.depth_encoding,
                camera_info_topic=lay.info.name,
                color_topic=lay.color.name if lay.color and self._color_ok else None,
                turntable_topic=lay.angle.name if lay.angle else None,
                depth_unit_m=self.depth_unit,
                frame_size=f"{k.width}x{k.height}",
                depth_frames=lay.depth.count,
                topics=[t.name for t in self.topics],
            )
        return out

    def frames(self) -> Iterator[DepthFrame]:
        opened_here = self._reader is None
        self.open()
        try:
            yield from self._frames()
        except CaptureError:
            raise
        except Exception as err:  # a message of unexpected content in a damaged file
            raise RecordingError(f"truncated or damaged recording {self.where}: "
                                 f"{type(err).__name__}: {err}") from None
        finally:
            if opened_here:
                self.close()

    def _messages(self, conns: list[Connection]) -> Iterator[tuple[Connection, int, bytes]]:
        it = iter(self._open_reader.messages(connections=conns))
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as err:
                raise RecordingError(
                    f"truncated or damaged recording {self.where}: {err}"
                ) from None
            yield item

    def _frames(self) -> Iterator[DepthFrame]:
        lay = self._layout
        conns = list(self._conns[lay.depth.name])
        if self._color_ok:
            assert lay.color is not None  # _color_registered() is False without a colour topic
            conns += self._conns[lay.color.name]
        if lay.angle is not None:
            conns += self._conns[lay.angle.name]
        if lay.metadata is not None:
            conns += self._conns[lay.metadata.name]
        limit = self.options.max_frames
        near = _Near(deque(maxlen=3), deque(maxlen=4), deque(maxlen=4))
        pending: tuple[int, bytes] | None = None
        state = _Counts()
        for conn, t, raw in self._messages(conns):
            if pending is not None and t > pending[0] + MATCH_TOLERANCE_NS:
                yield self._emit(pending, near, state)
                pending = None
                if limit and state.count >= limit:
                    return
            if conn.topic == lay.depth.name:
                if pending is not None:
                    yield self._emit(pending, near, state)
                    if limit and state.count >= limit:
                        return
                pending = (t, raw)
            elif lay.color is not None and conn.topic == lay.color.name:
                near.colors.append((t, raw))
            elif lay.metadata is not None and conn.topic == lay.metadata.name:
                near.metadata.append((t, raw))
            else:
                try:
                    near.angles.append((t, rosmsg.decode_scalar(raw, conn.msgtype, self.ros2)))
                except (ValueError, UnicodeDecodeError):
                    log.warning("unreadable turntable angle on %s at %d ns", conn.topic, t)
        if pending is not None:
            yield self._emit(pending, near, state)
        if state.count and not state.valid:
            raise RecordingError(
                f"all {state.count} depth frames in {self.where} are invalid "
                "(no pixel with a depth > 0)"
            )

    def _emit(self, pending: tuple[int, bytes], near: _Near, state: _Counts) -> DepthFrame:
        t, raw = pending
        stamp_md, unit_md = self._frame_metadata(near.metadata, t)
        depth, stamp, unit_used = self._decode_depth(raw, t, unit_md)
        stamp = stamp_md if stamp_md is not None else stamp
        if state.first_stamp is None:
            state.first_stamp = stamp
        first_stamp = state.first_stamp
        k = self._intrinsics
        if (k.width, k.height) != (depth.shape[1], depth.shape[0]):
            k = k.scaled(depth.shape[1], depth.shape[0])
        index = state.count
        state.count += 1
        if np.any(depth > 0):
            state.valid += 1
        return DepthFrame(
            depth=depth,
            intrinsics=k,
            timestamp=(stamp - first_stamp) * 1e-9,
            index=index,
            color=self._match_color(near.colors, t, depth.shape),
            turntable_deg=_match_angle(near.angles, t),
            meta={"topic": self._layout.depth.name, "depth_unit": unit_used, "bag_time_ns": t},
        )

    def _frame_metadata(
        self, metadata: deque[tuple[int, bytes]], t: int
    ) -> tuple[int | None, float | None]:
        """(capture time ns, depth unit) from librealsense's metadata string written with the
        image at bag time ``t``; None for what it does not say.

        librealsense >= 2.58 stamps ROS2 images with the time they reached the recorder; the
        frame's own timestamp (ms, in its timestamp domain) is only in this string.
        """
        if not metadata:
            return None, None
        tm, raw = min(metadata, key=lambda m: abs(m[0] - t))
        if tm != t:
            return None, None
        kv = rosmsg.parse_kv(rosmsg.decode_text(raw, rosmsg.STRING, self.ros2))
        ms, unit = _kv_float(kv, "timestamp"), _kv_float(kv, "depth_units")
        return (None if ms is None else round(ms * 1e6)), (unit or None)

    def _decode_depth(
        self, raw: bytes, t: int, unit_md: float | None = None
    ) -> tuple[np.ndarray, int, float | None]:
        """(metres, stamp ns, unit): the unit is the image's own (librealsense >= 2.49 ROS1),
        else its frame metadata's, else the recording's."""
        topic = self._layout.depth
        try:
            if topic.msgtype == rosmsg.RS_RAW_FRAME:
                k = self._intrinsics
                counts = np.frombuffer(raw, np.uint16, count=k.width * k.height)
                pixels, stamp, units = counts.reshape(k.height, k.width), t, None
            elif topic.msgtype == rosmsg.COMPRESSED:
                msg = rosmsg.parse_compressed(raw, self.ros2)
                pixels, stamp, units = rosmsg.decode_compressed(msg), msg.stamp_ns, None
            else:
                msg = rosmsg.parse_image(raw, self.ros2)
                pixels, stamp, units = rosmsg.image_array(msg), msg.stamp_ns, msg.depth_units
        except (ValueError, OSError) as err:
            raise RecordingError(
                f"unreadable depth message on {topic.name} at {t} ns in {self.where}: {err}"
            ) from None
        if pixels.ndim != 2:
            raise RecordingError(f"depth topic {topic.name} holds {pixels.shape} images, not HxW")
        given = units or unit_md
        unit = _float32_clean(given) if given else self.depth_unit
        if pixels.dtype == np.uint16 and unit is None:
            unit = 0.001
        return rosmsg.depth_metres(pixels, unit or 1.0), stamp or t, unit

    def _match_color(
        self, colors: deque[tuple[int, bytes]], t: int, shape: tuple[int, ...]
    ) -> np.ndarray | None:
        if not colors:
            return None
        tc, raw = min(colors, key=lambda c: abs(c[0] - t))
        if abs(tc - t) > MATCH_TOLERANCE_NS:
            return None
        color = self._layout.color
        assert color is not None  # colours are only collected from the colour topic
        try:
            if color.msgtype == rosmsg.COMPRESSED:
                rgb = rosmsg.decode_compressed(rosmsg.parse_compressed(raw, self.ros2))
            else:
                msg = rosmsg.parse_image(raw, self.ros2)
                rgb = rosmsg.color_rgb(rosmsg.image_array(msg), msg.encoding)
        except (ValueError, OSError, KeyError) as err:
            log.warning("unreadable colour image at %d ns: %s", tc, err)
            return None
        return rgb if rgb.shape[:2] == tuple(shape) else None


def _match_angle(angles: deque[tuple[int, float]], t: int) -> float | None:
    """Turntable angle at bag time ``t``: interpolated between neighbours, else the nearest."""
    if not angles:
        return None
    before = [a for a in angles if a[0] <= t]
    after = [a for a in angles if a[0] >= t]
    if before and after:
        (t0, a0), (t1, a1) = before[-1], after[0]
        if t1 == t0:
            return float(a0)
        if t1 - t0 <= 1_000_000_000:
            delta = (a1 - a0 + 180.0) % 360.0 - 180.0  # shortest way round
            return float((a0 + delta * (t - t0) / (t1 - t0)) % 360.0)
    tn, an = min(angles, key=lambda a: abs(a[0] - t))
    return float(an) if abs(tn - t) <= MATCH_TOLERANCE_NS else None


def _kv_float(kv: dict[str, str], key: str) -> float | None:
    try:
        value = float(kv[key])
    except (KeyError, ValueError):
        return None
    return value if np.isfinite(value) else None


def _float32_clean(value: float) -> float:
    """A float32-stored scale as the decimal it was meant to be (9.9999997e-05 -> 0.0001)."""
    return float(f"{value:.7g}")
