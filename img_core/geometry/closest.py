"""Closest points on a triangle surface, exact, in float64 with numpy and scipy only.

The steps need them (coarse mapping's closest-point targets, the relaxation's projection, the
inliers' distances), so they must not need Open3D. The search is exact: a query is measured
against the triangles of its nearest centroids (k-d trees), and a triangle can only be closer
than the best of them when its centroid lies within that distance plus the triangle's radius
(its centroid's distance to its farthest corner); the queries for which the nearest centroids
do not settle it search that ball. Triangles are binned by radius into levels 2x apart, each
with its own tree, so that a few long triangles do not widen every search. Point-triangle
distances by the triangle's Voronoi regions (Ericson, Real-Time Collision Detection, 5.1.5).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from img_core.geometry.mesh_ops import as_faces, as_points

_CHUNK = 8192  # queries per batch
_NEAREST = 8  # triangles measured per query before the exactness test


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                         ) -> np.ndarray:
    """(P, 3) the closest point to each point ``p`` (P, 3) on triangle (a, b, c), each (P, 3).

    By the Voronoi region of the triangle that holds the point: a corner, an edge or the face.
    Degenerate (zero-area) triangles give the closest point of their edges.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        # The regions in reverse order of the tests, so that the first test that holds wins.
        t_bc = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
        out = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[:, None],
                       b + (c - b) * t_bc[:, None], out)
        out = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[:, None],
                       a + ac * _ratio(d2, d2 - d6)[:, None], out)
        out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
        out = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[:, None],
                       a + ab * _ratio(d1, d1 - d3)[:, None], out)
        out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
        out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den clipped to [0, 1], 0 where den is 0 (a degenerate edge)."""
    return np.clip(np.where(den != 0, num / np.where(den != 0, den, 1.0), 0.0), 0.0, 1.0)


class Surface:
    """Closest points on, and distances to, a fixed triangle surface (float64, exact)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._v = as_points("surface vertices", vertices)
        self._f = as_faces("surface faces", faces, len(self._v))
        tri = self._v[self._f]
        centre = tri.mean(axis=1)
        radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
        # Levels of triangles whose radii are within 2x, each searched with its own largest
        # radius, so that a few long triangles do not widen the search for all.
        med = float(np.median(radius))
        level = (np.floor(np.log2(np.maximum(radius, 0.5 * med) / med)).astype(np.int64)
                 if med > 0 else np.zeros(len(radius), np.int64))
        self._levels = []
        for lv in np.unique(level):
            ids = np.flatnonzero(level == lv)
            self._levels.append((ids, cKDTree(centre[ids]), float(radius[ids].max())))

    def closest_with_faces(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) float64 closest surface points of ``points: (N, 3)`` and (N,) int64 the
        triangle each lies on."""
        q = as_points("query points", points)
        feet = np.empty_like(q)
        faces = np.empty(len(q), np.int64)
        for s in range(0, len(q), _CHUNK):
            feet[s:s + _CHUNK], faces[s:s + _CHUNK] = self._query(q[s:s + _CHUNK])
        return feet, faces

    def closest(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float64: the surface's closest point to each of ``points: (N, 3)``."""
        return self.closest_with_faces(points)[0]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64: the distance of each of ``points: (N, 3)`` to the surface."""
        q = as_points("query points", points)
        return np.linalg.norm(self.closest(q) - q, axis=1)

    def _query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(q)
        best = np.full(n, np.inf)
        best_tri = np.zeros(n, np.int64)

        def offer(rows: np.ndarray, tris: np.ndarray) -> None:
            d = self._measure(q, rows, tris)
            order = np.lexsort((tris, d, rows))
            first = order[np.r_[True, rows[order][1:] != rows[order][:-1]]]
            r, d, tr = rows[first], d[first], tris[first]
            better = (d < best[r]) | ((d == best[r]) & (tr < best_tri[r]))
            best[r[better]], best_tri[r[better]] = d[better], tr[better]

        kth = []
        for ids, tree, _ in self._levels:
            k = min(_NEAREST, len(ids))
            dist, j = tree.query(q, k)
            dist, j = dist.reshape(n, k), j.reshape(n, k)
            offer(np.repeat(np.arange(n), k), ids[j.ravel()])
            kth.append(dist[:, -1] if k < len(ids) else np.full(n, np.inf))
        # Exact where every triangle beyond the nearest centroids of each level is farther than
        # the best; the other queries search the ball that could hold a closer one.
        for (ids, tree, reach), last in zip(self._levels, kth):
            radius = np.sqrt(best) + reach * (1 + 1e-9) + 1e-12
            unsure = np.flatnonzero(last < radius)
            if unsure.size:
                found = tree.query_ball_point(q[unsure], radius[unsure])
                count = np.fromiter((len(x) for x in found), np.int64, len(found))
                if count.sum():
                    offer(np.repeat(unsure, count), ids[np.concatenate(found).astype(np.int64)])
        corners = self._v[self._f[best_tri]]
        return closest_on_triangles(q, corners[:, 0], corners[:, 1], corners[:, 2]), best_tri

    def _measure(self, q: np.ndarray, rows: np.ndarray, tris: np.ndarray) -> np.ndarray:
        """Squared distances of the queries ``q[rows]`` to the triangles ``tris``."""
        corners = self._v[self._f[tris]]
        foot = closest_on_triangles(q[rows], corners[:, 0], corners[:, 1], corners[:, 2])
        diff = foot - q[rows]
        return np.einsum("ij,ij->i", diff, diff)


def point_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) float64 exact distance of each of ``points: (N, 3)`` to the nearest triangle of
    the mesh ``vertices (V, 3), faces (F, 3)``."""
    return Surface(vertices, faces).distance(points)


def mean_distance_to_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> float:
    """Mean distance of the (N, 3) points to the mesh surface: the one-sided PM distance."""
    return float(point_to_mesh(points, vertices, faces).mean())
