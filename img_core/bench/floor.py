"""Accuracy floors of the benchmark: how close a smooth surface built from the input points can get.

The PM distance of a reconstruction mixes two errors: how far the mesh is from the best surface
the input points allow, and how far that surface is from the ground truth. This module measures
the second, so the benchmark tables can say which part of a gap to the paper is ours to close.

Each floor keeps the ground truth's own connectivity (its triangles split in four, ``subdivisions``
times, so no web, fold or missing part can count against it) and moves every vertex onto the
surface that fine mapping's final projection makes of a point set: weighted local quadrics with
the :class:`~img_core.steps.fine.config.FineConfig` settings.
Measured from the 2,500 input points, that
is the floor of a mesh that follows the fine stage's surface; from all of the truth's vertices, the
floor of the surface model itself. Loop subdivision of the truth shows what any smooth surface
through (near) the truth's vertices pays on a faceted truth.

Not a bound in the strict sense: a mesh can beat it where its vertices sit off that surface in a
lucky direction (for example on a faceted truth, between the quadrics and the facets).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from img_core.geometry import metrics
from img_core.geometry.mesh_ops import mesh_edges
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.finish import quadric_targets


@dataclass(frozen=True)
class Floor:
    """Floors of one benchmark shape, PM distances in the truth's units."""

    truth_vertices: int
    truth_edge: float
    """Median edge length of the ground truth."""
    from_points: metrics.PMDistance
    """The truth's subdivided mesh moved onto the quadric surface of the input points."""
    from_truth: metrics.PMDistance
    """The same from every vertex of the truth."""
    loop: float
    """PM distance of the truth's Loop subdivision (a smooth surface near its vertices)."""


def subdivide(vertices: np.ndarray, faces: np.ndarray, times: int,
              loop: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3), (F, 3) split ``times`` times into four triangles per triangle: at edge midpoints,
    or by Loop's smoothing rule (``loop``)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    if times > 0:
        mesh = mesh.subdivide_loop(times) if loop else mesh.subdivide_midpoint(times)
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)


def surface_floor(points: np.ndarray, truth_vertices: np.ndarray, truth_faces: np.ndarray,
                  cfg: FineConfig | None = None, subdivisions: int = 2) -> metrics.PMDistance:
    """PM distance to the truth of its ``subdivisions``-times split mesh moved onto the quadric
    surface of ``points`` (N, 3)."""
    cfg = cfg or FineConfig()
    v, f = subdivide(truth_vertices, truth_faces, subdivisions)
    on = quadric_targets(points, v, cfg, final=True)  # as fine mapping's final projection
    return metrics.pm_distance(on, f, truth_vertices, truth_faces)


def floors(points: np.ndarray, truth_vertices: np.ndarray, truth_faces: np.ndarray,
           cfg: FineConfig | None = None, subdivisions: int = 2) -> Floor:
    """Every floor of one shape (input ``points`` (N, 3) and its ground truth)."""
    tv = np.asarray(truth_vertices, np.float64)
    tf = np.asarray(truth_faces, np.int64)
    edges = np.linalg.norm(np.diff(tv[mesh_edges(tf)], axis=1)[:, 0], axis=1)
    lv, lf = subdivide(tv, tf, subdivisions, loop=True)
    return Floor(
        truth_vertices=len(tv),
        truth_edge=float(np.median(edges)),
        from_points=surface_floor(points, tv, tf, cfg, subdivisions),
        from_truth=surface_floor(tv, tv, tf, cfg, subdivisions),
        loop=float(metrics.pm_distance(lv, lf, tv, tf).value),
    )
