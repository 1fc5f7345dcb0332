"""Reference mesh R0: a geodesic icosphere, its 32 anchors and the coarse local meshes C_i."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from img_core.errors import InputError
from img_core.geometry.mesh_ops import mesh_edges

TAU_A = 0.55
"""Angular radius (rad) of the coarse local meshes around each anchor (the paper's tau_a)."""


@dataclass(frozen=True)
class LocalMeshes:
    """Overlapping local meshes of a reference mesh.

    ``members[i]``: (n_i,) int64 vertex indices of local mesh i (sorted).
    ``weights[i]``: (n_i,) float64 fusion weights of those vertices, in (0, 1].
    ``centres``: (K,) int64 index of each local mesh's centre vertex (the anchors for C_i).
    """

    members: tuple[np.ndarray, ...]
    weights: tuple[np.ndarray, ...]
    centres: np.ndarray

    def __len__(self) -> int:
        return len(self.members)

    def face_ids_of(self, i: int, faces: np.ndarray) -> np.ndarray:
        """(F_i,) ids into ``faces`` of the triangles of local mesh ``i`` (all three vertices in
        it), in the order of :meth:`faces_of`."""
        inside = np.zeros(int(faces.max()) + 1, dtype=bool)
        inside[self.members[i]] = True
        return np.flatnonzero(inside[faces].all(axis=1))

    def faces_of(self, i: int, faces: np.ndarray) -> np.ndarray:
        """(F_i, 3) triangles of local mesh ``i`` re-indexed into its own vertex order."""
        remap = np.full(int(faces.max()) + 1, -1, dtype=np.int64)
        remap[self.members[i]] = np.arange(self.members[i].shape[0])
        return remap[faces[self.face_ids_of(i, faces)]]


@dataclass(frozen=True)
class ReferenceMesh:
    """The mesh every output shares: ``vertices`` (V, 3) inside the unit sphere, ``faces`` (F, 3).

    ``directions``: (V, 3) unit vectors of the vertices (equal to ``vertices`` for an icosphere);
    angles between them stand in for geodesic distances on R0.
    """

    vertices: np.ndarray
    faces: np.ndarray
    directions: np.ndarray
    coarse: LocalMeshes

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def anchors(self) -> np.ndarray:
        """(32,) vertex indices of the anchors: 12 icosahedron corners, then 20 face centres."""
        return self.coarse.centres


def icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """The regular icosahedron with circumscribed radius 1: (12, 3) vertices, (20, 3) faces."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0],
         [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
         [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
         [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    return v, f


def geodesic_icosphere(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Class I geodesic subdivision of frequency ``n`` projected on the unit sphere.

    Returns (10 n^2 + 2, 3) vertices (the 12 icosahedron corners first) and (20 n^2, 3) faces,
    counter-clockwise seen from outside.
    """
    n = int(frequency)
    if n < 1:
        raise InputError(f"icosphere frequency must be >= 1, got {frequency}")
    v0, f0 = icosahedron()
    # Barycentric grid (i, j) with i + j <= n on every face; shared edges are merged below.
    ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = ii + jj <= n
    ii, jj = ii[keep], jj[keep]
    local = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(ii, jj))}
    tris = []
    for a in range(n):
        for b in range(n - a):
            tris.append((local[a, b], local[a + 1, b], local[a, b + 1]))
            if a + b < n - 1:
                tris.append((local[a + 1, b], local[a + 1, b + 1], local[a, b + 1]))
    tris_local = np.asarray(tris, dtype=np.int64)
    g = ii.shape[0]
    wa, wb = ii / n, jj / n
    pts = (
        (1 - wa - wb)[None, :, None] * v0[f0[:, 0]][:, None, :]
        + wa[None, :, None] * v0[f0[:, 1]][:, None, :]
        + wb[None, :, None] * v0[f0[:, 2]][:, None, :]
    ).reshape(-1, 3)
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    # Merge duplicates on shared edges; corners are listed first so that they keep indices 0..11.
    allpts = np.concatenate([v0, pts])
    key = np.round(allpts * 1e9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # unique rows in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0])
    vid = rank[inverse.reshape(-1)]
    vertices = allpts[first[order]]
    faces = (vid[12:].reshape(20, g)[:, tris_local]).reshape(-1, 3)
    return vertices, faces


def frequency_for_vertices(n_vertices: int) -> int:
    """The icosphere frequency n with 10 n^2 + 2 == ``n_vertices``; error when none exists."""
    n = round(((n_vertices - 2) / 10) ** 0.5) if n_vertices > 2 else 0
    if n < 1 or 10 * n * n + 2 != n_vertices:
        lo = max(n, 1)
        raise InputError(
            f"--ref-vertices must be 10*n^2+2 (e.g. {10 * lo * lo + 2} or "
            f"{10 * (lo + 1) ** 2 + 2}), got {n_vertices}"
        )
    return n


def anchor_directions() -> np.ndarray:
    """(32, 3) unit directions: the 12 icosahedron corners, then its 20 face centroids."""
    v, f = icosahedron()
    c = v[f].mean(axis=1)
    return np.concatenate([v, c / np.linalg.norm(c, axis=1, keepdims=True)])


def angles_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) angles in radians between unit vectors ``a`` (A, 3) and ``b`` (B, 3)."""
    return np.arccos(np.clip(a @ b.T, -1.0, 1.0))


def coarse_local_meshes(directions: np.ndarray, tau_a: float = TAU_A) -> LocalMeshes:
    """The 32 local meshes C_i: vertices within angle ``tau_a`` of anchor i, weight 1 - angle/tau_a.

    Raises InputError when some vertex lies in no local mesh (``tau_a`` too small).
    """
    if not 0 < tau_a < np.pi:
        raise InputError(f"tau_a must be in (0, pi), got {tau_a}")
    anchor_ids = np.argmax(directions @ anchor_directions().T, axis=0)  # closest vertex per ray
    ang = angles_between(directions[anchor_ids], directions)  # (32, V)
    inside = ang < tau_a
    uncovered = ~inside.any(axis=0)
    if uncovered.any():
        raise InputError(
            f"tau_a={tau_a} leaves {int(uncovered.sum())} reference vertices outside every local "
            "mesh; use a larger tau_a"
        )
    members = tuple(np.flatnonzero(row) for row in inside)
    weights = tuple(1.0 - ang[i, m] / tau_a for i, m in enumerate(members))
    return LocalMeshes(members=members, weights=weights, centres=anchor_ids.astype(np.int64))


def icosphere_reference(n_vertices: int = 2562, tau_a: float = TAU_A) -> ReferenceMesh:
    """The paper's reference mesh with ``n_vertices`` = 10 n^2 + 2 vertices."""
    v, f = geodesic_icosphere(frequency_for_vertices(n_vertices))
    return ReferenceMesh(vertices=v, faces=f, directions=v, coarse=coarse_local_meshes(v, tau_a))


