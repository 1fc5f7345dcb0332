"""Sniff an MCAP file's header and summary without decoding it, to tell who wrote it.

``.mcap`` is both depthai's message recording (profile ``"protobuf"``, library ``"depthai..."``,
schemas ``dai.proto.*``) and a ROS2 bag storage file (profile ``"ros2"``). Readers use
:func:`read_mcap_info` in their ``accepts()`` so the two never claim each other's files.

Layout used (MCAP spec): magic ``\\x89MCAP0\\r\\n``; records ``opcode u8, length u64, body``;
the Header (opcode 0x01) holds ``profile`` and ``library`` strings (``u32`` length + UTF-8);
the file ends with a Footer (0x02: ``summary_start u64, summary_offset_start u64, crc u32``)
and the magic again. The summary section repeats the Schema (0x03) records and holds a
Statistics (0x0B) record whose first field is the message count.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"
_HEADER, _FOOTER, _SCHEMA, _STATISTICS = 0x01, 0x02, 0x03, 0x0B
_FOOTER_SIZE = 1 + 8 + 20


@dataclass(frozen=True)
class McapInfo:
    """What the header and summary of an MCAP file say."""

    profile: str
    """Header profile: "ros2" for ROS2 bags, "protobuf" for depthai recordings, "" if none."""
    library: str
    """Header library: the writer, e.g. "depthai3.12.0" or "rosbags ..."."""
    schemas: tuple[str, ...] = ()
    """Schema names from the summary section (empty when the file has no summary)."""
    message_count: int | None = None
    """Messages in the file, from the summary's Statistics record (None: not recorded)."""


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode("utf-8", "replace"), pos + 4 + n


def _summary(fh, size: int) -> tuple[tuple[str, ...], int | None]:
    if size < len(MAGIC) * 2 + _FOOTER_SIZE:
        return (), None
    fh.seek(size - len(MAGIC) - _FOOTER_SIZE)
    tail = fh.read(_FOOTER_SIZE + len(MAGIC))
    if tail[-len(MAGIC) :] != MAGIC or tail[0] != _FOOTER:
        return (), None  # truncated (still being written) or no footer
    (start,) = struct.unpack_from("<Q", tail, 9)
    end = size - len(MAGIC) - _FOOTER_SIZE
    if start == 0 or not len(MAGIC) < start < end:
        return (), None
    fh.seek(start)
    buf = fh.read(end - start)
    schemas: list[str] = []
    count = None
    pos = 0
    while pos + 9 <= len(buf):
        op, length = struct.unpack_from("<BQ", buf, pos)
        body = buf[pos + 9 : pos + 9 + length]
        if op == _SCHEMA and len(body) >= 6:
            schemas.append(_string(body, 2)[0])
        elif op == _STATISTICS and len(body) >= 8:
            (count,) = struct.unpack_from("<Q", body, 0)
        pos += 9 + length
    return tuple(schemas), count


def read_mcap_info(path: str | Path) -> McapInfo | None:
    """The header (and summary, when present) of the MCAP file at ``path``; None if not MCAP."""
    try:
        with Path(path).open("rb") as fh:
            head = fh.read(len(MAGIC) + 9)
            if len(head) < len(MAGIC) + 9 or head[: len(MAGIC)] != MAGIC:
                return None
            op, length = struct.unpack_from("<BQ", head, len(MAGIC))
            if op != _HEADER or length > 1 << 20:
                return None
            body = fh.read(length)
            profile, pos = _string(body, 0)
            library, _ = _string(body, pos)
            size = fh.seek(0, 2)
            schemas, count = _summary(fh, size)
    except (OSError, struct.error):
        return None
    return McapInfo(profile, library, schemas, count)


def is_depthai_mcap(path: str | Path) -> bool:
    """Whether ``path`` is an MCAP written by depthai's RecordMessage (not a ROS2 bag)."""
    info = read_mcap_info(path)
    if info is None or info.profile == "ros2":
        return False
    return info.library.startswith("depthai") or any(
        s.startswith("dai.proto.") for s in info.schemas
    )
