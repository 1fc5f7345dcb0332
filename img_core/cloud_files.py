"""Point-cloud file parsers (PLY, PCD) that check a file's integrity while they read it.

A header promises element counts and a layout; a file cut short, or a count that the file's
size cannot hold, is refused here, naming the file and what is missing, instead of being read
as a smaller (or uninitialised) cloud that fails later with a message about something else.
Only the x, y, z columns are returned, as (N, 3) float64.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from img_core.errors import InputError

log = logging.getLogger(__name__)

MAX_HEADER = 1 << 16
"""Header bytes read at most: a header longer than this is not a point cloud's."""

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass(frozen=True)
class _Property:
    name: str
    dtype: str
    """Value type (numpy code without byte order); for a list, the item type."""
    count_dtype: str | None = None
    """A list's length type; None for a scalar property."""


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    properties: tuple[_Property, ...]


def _header_lines(data: bytes, end: bytes, path: Path) -> tuple[list[str], int]:
    """The header's lines up to and including the one starting with ``end``, and the offset
    of the data after it."""
    at = 0
    lines: list[str] = []
    while True:
        nl = data.find(b"\n", at, MAX_HEADER)
        if nl < 0:
            raise InputError(f"cannot read point cloud {path}: no complete header "
                             f"(no {end.decode()!r} line)")
        try:
            line = data[at:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(f"cannot read point cloud {path}: header holds non-text bytes "
                             f"before {end.decode()!r}") from None
        at = nl + 1
        lines.append(line)
        if line.encode().split(b" ")[0] == end:
            return lines, at


def _count(text: str, what: str, path: Path) -> int:
    try:
        n = int(text)
    except ValueError:
        raise InputError(f"cannot read point cloud {path}: {what} {text!r} is not a count") \
            from None
    if n < 0:
        raise InputError(f"cannot read point cloud {path}: {what} is negative ({n})")
    return n


def _ply_header(lines: list[str], path: Path) -> tuple[str, list[_Element]]:
    bad = f"cannot read point cloud {path}:"
    if not lines or lines[0] != "ply":
        raise InputError(f"{bad} not a PLY file (first line is not 'ply')")
    fmt = None
    elements: list[tuple[str, int, list[_Property]]] = []
    for line in lines[1:-1]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            elements.append((words[1], _count(words[2], f"element {words[1]} count", path), []))
        elif words[0] == "property" and elements:
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise InputError(f"{bad} unknown type in {line!r}")
                if _PLY_TYPES[words[2]][0] == "f":
                    raise InputError(f"{bad} a list length must be an integer type: {line!r}")
                elements[-1][2].append(_Property(words[4], _PLY_TYPES[words[3]],
                                                 _PLY_TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append(_Property(words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputError(f"{bad} malformed header line {line!r}")
        else:
            raise InputError(f"{bad} malformed header line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{bad} unknown PLY format {fmt!r}")
    return fmt, [_Element(n, c, tuple(p)) for n, c, p in elements]


def _vertex_columns(elements: list[_Element], path: Path) -> _Element:
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise InputError(f"point cloud {path} has no vertex element")
    names = {p.name for p in vertex.properties if p.count_dtype is None}
    if not {"x", "y", "z"} <= names:
        raise InputError(f"point cloud {path}: its vertices have no x, y and z properties")
    return vertex


def read_ply_points(path: Path) -> np.ndarray:
    """(N, 3) vertex positions of an ASCII or binary PLY; the whole file's layout is checked."""
    data = path.read_bytes()
    lines, at = _header_lines(data, b"end_header", path)
    fmt, elements = _ply_header(lines, path)
    vertex = _vertex_columns(elements, path)
    if fmt == "ascii":
        return _ply_ascii(data[at:], elements, vertex, path)
    order = "<" if fmt == "binary_little_endian" else ">"
    return _ply_binary(data, at, elements, order, path)


def _truncated(path: Path, element: _Element, what: str) -> InputError:
    return InputError(f"point cloud {path} is truncated or damaged: {what} of its "
                      f"{element.count} {element.name} records")


def _ply_binary(data: bytes, at: int, elements: list[_Element], order: str,
                path: Path) -> np.ndarray:
    points = None
    for e in elements:
        if e.count == 0:
            if e.name == "vertex":
                points = np.zeros((0, 3))
            continue
        if all(p.count_dtype is None for p in e.properties):
            dt = np.dtype([(f"p{i}", order + p.dtype) for i, p in enumerate(e.properties)])
            size = e.count * dt.itemsize
            if dt.itemsize == 0 or at + size > len(data):
                left = (len(data) - at) // dt.itemsize if dt.itemsize else 0
                raise _truncated(path, e, f"the file ends after {max(left, 0)}")
            if e.name == "vertex":
                rec = np.frombuffer(data, dt, e.count, at)
                idx = {p.name: f"p{i}" for i, p in enumerate(e.properties)}
                points = np.stack([rec[idx[c]].astype(np.float64) for c in "xyz"], axis=1)
            at += size
        else:
            at = _skip_list_records(data, at, e, order, path)
    if at != len(data):
        log.warning("%s: %d bytes follow the last record its header announces", path,
                    len(data) - at)
    assert points is not None  # _vertex_columns found the element
    return points


def _skip_list_records(data: bytes, at: int, e: _Element, order: str, path: Path) -> int:
    """Offset after ``e``'s records (which hold lists). Records whose lists all have the first
    record's lengths (triangles) are checked at once; others one by one."""
    def record_size(offset: int) -> int:
        size = 0
        for p in e.properties:
            if p.count_dtype is None:
                size += np.dtype(p.dtype).itemsize
                continue
            cd = np.dtype(order + p.count_dtype)
            if offset + size + cd.itemsize > len(data):
                return -1
            n = int(np.frombuffer(data, cd, 1, offset + size)[0])
            if n < 0:
                raise InputError(f"point cloud {path} is damaged: a negative list length in "
                                 f"its {e.name} records")
            size += cd.itemsize + n * np.dtype(p.dtype).itemsize
        return size

    first = record_size(at)
    if first < 0:
        raise _truncated(path, e, "the file ends before the first")
    if first > 0 and at + first * e.count <= len(data) and _uniform(data, at, e, order, first):
        return at + first * e.count
    for k in range(e.count):
        size = record_size(at)
        if size < 0 or at + size > len(data):
            raise _truncated(path, e, f"the file ends inside record {k + 1}")
        at += size
    return at


def _uniform(data: bytes, at: int, e: _Element, order: str, first: int) -> bool:
    """Whether every one of ``e``'s records has the list lengths of the first (``first`` bytes
    long); the caller checked that ``e.count`` such records fit in ``data``."""
    offset = 0
    for p in e.properties:
        if p.count_dtype is None:
            offset += np.dtype(p.dtype).itemsize
            continue
        cd = np.dtype(order + p.count_dtype)
        lengths = np.ndarray((e.count,), cd, data, at + offset, (first,))
        if not (lengths == lengths[0]).all():
            return False
        offset += cd.itemsize + int(lengths[0]) * np.dtype(p.dtype).itemsize
    return True


def _ply_ascii(body: bytes, elements: list[_Element], vertex: _Element,
               path: Path) -> np.ndarray:
    try:
        lines = body.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"cannot read point cloud {path}: an ASCII PLY holds non-text bytes") \
            from None
    lines = [s for s in lines if s.strip()]
    at = 0
    points = None
    for e in elements:
        rows = lines[at:at + e.count]
        if len(rows) < e.count:
            raise _truncated(path, e, f"the file ends after {len(rows)}")
        if e is vertex:
            names = [p.name for p in e.properties]
            if any(p.count_dtype is not None for p in e.properties):
                raise InputError(f"cannot read point cloud {path}: list properties in ASCII "
                                 "vertex records are not supported")
            cols = [names.index(c) for c in "xyz"]
            try:
                table = np.array([r.split() for r in rows], dtype=np.float64)
            except ValueError:
                raise InputError(f"point cloud {path} is damaged: a vertex record that is not "
                                 f"{len(names)} numbers") from None
            if table.size and table.shape[1] != len(names):
                raise InputError(f"point cloud {path} is damaged: vertex records of "
                                 f"{table.shape[1]} values, its header says {len(names)}")
            points = table[:, cols] if table.size else np.zeros((0, 3))
        at += e.count
    assert points is not None
    return points


_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
             "POINTS", "DATA")


def read_pcd_points(path: Path) -> np.ndarray:
    """(N, 3) x, y, z of a PCD file (ascii, binary, binary_compressed), size-checked."""
    data = path.read_bytes()
    bad = f"cannot read point cloud {path}:"
    lines, at = _header_lines(data, b"DATA", path)
    head: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if words[0] not in _PCD_KEYS:
            raise InputError(f"{bad} malformed header line {line!r}")
        head[words[0]] = words[1:]
    fields = head.get("FIELDS", [])
    if not {"x", "y", "z"} <= set(fields):
        raise InputError(f"point cloud {path} has no x, y and z fields")
    n_fields = len(fields)
    sizes = [_count(s, "SIZE", path) for s in head.get("SIZE", [])]
    types = head.get("TYPE", [])
    counts = [_count(s, "COUNT", path) for s in head.get("COUNT", ["1"] * n_fields)]
    if not (len(sizes) == len(types) == len(counts) == n_fields):
        raise InputError(f"{bad} FIELDS, SIZE, TYPE and COUNT differ in length")
    codes = []
    for t, s in zip(types, sizes):
        code = {"F": "f", "I": "i", "U": "u"}.get(t)
        if code is None or s not in ((4, 8) if code == "f" else (1, 2, 4, 8)):
            raise InputError(f"{bad} unsupported field type {t}{s}")
        codes.append(f"<{code}{s}")
    width = head.get("WIDTH", ["0"])[0]
    height = head.get("HEIGHT", ["1"])[0]
    n = _count(head["POINTS"][0], "POINTS", path) if head.get("POINTS") else \
        _count(width, "WIDTH", path) * _count(height, "HEIGHT", path)
    mode = (head.get("DATA") or [""])[0].lower()
    where = {f: sum(counts[:i]) for i, f in enumerate(fields)}
    if mode == "ascii":
        rows = [r for r in data[at:].decode("ascii", "replace").splitlines() if r.strip()]
        if len(rows) < n:
            raise InputError(f"point cloud {path} is truncated: {len(rows)} of its {n} points")
        try:
            table = np.array([r.split() for r in rows[:n]], dtype=np.float64)
        except ValueError:
            raise InputError(f"point cloud {path} is damaged: a point that is not "
                             f"{sum(counts)} numbers") from None
        if n == 0:
            return np.zeros((0, 3))
        return table[:, [where[c] for c in "xyz"]]
    if mode == "binary":
        dt = np.dtype([(f"f{i}", c, (k,)) for i, (c, k) in enumerate(zip(codes, counts))])
        if at + n * dt.itemsize > len(data):
            got = (len(data) - at) // max(dt.itemsize, 1)
            raise InputError(f"point cloud {path} is truncated: {got} of its {n} points")
        rec = np.frombuffer(data, dt, n, at)
        return np.stack([rec[f"f{fields.index(c)}"][:, 0].astype(np.float64) for c in "xyz"],
                        axis=1)
    if mode == "binary_compressed":
        if at + 8 > len(data):
            raise InputError(f"point cloud {path} is truncated: no compressed data")
        packed, unpacked = np.frombuffer(data, "<u4", 2, at)
        row = sum(s * k for s, k in zip(sizes, counts))
        if int(unpacked) != n * row:
            raise InputError(f"point cloud {path} is damaged: {int(unpacked)} bytes of data for "
                             f"{n} points of {row} bytes")
        if at + 8 + int(packed) > len(data):
            raise InputError(f"point cloud {path} is truncated: {len(data) - at - 8} of its "
                             f"{int(packed)} compressed bytes")
        return _open3d_points(path)
    raise InputError(f"{bad} unknown PCD DATA {mode!r}")


def _open3d_points(path: Path) -> np.ndarray:
    """Open3D's reader, for what the checks above let through (compressed PCD)."""
    import open3d as o3d

    level = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False,  # type: ignore[arg-type]
                                        remove_infinite_points=False)
    finally:
        o3d.utility.set_verbosity_level(level)
    return np.asarray(cloud.points, dtype=np.float64)