def mesh_reference(vertices: np.ndarray, faces: np.ndarray, tau_a: float = TAU_A) -> ReferenceMesh:
    """A user-supplied genus-0 reference mesh, centred and scaled into the unit sphere.

    The mesh must be star-shaped about its centroid (each vertex direction seen once), since
    angles between vertex directions stand in for geodesic distances.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    _check_mesh(v, f)
    euler = v.shape[0] - _edge_count(f) + f.shape[0]
    if euler != 2:
        raise InputError(f"reference mesh must be a closed genus-0 surface (Euler 2), got {euler}")
    v = v - v.mean(axis=0)
    r = np.linalg.norm(v, axis=1)
    if r.min() <= 1e-9 * r.max():
        raise InputError("reference mesh has a vertex at its centroid; it must be star-shaped")
    v = v / r.max()
    d = v / r[:, None] * r.max()
    return ReferenceMesh(vertices=v, faces=f, directions=d, coarse=coarse_local_meshes(d, tau_a))


def _edge_count(faces: np.ndarray) -> int:
    return int(mesh_edges(faces).shape[0])


def _check_mesh(v: np.ndarray, f: np.ndarray) -> None:
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise InputError(f"reference vertices must be (V>=4, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
        raise InputError(f"reference faces must be (F>=4, 3), got {f.shape}")
    if not np.isfinite(v).all():
        raise InputError("reference vertices contain NaN or inf")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InputError("reference faces index vertices that do not exist")
