"""The only module of img_core that touches disk: point clouds in, meshes and reports out."""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from img_core.errors import InputError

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
        else:
            import open3d as o3d

            pts = np.asarray(o3d.io.read_point_cloud(str(p)).points)  # type: ignore[arg-type]
    except InputError:
        raise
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


def write_mesh_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary little-endian PLY, vertex order and triangles exactly as given."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.asarray(faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment img-capture isomorphic mesh\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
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
    p = np.ascontiguousarray(points, dtype="<f4")
    props = "property float x\nproperty float y\nproperty float z\n"
    data = p
    if normals is not None:
        props += "property float nx\nproperty float ny\nproperty float nz\n"
        data = np.ascontiguousarray(np.hstack([p, np.asarray(normals, dtype="<f4")]))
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


@contextlib.contextmanager
def atomic_outputs(outdir: str | Path) -> Iterator[Path]:
    """Stage outputs in a temporary folder beside ``outdir``; move them in only on success.

    On an exception (or Ctrl-C) the staging folder is removed and ``outdir`` is untouched.
    Existing files in ``outdir`` that the run does not produce are left alone.
    """
    out = Path(outdir)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield stage
        out.mkdir(parents=True, exist_ok=True)
        for item in sorted(stage.iterdir()):
            item.replace(out / item.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _text_points(path: Path) -> np.ndarray:
    """XYZ-style text: whitespace-separated columns, the first three are x y z."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # numpy warns on empty files; we raise
        data = np.loadtxt(path, ndmin=2, comments=("#", "//"))
    return data[:, :3] if data.size else np.zeros((0, 3))
