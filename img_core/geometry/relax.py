"""Tangential relaxation: evens out the vertex layout that a step's fit left bunched or folded,
keeping the surface where it is.

Each local MLP of coarse mapping fits its fixed correspondences point by point. The part of
that fit across the surface (which sample went to which point) is scatter: it moves no vertex
closer to the object, but on a fine mesh it bunches vertices and folds triangles (hundreds of
self-intersecting pairs on the box at 36,002 vertices). The relaxation smooths the tangential
part of each vertex's displacement from the step's input mesh ``rest`` over the edge graph
(uniform Laplacian), then puts the vertex back on the step's output surface (closest point), so
only the layout changes, not the shape.

Relative to ``rest`` and not to a uniform layout: a mesh stretched over a part the cloud lacks
(the bunny's deep concavity) keeps its few vertices there instead of drawing more onto the web.
Where the coarse fit's moves across the surface are signal (into a concavity) the relaxation
undoes some of them, so it runs few iterations (``CoarseConfig.relax_iterations``). The
measurements: docs/benchmark-history.md.
"""

from __future__ import annotations

import numpy as np

from img_core.errors import InputError
from img_core.geometry.closest import Surface
from img_core.geometry.mesh_ops import graph_laplacian, vertex_normals


def relax_tangential(
    vertices: np.ndarray,
    faces: np.ndarray,
    rest: np.ndarray,
    iterations: int,
    step: float = 0.5,
) -> np.ndarray:
    """Relax ``vertices: (V, 3)`` along their surface; ``rest: (V, 3)`` is the layout to keep.

    Each iteration moves every vertex by ``step`` times the tangential part (to its current
    vertex normal) of the mean displacement of its neighbours minus its own, then onto the
    closest point of the surface ``(vertices, faces)`` given. Returns a new (V, 3) array.
    """
    v = np.asarray(vertices, np.float64)
    rest = np.asarray(rest, np.float64)
    if rest.shape != v.shape:
        raise InputError(f"rest has shape {rest.shape}, vertices {v.shape}")
    if not 0 < step <= 1:
        raise InputError(f"relaxation step must be in (0, 1], got {step}")
    if iterations <= 0:
        return v.copy()
    faces = np.asarray(faces, np.int64)
    lap = graph_laplacian(faces, v.shape[0])
    degree = np.maximum(lap.diagonal(), 1.0)[:, None]
    surface = Surface(v, faces)
    out = v.copy()
    for _ in range(iterations):
        move = -(lap @ (out - rest)) / degree  # neighbours' mean displacement minus own
        n = vertex_normals(out, faces)
        move -= np.sum(move * n, axis=1, keepdims=True) * n
        out = surface.closest(out + step * move)
    return out
