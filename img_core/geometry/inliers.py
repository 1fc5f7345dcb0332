"""Inliers of a noisy cloud: the points near a mesh that already follows its surface.

Coarse mapping (against R1) and fine mapping (against R2) both train on these when the cloud
reads noisier than their ``max_noise``. A mesh fitted to a noisy cloud lies among the points,
so the points it leaves far away are the moved ones: the points within a few robust stds of the
mesh are mostly unmoved, and their noise reads a fraction of the cloud's.

Sparse noise, a share of points moved off a surface the others lie on exactly, reads low by that
median-based measure. :func:`isolated_outliers` finds its points one by one instead: each stands
off the mesh by far more than its neighbours do.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from img_core.geometry.closest import Surface, point_to_mesh
from img_core.geometry.cloud import measure_cloud
from img_core.geometry.mesh_ops import face_cross

log = logging.getLogger(__name__)

MIN_INLIERS = 100
"""The fewest points an inlier set may keep (the CLI's floor for any input cloud)."""


@dataclass(frozen=True)
class Inliers:
    """The points kept (M, 3), their point spacing, the factor that kept them, their noise."""

    points: np.ndarray
    spacing: float
    factor: float
    noise: float
    """``noise_spacings`` of ``points``."""


def within(distances: np.ndarray, factor: float) -> np.ndarray:
    """(N,) bool: ``distances`` below ``factor`` robust stds (1.4826 x their median)."""
    return distances < factor * 1.4826 * np.median(distances)


def drop_outliers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  factor: float) -> np.ndarray:
    """The points of ``points: (N, 3)`` within ``factor`` robust stds of the mesh
    ``(vertices (M, 3), faces (F, 3))``, by point-to-triangle distance."""
    return points[within(point_to_mesh(points, vertices, faces), factor)]


def clean_share(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                max_noise: float, factors: tuple[float, ...], stage: str,
                min_points: int = MIN_INLIERS) -> Inliers | None:
    """The largest inlier set, over ``factors`` in turn, whose noise is within ``max_noise``.

    Args:
        points: (N, 3) the cloud.
        vertices, faces: the mesh the distances are measured to.
        factors: robust-std factors tried in order (largest first keeps the most points).
        stage: the name logged with each try.
        min_points: a share with fewer points ends the search.

    Returns:
        The first share that reads within ``max_noise``; None when none does.
    """
    d = point_to_mesh(points, vertices, faces)
    for factor in factors:
        kept = points[within(d, factor)]
        if len(kept) < min_points:
            return None
        facts = measure_cloud(kept)
        log.info("%s: %d of %d points within %g robust stds, noise %.3f spacings",
                 stage, len(kept), len(points), factor, facts.noise)
        if facts.noise <= max_noise:
            return Inliers(kept, facts.spacing, factor, facts.noise)
    return None


def signed_offsets(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) signed distance of each of ``points: (N, 3)`` to the mesh ``(vertices, faces)``:
    its offset from its closest surface point along that triangle's normal (positive on the
    side the faces' winding points to)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    feet, face_ids = Surface(v, f).closest_with_faces(points)
    normals = face_cross(v, f)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-300
    return np.einsum("ij,ij->i", np.asarray(points, np.float64) - feet, normals[face_ids])


def isolated_outliers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                      factor: float, k: int = 16, floor: float = 0.0) -> np.ndarray:
    """(N,) bool: the points of ``points: (N, 3)`` that stand off a mesh fitted to them by far
    more than their neighbours do.

    Each point's signed offset from the mesh is compared with the median offset of its ``k``
    nearest points (itself included). Where the mesh misses the surface a whole neighbourhood is
    off together, so the difference stays small; a point moved off the surface among unmoved
    ones stands out alone. A point is flagged when its difference exceeds ``factor`` times both
    the cloud's robust std of the differences (1.4826 x their median) and its neighbourhood's
    robust std of the offsets (floored at a quarter of the former, since on an exact plane the
    unmoved neighbours' spread is 0). ``floor``: the least the cloud's robust std may be, in the
    points' units (0: none).
    """
    return isolated_rounds(points, vertices, faces, factor, 0.0, 1, 0, k, floor)


def _stand_off(p: np.ndarray, offsets: np.ndarray, factor: float, k: int,
               floor: float = 0.0) -> np.ndarray:
    """:func:`isolated_outliers` of points ``p: (N, 3)``, N >= 2, from their signed offsets."""
    _, nn = cKDTree(p).query(p, k=min(k, len(p)))
    around = offsets[nn]
    centre = np.median(around, axis=1)
    diff = np.abs(offsets - centre)
    scale = max(1.4826 * float(np.median(diff)), 1e-12 * float(np.ptp(p, axis=0).max()), floor)
    spread = 1.4826 * np.median(np.abs(around - centre[:, None]), axis=1)
    return (diff > factor * scale) & (diff > factor * np.maximum(spread, 0.25 * scale))


def one_sided(offsets: np.ndarray, max_side_share: float, z: float = 3.0) -> bool:
    """True when more than ``max_side_share`` of the signed ``offsets`` (n,) lie on one side of
    the mesh, by more than ``z`` binomial stds of an even split.

    Moved points are as likely to lie inside the mesh as outside it. Where a mesh cuts the
    cloud's convex edges, the points it leaves out there all lie outside; where it bridges a
    concavity, inside.
    """
    n = len(offsets)
    if n == 0 or max_side_share >= 1.0:
        return False
    side = max(int((offsets > 0).sum()), int((offsets < 0).sum()))
    return side > max_side_share * n and side - 0.5 * n > z * 0.5 * np.sqrt(n)


def isolated_rounds(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    factor: float, share: float, rounds: int, min_kept: int,
                    k: int = 16, floor: float = 0.0, max_side_share: float = 1.0) -> np.ndarray:
    """(N,) bool: the points of ``points: (N, 3)`` that up to ``rounds`` rounds of
    :func:`isolated_outliers` (``k`` neighbours) leave out, each round on the points the last
    one kept.

    A round counts only when it flags at least ``share`` of the points it sees and leaves at
    least ``min_kept``; the first that does not ends the search (a clean cloud's few flagged
    points are where the mesh bends sharply, not noise). With many moved points, those that
    stand off least hide among each other in the first round and stand out once the farthest
    are gone. A round whose flagged points are :func:`one_sided` (more than ``max_side_share``
    of them on one side of the mesh; 1: no check) found the mesh's own bias, not noise, and
    ends the search too.
    """
    p = np.asarray(points, np.float64)
    left_out = np.zeros(len(p), bool)
    if len(p) < 2 or not np.isfinite(factor):
        return left_out
    offsets = signed_offsets(p, vertices, faces)  # a point's offset is the same every round
    kept = np.arange(len(p))
    for _ in range(rounds):
        if len(kept) < 2:
            break
        drop = _stand_off(p[kept], offsets[kept], factor, k, floor)
        n = int(drop.sum())
        if n == 0 or n < share * len(kept) or len(kept) - n < min_kept:
            break
        flagged = offsets[kept[drop]]
        if one_sided(flagged, max_side_share):
            log.info("isolated outliers: %d flagged points, %.0f %% of them outside the mesh: "
                     "its bias, not noise; none left out", n, 100.0 * float((flagged > 0).mean()))
            break
        left_out[kept[drop]] = True
        kept = kept[~drop]
    return left_out
