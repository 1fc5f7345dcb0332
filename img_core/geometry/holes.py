"""Holes in the cloud: flat gaps that no point supports are filled from the mesh around them.

A turntable scan has no points where the object stood on the table. The mapping steps only see
points, so there the mesh goes wherever its neighbours drag it: balanced Sinkhorn matching pulls
the sphere's samples onto the hole's rim and the few triangles left spanning it sag into the
object (on the authors' iPhone box scan the fine mesh dented by centimetres into the cube).

A hole is a connected set of triangles whose centroids lie farther than ``support`` median point
spacings from every point. It is filled only when it looks like what a table leaves: wide
(``min_size``: not a gap between neighbouring points), flat, and dented (the mesh sags into the
object there). Width and flatness are judged on its rim, the supported vertices of its
triangles. The vertices in a filled hole that no point supports are replaced by the harmonic
interpolation of all the others (the uniform graph Laplacian is zero at the unknowns), the
flattest surface spanning the rim; it measured closer than the biharmonic one.

Left alone: a mesh bridging a concavity of the object (its rim is not flat), and a hole the mesh
bulges out of (a missing cap of a round object, whose rim is flat too), where the mapping's
surface continues the curvature around it. Measurements: docs/benchmark-history.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.geometry.mesh_ops import graph_laplacian

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HoleConfig:
    """Options of the hole fill applied after every mapping step."""

    enabled: bool = True
    """False: leave the mesh in holes where the mapping put it (the paper's behaviour)."""
    support: float = 1.5
    """A vertex (or triangle centroid) is supported when a point lies within this many median
    point spacings. On a well-fitted surface every vertex is within about one spacing of a point
    (the points' covering radius), so 1.5 leaves fitted regions alone."""
    min_size: float = 3.0
    """Holes whose rims spread less than this many spacings (largest principal standard
    deviation) are gaps between points, not missing parts, and are left alone: the box scan's
    bottom hole spreads 12 spacings, the other gaps of the box scan and the bunny 1.0-2.2."""
    flatness: float = 0.15
    """Holes are filled only when the smallest over the largest standard deviation of their rim's
    vertices (principal axes) is below this: 0.04 for the box scan's bottom, 0.21-0.25 for the
    webs of the clean bunny's mesh."""
    free_radius: float = 0.5
    """In a filled hole, the vertices of its triangles and their neighbours are filled too when
    no point lies within this many spacings (the unsupported ones always are): the mesh around
    a hole sags with it while points still lie within ``support``."""


@dataclass(frozen=True)
class FillResult:
    """``vertices`` (V, 3) after the fill, the ids of the vertices filled in, holes filled."""

    vertices: np.ndarray
    filled: np.ndarray
    holes: int
    hole_faces: np.ndarray
    """(F,) bool: the triangles of the filled holes (the next step samples none of them)."""


def unsupported(x: np.ndarray, tree: cKDTree, radius: float) -> np.ndarray:
    """(M,) bool: positions ``x: (M, 3)`` with no point of ``tree`` within ``radius``."""
    d, _ = tree.query(x, distance_upper_bound=radius)
    return ~np.isfinite(d)


def find_holes(vertices: np.ndarray, faces: np.ndarray, tree: cKDTree,
               radius: float) -> list[np.ndarray]:
    """Triangle ids of each hole: connected (by a shared vertex) triangles ``faces: (F, 3)``
    whose centroids have no point of ``tree`` within ``radius``."""
    bad = np.flatnonzero(unsupported(vertices[faces].mean(axis=1), tree, radius))
    if bad.size == 0:
        return []
    rows = np.repeat(np.arange(bad.size), 3)
    inc = sp.csr_matrix((np.ones(rows.size), (rows, faces[bad].ravel())),
                        shape=(bad.size, vertices.shape[0]))
    _, label = connected_components((inc @ inc.T) > 0, directed=False)
    return [bad[label == c] for c in range(label.max() + 1)]


def principal_axes(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Standard deviations (3,) of ``x: (M, 3)`` along its principal axes, largest first, and
    the axes as rows (3, 3)."""
    if x.shape[0] < 3:
        return np.zeros(3), np.eye(3)
    _, sv, vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    return sv / np.sqrt(x.shape[0]), vt


def flatness(x: np.ndarray) -> float:
    """Smallest over largest principal standard deviation of ``x: (M, 3)`` (0: on a plane)."""
    sd, _ = principal_axes(x)
    return float(sd[2] / sd[0]) if sd[0] > 0 else 0.0


def is_table_hole(rim: np.ndarray, sag: np.ndarray, centre: np.ndarray, spacing: float,
                  config: HoleConfig) -> bool:
    """Whether a hole is a missing flat part the mesh dents into: its rim (the supported vertices
    of its triangles, ``rim: (M, 3)``) is wide and near a plane, and its unsupported vertices
    ``sag: (K, 3)`` lie, on average, on the inner side of that plane (towards ``centre``, the
    mesh's centroid). A hole the mesh bulges out of (a missing cap of a round object) keeps the
    mapping's surface, which continues the curvature around it."""
    sd, axes = principal_axes(rim)
    if not (sd[0] >= config.min_size * spacing and sd[2] < config.flatness * sd[0]):
        return False
    middle = rim.mean(axis=0)
    outward = axes[2] if axes[2] @ (middle - centre) >= 0 else -axes[2]
    return bool(((sag - middle) @ outward).mean() < 0)


def harmonic_fill(vertices: np.ndarray, faces: np.ndarray, free: np.ndarray) -> np.ndarray:
    """``vertices`` with the ``free`` ones ((V,) bool) moved to the harmonic fill of the rest.

    Free vertices in a connected part of the mesh with no fixed vertex keep their positions (the
    problem has no boundary there).
    """
    v = np.asarray(vertices, np.float64)
    free = np.asarray(free, bool)
    if free.shape != (v.shape[0],):
        raise InputError(f"free mask must have one entry per vertex, got {free.shape}")
    out = v.copy()
    if not free.any() or free.all():
        return out
    lap = graph_laplacian(np.asarray(faces, np.int64), v.shape[0])
    # Only free vertices whose component (of the free subgraph plus its rim) reaches a fixed one.
    n_comp, label = connected_components(lap[free][:, free] != 0, directed=False)
    touches = np.zeros(n_comp, bool)
    rim = (lap[free][:, ~free] != 0).sum(axis=1).A1 > 0
    touches[label[rim]] = True
    solve = np.flatnonzero(free)[touches[label]]
    if solve.size == 0:
        return out
    fixed = np.setdiff1d(np.arange(v.shape[0]), solve)
    a = lap[solve][:, solve].tocsc()
    b = -(lap[solve][:, fixed] @ v[fixed])
    out[solve] = np.asarray(spsolve(a, b)).reshape(-1, 3)
    return out


def fill_holes(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
               spacing: float, config: HoleConfig) -> FillResult:
    """Fill the flat holes of a mesh (V, 3) where no point of ``points: (N, 3)`` is near.

    ``spacing``: the cloud's median nearest-neighbour distance (same units as the points).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    in_hole = np.zeros(f.shape[0], bool)
    if not config.enabled:
        return FillResult(v.copy(), np.zeros(0, np.int64), 0, in_hole)
    if not config.support > 0:
        raise InputError(f"hole support radius must be > 0 spacings, got {config.support}")
    if not config.free_radius >= 0:
        raise InputError(f"hole free_radius must be >= 0 spacings, got {config.free_radius}")
    tree = cKDTree(points)
    radius = config.support * spacing
    holes, free, centre = 0, np.zeros(v.shape[0], bool), v.mean(axis=0)
    adjacency, loose = None, None
    for hole in find_holes(v, f, tree, radius):
        h = np.unique(f[hole])
        lone = unsupported(v[h], tree, radius)
        if lone.any() and is_table_hole(v[h[~lone]], v[h[lone]], centre, spacing, config):
            if adjacency is None:
                adjacency = graph_laplacian(f, v.shape[0]) != 0  # edges and the diagonal
                loose = unsupported(v, tree, config.free_radius * spacing)
            near = np.zeros(v.shape[0], bool)
            near[h] = True
            near = np.asarray(adjacency @ near).ravel()  # the hole's vertices and one ring
            holes += 1
            free[h[lone]] = True
            free |= near & loose
            in_hole[hole] = True
    ids = np.flatnonzero(free)
    if ids.size == 0:
        return FillResult(v.copy(), ids, 0, in_hole)
    # A filled hole has a rim of supported vertices, so ``free`` is never all of them.
    log.info("hole fill: %d flat hole(s), %d of %d vertices had no point within %.3g",
             holes, ids.size, len(v), radius)
    return FillResult(harmonic_fill(v, f, free), ids, holes, in_hole)
