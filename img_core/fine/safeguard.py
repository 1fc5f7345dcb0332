"""Guard against fold-overs: limit how much fine mapping may stretch or rotate any edge of R2.

Over-fitted local MLPs (few points, noisy fixed correspondences) move neighbouring vertices in
unrelated directions; the mesh then folds and self-intersects (the paper's Limitation). A fold
needs some edge to change by about its own length, so bounding each edge's change to a fraction
of its length removes folds while a coherent displacement (the actual correction) passes intact.
"""

from __future__ import annotations

import numpy as np

from img_core.errors import InputError


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) of triangles ``faces: (F, 3)``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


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


def intersecting_pairs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P, 2) int64 pairs of triangles that intersect, sharing no vertex (as the metric counts).

    Uses ``img_core.metrics``' broad and narrow phase, so the guard and the reported
    self-intersection count agree exactly.
    """
    from img_core.metrics import _candidate_pairs, _triangles_intersect

    tri = vertices[faces]
    pairs = _candidate_pairs(tri)
    fi, fj = faces[pairs[:, 0]], faces[pairs[:, 1]]
    pairs = pairs[~(fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))]
    if len(pairs) == 0:
        return pairs.reshape(0, 2).astype(np.int64)
    return pairs[_triangles_intersect(tri[pairs[:, 0]], tri[pairs[:, 1]])].astype(np.int64)


def untangle(base: np.ndarray, moved: np.ndarray, faces: np.ndarray,
             rounds: int = 12) -> tuple[np.ndarray, int]:
    """``moved`` with the displacement halved around every intersection ``base`` does not have.

    Each round finds the triangle pairs that intersect in the moved mesh but not in ``base`` and
    halves the displacement of their vertices and those vertices' neighbours; after ``rounds``
    halvings (or in the last round) the involved vertices return to ``base``. The result has no
    intersecting pair that ``base`` lacks, so its count is at most ``base``'s.

    Args:
        base: (V, 3) R2. moved: (V, 3) R3. faces: (F, 3).

    Returns:
        ((V, 3) float64 guarded vertices, number of vertices whose displacement was reduced).
    """
    faces = np.asarray(faces, np.int64)
    base = np.asarray(base, np.float64)
    d = np.asarray(moved, np.float64) - base
    own = {tuple(p) for p in intersecting_pairs(base, faces).tolist()}
    edges = mesh_edges(faces)
    touched = np.zeros(len(base), bool)
    for k in range(rounds + len(base)):
        pairs = intersecting_pairs(base + d, faces)
        new = np.array([p for p in pairs.tolist() if tuple(p) not in own], np.int64)
        if len(new) == 0:
            break
        bad = np.zeros(len(base), bool)
        bad[faces[new.ravel()].ravel()] = True
        ring = bad.copy()
        ring[edges[bad[edges[:, 0]], 1]] = True
        ring[edges[bad[edges[:, 1]], 0]] = True
        touched |= ring
        if k + 1 >= rounds:  # out of halvings: the offending vertices go back to R2
            d[bad] = 0.0
        else:
            d[ring] *= 0.5
    return base + d, int(touched.sum())
