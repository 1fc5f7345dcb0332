"""Self-intersections of a triangle mesh: overlapping bounding boxes (broad phase), then
segment-triangle crossings (narrow phase). Used by the fine step's safeguard and the reports."""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from img_core.geometry.mesh_ops import as_faces, as_points

log = logging.getLogger(__name__)

_PAIR_CHUNK = 200_000  # triangle pairs per vectorised narrow-phase batch


def _size_levels(radius: np.ndarray) -> np.ndarray:
    """(F,) level of each box: boxes within one level differ in radius by at most 2x (all
    below half the median share the lowest level)."""
    med = float(np.median(radius)) if len(radius) else 0.0
    if not med > 0:
        return np.zeros(len(radius), np.int64)
    return np.floor(np.log2(np.maximum(radius, 0.5 * med) / med)).astype(np.int64)


def _near_pairs(centre: np.ndarray, radius: np.ndarray, level: np.ndarray,
                a: np.ndarray, b: np.ndarray | None) -> np.ndarray:
    """(P, 2) pairs (i, j), i in ``a`` and j in ``b`` (None: i < j, both in ``a``), whose
    centres are closer than the two radii's level maxima: a superset of the overlapping ones."""
    groups_a = [a[level[a] == k] for k in np.unique(level[a])]
    groups_b = groups_a if b is None else [b[level[b] == k] for k in np.unique(level[b])]
    trees_a = [cKDTree(centre[g]) for g in groups_a]
    trees_b = trees_a if b is None else [cKDTree(centre[g]) for g in groups_b]
    out = []
    for x, (ga, ta) in enumerate(zip(groups_a, trees_a)):
        for y, (gb, tb) in enumerate(zip(groups_b, trees_b)):
            if b is None and y < x:
                continue
            reach = float(radius[ga].max() + radius[gb].max())
            if b is None and y == x:
                ij = ta.query_pairs(reach, output_type="ndarray")
                out.append(np.column_stack([ga[ij[:, 0]], ga[ij[:, 1]]]))
                continue
            m = ta.sparse_distance_matrix(tb, reach, output_type="ndarray")
            out.append(np.column_stack([ga[m["i"]], gb[m["j"]]]))
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), np.int64)


def overlapping_boxes(lo: np.ndarray, hi: np.ndarray,
                      queries: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) pairs i < j of axis-aligned boxes (F, 3) that overlap.

    Overlapping boxes have centres closer than the sum of their half-diagonals. The boxes are
    binned by half-diagonal into levels that differ by 2x, and each pair of levels is one
    fixed-radius search (the two levels' largest half-diagonals), so a few stretched triangles
    do not widen the search for all (one search at a high percentile gave over 20 times as
    many candidates as overlaps on a real scan's mesh). With ``queries`` (Q,) only the pairs
    that hold one of those boxes are returned.
    """
    centre, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo, axis=1)
    level = _size_levels(radius)
    everything = np.arange(len(lo))
    if queries is None:
        pairs = _near_pairs(centre, radius, level, everything, None)
    else:
        pairs = _near_pairs(centre, radius, level, np.unique(np.asarray(queries, np.int64)),
                            everything)
    i, j = pairs.min(axis=1), pairs.max(axis=1)
    keep = (i != j) & np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    # One int64 key per pair: a 1-D unique sorts in a fraction of the time of np.unique(axis=0)
    # on (P, 2) rows.
    key = np.unique(i[keep] * len(lo) + j[keep])
    return np.column_stack([key // len(lo), key % len(lo)])


def _candidate_pairs(tri: np.ndarray) -> np.ndarray:
    """(P, 2) pairs of triangles (F, 3, 3) whose bounding boxes overlap (broad phase)."""
    return overlapping_boxes(tri.min(1), tri.max(1))


def _segments_cross(p: np.ndarray, q: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(P,) bool: segment p->q (P, 3) crosses triangle tri (P, 3, 3) (Moller-Trumbore).

    Segments parallel to the triangle's plane never count (coplanar overlaps are missed).
    """
    d = q - p
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    ok = np.abs(det) > 1e-12 * scale
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = p - tri[:, 0]
    u = inv * np.einsum("ij,ij->i", s, h)
    qv = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, qv)
    t = inv * np.einsum("ij,ij->i", e2, qv)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def triangles_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) bool: triangles a, b (P, 3, 3) intersect (an edge of one crosses the other)."""
    hit = np.zeros(len(a), dtype=bool)
    for k in range(3):
        hit |= _segments_cross(a[:, k], a[:, (k + 1) % 3], b)
        hit |= _segments_cross(b[:, k], b[:, (k + 1) % 3], a)
    return hit


def self_intersections(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of intersecting triangle pairs of a mesh.

    Pairs that share a vertex (or an edge) are skipped: they touch by construction, and a
    fold-over between neighbours shows up as crossings with the triangles around them.
    Coplanar overlaps are not detected. Broad phase: :func:`overlapping_boxes` on the triangles'
    bounding boxes; narrow phase: vectorised segment-triangle tests of the six edges.

    Args:
        vertices: (V, 3), faces: (F, 3) int.
    """
    vertices = as_points("vertices", vertices)
    faces = as_faces("faces", faces, vertices.shape[0])
    tri = vertices[faces]
    pairs = _candidate_pairs(tri)
    fi, fj = faces[pairs[:, 0]], faces[pairs[:, 1]]
    shared = (fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))
    pairs = pairs[~shared]
    count = 0
    for start in range(0, len(pairs), _PAIR_CHUNK):
        chunk = pairs[start : start + _PAIR_CHUNK]
        count += int(triangles_intersect(tri[chunk[:, 0]], tri[chunk[:, 1]]).sum())
    log.debug("self-intersections: %d of %d candidate pairs", count, len(pairs))
    return count
