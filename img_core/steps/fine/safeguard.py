"""Guard against fold-overs: limit how much fine mapping may stretch or rotate any edge of R2.

Over-fitted local MLPs (few points, noisy fixed correspondences) move neighbouring vertices in
unrelated directions; the mesh then folds and self-intersects (the paper's Limitation). A fold
needs some edge to change by about its own length, so bounding each edge's change to a fraction
of its length removes folds while a coherent displacement (the actual correction) passes intact.
"""

from __future__ import annotations

import numpy as np

from img_core.errors import InputError
from img_core.geometry.intersections import overlapping_boxes, triangles_intersect
from img_core.geometry.mesh_ops import mesh_edges


def limit_strain(base: np.ndarray, moved: np.ndarray, faces: np.ndarray, max_strain: float,
                 iterations: int = 50) -> np.ndarray:
    """``moved`` with every edge's change |d_u - d_v| pulled to <= ``max_strain`` * |edge|.

    Args:
        base: (V, 3) vertices before (R2). moved: (V, 3) after (R3). faces: (F, 3).
        max_strain: allowed change of an edge vector relative to its length (< 1 keeps every edge
            pointing the same way); inf disables.
        iterations: Jacobi sweeps; each splits every edge's excess between its two vertices.

    Returns:
        (V, 3) float64: base + the limited displacement.
    """
    if base.shape != moved.shape or base.ndim != 2 or base.shape[1] != 3:
        raise InputError(f"strain limit needs two (V, 3) arrays, got {base.shape}, {moved.shape}")
    if not max_strain > 0:
        raise InputError(f"max_strain must be positive, got {max_strain}")
    d = np.asarray(moved, np.float64) - base
    if not np.isfinite(max_strain):
        return base + d
    e = mesh_edges(np.asarray(faces, np.int64))
    allowed = max_strain * np.linalg.norm(base[e[:, 0]] - base[e[:, 1]], axis=1)
    for _ in range(iterations):
        rel = d[e[:, 0]] - d[e[:, 1]]
        length = np.linalg.norm(rel, axis=1)
        over = length > allowed * (1 + 1e-6)
        if not over.any():
            break
        excess = rel[over] * (1.0 - allowed[over] / length[over])[:, None]
        step = np.zeros_like(d)
        np.add.at(step, e[over, 0], -0.5 * excess)
        np.add.at(step, e[over, 1], 0.5 * excess)
        # Jacobi: a vertex on several violating edges takes the mean of their corrections.
        hits = np.bincount(e[over].ravel(), minlength=len(base)).astype(np.float64)
        d += step / np.maximum(hits, 1.0)[:, None]
    return base + d


def _not_adjacent(pairs: np.ndarray, faces: np.ndarray) -> np.ndarray:
    fi, fj = faces[pairs[:, 0]], faces[pairs[:, 1]]
    return pairs[~(fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))]


def intersecting_pairs(vertices: np.ndarray, faces: np.ndarray,
                       candidates: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) int64 pairs of triangles that intersect and share no vertex.

    The narrow phase is ``img_core.geometry.metrics``' own, so the guard and the reported
    self-intersection count agree. ``candidates`` (P', 2) restricts the test to those pairs.
    """

    tri = vertices[faces]
    if candidates is None:
        candidates = _not_adjacent(overlapping_boxes(tri.min(axis=1), tri.max(axis=1)), faces)
    if len(candidates) == 0:
        return np.zeros((0, 2), np.int64)
    hit = triangles_intersect(tri[candidates[:, 0]], tri[candidates[:, 1]])
    return candidates[hit].astype(np.int64)


def _pairs_of(faces_idx: np.ndarray, tri: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Candidate pairs (P, 2), i < j, between the triangles ``faces_idx`` and all others."""
    pairs = overlapping_boxes(tri.min(axis=1), tri.max(axis=1), faces_idx)
    return _not_adjacent(pairs, faces)


def untangle(base: np.ndarray, moved: np.ndarray, faces: np.ndarray,
             rounds: int = 8) -> tuple[np.ndarray, int]:
    """``moved`` with the displacement shrunk around every intersection ``base`` does not have.

    Each round finds the triangle pairs that intersect in the current mesh but not in ``base``
    and halves the displacement of their vertices and those vertices' neighbours; from round
    ``rounds`` on, those vertices and neighbours return to ``base`` (returning only the
    offending vertices took minutes of one-pair-at-a-time rounds at 36,002 vertices). A new
    pair always has a vertex that still moves (else both triangles are as in ``base``), so this
    ends, with no intersecting pair that ``base`` lacks: the count is at most ``base``'s. After
    the first full test, only the triangles around changed vertices are tested again.

    Args:
        base: (V, 3) R2. moved: (V, 3) R3. faces: (F, 3).

    Returns:
        ((V, 3) float64 guarded vertices, number of vertices whose displacement was reduced).
    """
    faces = np.asarray(faces, np.int64)
    base = np.asarray(base, np.float64)
    d = np.asarray(moved, np.float64) - base
    n_f = len(faces)
    own = intersecting_pairs(base, faces)
    own_keys = set((own[:, 0] * n_f + own[:, 1]).tolist())
    edges = mesh_edges(faces)
    current = {int(a) * n_f + int(b) for a, b in intersecting_pairs(base + d, faces)}
    touched = np.zeros(len(base), bool)
    for k in range(rounds + len(base)):
        new = np.array([key for key in current if key not in own_keys], np.int64)
        if len(new) == 0:
            break
        bad = np.zeros(len(base), bool)
        bad[faces[np.concatenate([new // n_f, new % n_f])].ravel()] = True
        ring = bad.copy()
        ring[edges[bad[edges[:, 0]], 1]] = True
        ring[edges[bad[edges[:, 1]], 0]] = True
        if k + 1 >= rounds:
            d[ring] = 0.0
        else:
            d[ring] *= 0.5
        touched |= ring
        moved_faces = np.flatnonzero(ring[faces].any(axis=1))
        gone = set(moved_faces.tolist())
        current = {key for key in current if key // n_f not in gone and key % n_f not in gone}
        cand = _pairs_of(moved_faces, (base + d)[faces], faces)
        for a, b in intersecting_pairs(base + d, faces, cand):
            current.add(int(a) * n_f + int(b))
    return base + d, int(touched.sum())
