"""The only module of img_core that touches disk: point clouds in, meshes and reports out."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from img_core.cloud_files import read_pcd_points, read_ply_points
from img_core.errors import InputError, OutputError

log = logging.getLogger(__name__)

POINT_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".pts", ".obj", ".off", ".stl")


def read_points(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY/PCD/XYZ cloud, or the vertices of an OBJ/OFF/STL mesh."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"point cloud not found: {p}")
    suffix = p.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        known = ", ".join(POINT_SUFFIXES)
        raise InputError(f"unsupported point cloud format {suffix!r}: use {known}")
    try:
        if suffix == ".obj":
            pts = _obj_vertices(p)
        elif suffix in (".xyz", ".xyzn", ".pts"):
            pts = _text_points(p)
        elif suffix in (".off", ".stl"):
            import trimesh

            pts = np.asarray(trimesh.load(p, force="mesh", process=False).vertices)  # type: ignore[attr-defined]
        elif suffix == ".ply":
            pts = read_ply_points(p)
        else:
            pts = read_pcd_points(p)
    except InputError:
        raise
    except MemoryError:
        raise InputError(f"cannot read point cloud {p}: it does not fit in memory") from None
    except Exception as exc:
        raise InputError(f"cannot read point cloud {p}: {exc}".splitlines()[0]) from exc
    if pts.size == 0:
        raise InputError(f"point cloud {p} holds no points (empty or unreadable {suffix} file)")
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def _obj_vertices(path: Path) -> np.ndarray:
    rows = []
    with path.open("r", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                rows.append(line.split()[1:4])
    if not rows:
        return np.zeros((0, 3))
    try:
        return np.asarray(rows, dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"cannot read point cloud {path}: malformed vertex line") from exc


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) faces of a triangle mesh file (PLY/OBJ/OFF/STL)."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"mesh not found: {p}")
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:
        raise InputError(f"cannot read mesh {p}: {exc}".splitlines()[0]) from exc
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"mesh {p} has no triangles")
    return v, f


FLOAT32_ROUND_OFF = 1e-5
"""Largest float32 round-off, as a share of a cloud's or mesh's extent, that its file may
carry; farther from the origin than that (about 170 extents) coordinates are written as
double."""


def _coordinate_type(x: np.ndarray) -> tuple[str, str]:
    """The numpy code and PLY name of the coordinates' type: float, or double where float32
    would round a shape that lies far from the origin (an offset of 1e7 m on a 0.1 m object)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0 or not np.isfinite(a).all():
        return "<f4", "float"
    span = float(np.ptp(a, axis=0).max())
    offset = float(np.abs(a).max())
    if offset * 2.0**-24 > FLOAT32_ROUND_OFF * span:
        return "<f8", "double"
    return "<f4", "float"


def write_mesh_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY, vertex order and triangles exactly as given."""
    code, name = _coordinate_type(vertices)
    v = np.ascontiguousarray(vertices, dtype=code)
    f = np.asarray(faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment img-capture isomorphic mesh\n"
        f"element vertex {len(v)}\nproperty {name} x\nproperty {name} y\nproperty {name} z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    with Path(path).open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(rec.tobytes())


def write_points_ply(
    path: str | Path, points: np.ndarray, normals: np.ndarray | None = None
) -> None:
    """Binary PLY point cloud (optionally with normals)."""
    code, name = _coordinate_type(points)
    p = np.ascontiguousarray(points, dtype=code)
    props = f"property {name} x\nproperty {name} y\nproperty {name} z\n"
    data = p
    if normals is not None:
        props += f"property {name} nx\nproperty {name} ny\nproperty {name} nz\n"
        data = np.ascontiguousarray(np.hstack([p, np.asarray(normals, dtype=code)]))
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment img-capture fused cloud\n"
        f"element vertex {len(p)}\n{props}end_header\n"
    )
    with Path(path).open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(data.tobytes())


def write_json(path: str | Path, data: object) -> None:
    with Path(path).open("w") as fh:
        json.dump(data, fh, indent=2, default=_json_default)
        fh.write("\n")


def _json_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def check_outdir(outdir: str | Path) -> Path:
    """Refuse, before any work, an output folder that cannot be written: a file (or a file
    among its parents) in its place, or a folder it would go in that we may not write to."""
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"output folder {out} is an existing file, not a folder")
    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise OutputError(f"cannot create output folder {out}: {probe} is a file")
    parent = out.parent if out.exists() else probe
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write to {parent}: permission denied")
    if out.exists() and not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write to output folder {out}: permission denied")
    return out


@contextlib.contextmanager
def atomic_outputs(outdir: str | Path) -> Iterator[Path]:
    """Stage outputs in a temporary folder beside ``outdir``; move them in only on success.

    On an exception (or Ctrl-C) the staging folder is removed and ``outdir`` is untouched.
    Existing files in ``outdir`` that the run does not produce are left alone. Any OS error
    (permission, a full disk, a file in the folder's place) becomes one :class:`OutputError`.
    Ctrl-C during the final moves (renames on one file system: milliseconds) is held until
    they are done, so ``outdir`` never holds some new files and some old ones.
    """
    out = check_outdir(outdir)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    except OSError as exc:
        raise OutputError(f"cannot create output folder {out}: {_reason(exc)}") from None
    try:
        try:
            yield stage
        except OSError as exc:
            raise OutputError(f"cannot write outputs for {out}: {_reason(exc)}") from None
        with held_interrupts():
            try:
                out.mkdir(parents=True, exist_ok=True)
                items = sorted(stage.iterdir())
                for item in items:
                    target = out / item.name
                    if target.is_dir() and not target.is_symlink():
                        raise OutputError(f"cannot write {target}: a folder is in its place")
                for item in items:
                    item.replace(out / item.name)
            except OSError as exc:
                raise OutputError(f"cannot write to output folder {out}: {_reason(exc)}") \
                    from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _reason(exc: OSError) -> str:
    """An OS error in a few words: its strerror and the file it names."""
    what = exc.strerror or type(exc).__name__
    return f"{what} ({exc.filename})" if exc.filename else what


@contextlib.contextmanager
def held_interrupts(then_raise: bool = False) -> Iterator[None]:
    """Hold SIGINT (Ctrl-C) for the block (renames: milliseconds). A Ctrl-C that came meanwhile
    is raised after it as KeyboardInterrupt when ``then_raise`` (more work follows), else only
    logged (the outputs are complete: the run is done).

    Only in the main thread, where Python's signal handlers run; elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught and then_raise:
        raise KeyboardInterrupt
    if caught:
        log.warning("interrupted after the outputs were written")


def _text_points(path: Path) -> np.ndarray:
    """XYZ-style text: whitespace-separated columns, the first three are x y z."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # numpy warns on empty files; we raise
        data = np.loadtxt(path, ndmin=2, comments=("#", "//"))
    if data.size and data.shape[1] < 3:
        raise InputError(f"cannot read point cloud {path}: its rows hold {data.shape[1]} "
                         "numbers, x y z needs 3")
    return data[:, :3] if data.size else np.zeros((0, 3))
