"""What each fuzzer feeds: bytes -> a file (or folder) of the reader's kind -> the reader.

A reader may refuse an input only with the project's own errors (CaptureError, ImgError);
anything else is a crash. Kept apart from the atheris driver so the corpus tests can replay
the inputs the fuzzers found through exactly the same path.
"""

from __future__ import annotations

import re
from pathlib import Path

from capture.errors import CaptureError
from img_core.errors import ImgError

OURS = (CaptureError, ImgError)

RECORDINGS = {"bag": ".bag", "db3": ".db3", "mcap": ".mcap", "depthai": ".mcap", "r3d": ".r3d"}
CLOUDS = {"ply": ".ply", "pcd": ".pcd", "xyz": ".xyz", "obj": ".obj"}
READERS = (*RECORDINGS, "stray", *CLOUDS)

MAX_FRAMES = 20
"""Frames read per input at most: a fuzzed count must not make one input take minutes."""

_SEP = b"\n--8<-- "
_SAFE = re.compile(r"^(depth|confidence)/\d{6}\.png$|^[a-z_]+\.csv$")


def pack_folder(folder: Path) -> bytes:
    """A Stray folder as one byte string: every file as ``SEP name\\n`` and its bytes."""
    parts = []
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            parts.append(_SEP + f.relative_to(folder).as_posix().encode() + b"\n" + f.read_bytes())
    return b"".join(parts)


def unpack_folder(data: bytes, folder: Path) -> Path:
    """Inverse of :func:`pack_folder`; names that are not a Stray file's are skipped."""
    folder.mkdir(parents=True, exist_ok=True)
    for chunk in data.split(_SEP)[1:]:
        name, _, body = chunk.partition(b"\n")
        text = name.decode("ascii", "replace")
        if _SAFE.match(text):
            (folder / text).parent.mkdir(parents=True, exist_ok=True)
            (folder / text).write_bytes(body)
    return folder


def materialise(reader: str, data: bytes, where: Path) -> Path:
    """Write ``data`` where ``reader`` reads it; returns the path to give the reader."""
    if reader == "stray":
        return unpack_folder(data, where / "scan")
    suffix = RECORDINGS.get(reader) or CLOUDS[reader]
    path = where / f"input{suffix}"
    path.write_bytes(data)
    return path


def read(reader: str, path: Path) -> int:
    """Run the reader on ``path``; returns what it read (frames or points)."""
    if reader in CLOUDS:
        from img_core.io import read_points

        return len(read_points(path))
    from capture.sources import SourceOptions, open_source

    n = 0
    with open_source(path, SourceOptions(max_frames=MAX_FRAMES)) as source:
        source.describe()
        len(source)
        for frame in source:  # as fusion iterates it
            frame.valid_mask  # noqa: B018 - touch the arrays as fusion would
            n += 1
    return n
