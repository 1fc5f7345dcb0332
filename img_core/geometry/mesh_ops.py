"""Geometry of a triangle mesh on arrays: checked inputs, edges, face normals, vertex normals
and the edge graph's Laplacian. Closest points on a surface: :mod:`img_core.geometry.closest`."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from img_core.errors import InputError


def as_points(name: str, points: np.ndarray) -> np.ndarray:
    """``points`` as (N, 3) float64, or an InputError naming it."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {points.shape}")
    if points.shape[0] == 0:
        raise InputError(f"{name} is empty")
    if not np.isfinite(points).all():
        raise InputError(f"{name} contains NaN or infinite coordinates")
    return points.astype(np.float64)


def as_faces(name: str, faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """``faces`` as (F, 3) int64 indices into ``n_vertices``, or an InputError naming it."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise InputError(f"{name} must have shape (F, 3) with F > 0, got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"{name} must hold integer vertex indices, got {faces.dtype}")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise InputError(f"{name} indexes vertices outside 0..{n_vertices - 1}")
    return faces.astype(np.int64)


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) of triangles ``faces: (F, 3)``."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    if e.size == 0:
        return e.astype(np.int64)
    # One int64 key per edge: 1-D unique is ~20x faster than unique(axis=0), same order.
    n = np.int64(e.max()) + 1
    key = np.unique(e[:, 0].astype(np.int64) * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) each triangle's edge cross product: along its normal (by the winding), with twice
    its area as length."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of a triangle mesh."""
    fn = face_cross(vertices, faces)
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def graph_laplacian(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Uniform (combinatorial) Laplacian D - A of the edge graph of ``faces: (F, 3)``."""
    e = mesh_edges(faces)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    adj = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, n_vertices))
    return (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
