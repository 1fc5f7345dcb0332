"""Local meshes F_j and local clouds Phi_j of fine local mapping (iMG step 3a, second process).

Each block's points pick a temporary local mesh on R2 (their nearest vertices, plus the vertices
whose nearest point they are), split into connected pieces. Mapped onto the reference sphere R0,
each piece gets the smallest centred ellipse enclosing it in the tangent plane at its mean
direction (azimuthal-equidistant coordinates, so ellipse radii are geodesic angles). The R0
vertices inside the elliptic cylinder form F0_j; their weight is 1 - r (r: elliptic radius, 0 at
the centre, 1 on the boundary). Tiny meshes and meshes with few points are dropped, and vertices
left uncovered join the mesh whose ellipse is nearest to them (weight 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.steps.fine.blocks import Blocks
from img_core.steps.fine.config import FineConfig


@dataclass(frozen=True)
class Ellipses:
    """J elliptic cylinders through the sphere centre, as ellipses in tangent planes."""

    centres: np.ndarray
    """(J, 3) unit axis directions (the temporary meshes' mean directions)."""
    bases: np.ndarray
    """(J, 2, 3) orthonormal tangent bases (rows) of the planes at ``centres``."""
    forms: np.ndarray
    """(J, 2, 2) positive definite: x inside iff x^T A x <= 1, x = angle * tangent direction."""

    def radius(self, directions: np.ndarray) -> np.ndarray:
        """Elliptic radius of unit ``directions: (M, 3)`` in every ellipse: (J, M), inf behind."""
        x, cos = _tangent_coords(directions, self.centres, self.bases)
        r2 = np.einsum("jmi,jik,jmk->jm", x, self.forms, x)
        return np.where(cos > -0.999, np.sqrt(np.maximum(r2, 0.0)), np.inf)

    def semi_axes(self) -> np.ndarray:
        """(J, 2) semi-axes in radians, longest first."""
        ev = np.linalg.eigvalsh(self.forms)
        return 1.0 / np.sqrt(ev)


@dataclass(frozen=True)
class LocalMeshes:
    """J local meshes (vertex sets of the reference mesh) and their local clouds, CSR-packed."""

    vertex_ptr: np.ndarray
    """(J + 1,) int64 offsets into ``vertex_idx`` / ``vertex_weight``."""
    vertex_idx: np.ndarray
    """(Mv,) int64 reference-mesh vertex indices of each local mesh F_j."""
    vertex_weight: np.ndarray
    """(Mv,) float64 w^F_j in [0, 1]: 1 at the ellipse centre, 0 on its boundary."""
    point_ptr: np.ndarray
    """(J + 1,) int64 offsets into ``point_idx`` / ``point_weight``."""
    point_idx: np.ndarray
    """(Mp,) int64 cloud point indices of each local cloud Phi_j."""
    point_weight: np.ndarray
    """(Mp,) float64 weight of each point in Phi_j (that of its nearest vertex, 0 if outside)."""
    ellipses: Ellipses
    """The ellipses that defined the meshes."""

    @property
    def count(self) -> int:
        """Number of local meshes J (the paper's N_F)."""
        return len(self.vertex_ptr) - 1

    def vertices(self, j: int) -> np.ndarray:
        """Vertex indices of F_j: (n_j,) int64."""
        return self.vertex_idx[self.vertex_ptr[j]:self.vertex_ptr[j + 1]]

    def weights(self, j: int) -> np.ndarray:
        """Weights of F_j's vertices: (n_j,) float64."""
        return self.vertex_weight[self.vertex_ptr[j]:self.vertex_ptr[j + 1]]

    def points(self, j: int) -> np.ndarray:
        """Point indices of Phi_j: (m_j,) int64."""
        return self.point_idx[self.point_ptr[j]:self.point_ptr[j + 1]]

    def point_weights(self, j: int) -> np.ndarray:
        """Weights of Phi_j's points: (m_j,) float64."""
        return self.point_weight[self.point_ptr[j]:self.point_ptr[j + 1]]


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-300)


def tangent_basis(centres: np.ndarray) -> np.ndarray:
    """Orthonormal tangent bases (J, 2, 3) of unit ``centres: (J, 3)``."""
    helper = np.where(np.abs(centres[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = _unit(np.cross(centres, helper))
    e2 = np.cross(centres, e1)
    return np.stack([e1, e2], axis=1)


def _tangent_coords(d: np.ndarray, centres: np.ndarray, bases: np.ndarray):
    """Azimuthal-equidistant coordinates (J, M, 2) of unit ``d: (M, 3)``, and cosines (J, M)."""
    cos = np.clip(centres @ d.T, -1.0, 1.0)
    proj = np.einsum("jik,mk->jmi", bases, d)
    sin = np.linalg.norm(proj, axis=-1)
    angle = np.arccos(cos)
    scale = np.where(sin > 1e-12, angle / np.maximum(sin, 1e-12), 1.0)
    return proj * scale[..., None], cos


def enclosing_ellipses(sets: list[np.ndarray], tol: float = 1e-3,
                       max_iter: int = 4000) -> np.ndarray:
    """Minimum-area ellipses centred at the origin containing each ``x: (M_j, 2)``: (J, 2, 2).

    Khachiyan's algorithm, run on all sets at once, on the convex hull of each symmetric set
    {x, -x} (whose minimum-area enclosing ellipse is centred at the origin). Each set must span
    the plane (callers add a small ring). x is inside iff x^T A x <= 1 (up to ``tol``).
    """
    from scipy.spatial import ConvexHull

    hulls = []
    for x in sets:
        q = np.concatenate([x, -x]).astype(np.float64)
        hulls.append(q[ConvexHull(q).vertices])
    h = max(len(q) for q in hulls)
    q = np.stack([np.concatenate([c, np.repeat(c[:1], h - len(c), axis=0)]) for c in hulls])
    u = np.stack([np.r_[np.full(len(c), 1.0 / len(c)), np.zeros(h - len(c))] for c in hulls])
    rows = np.arange(len(q))
    for _ in range(max_iter):
        m = np.einsum("jn,jni,jnk->jik", u, q, q)
        g = np.einsum("jni,jik,jnk->jn", q, np.linalg.inv(m), q)
        k = np.argmax(g, axis=1)
        gk = g[rows, k]
        active = gk > 2.0 * (1.0 + tol)
        if not active.any():
            break
        step = np.where(active, (gk - 2.0) / (2.0 * (gk - 1.0)), 0.0)
        u *= (1.0 - step)[:, None]
        u[rows, k] += step
    m = np.einsum("jn,jni,jnk->jik", u, q, q)
    return np.linalg.inv(m) / 2.0


def fit_ellipses(groups: list[np.ndarray], sphere: np.ndarray, min_axis: float,
                 margin: float) -> Ellipses:
    """Ellipses enclosing the vertex ``groups`` (indices into unit ``sphere: (V, 3)``)."""
    centres = _unit(np.array([sphere[g].mean(axis=0) for g in groups]))
    bases = tangent_basis(centres)
    t = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = 0.5 * min_axis * np.column_stack([np.cos(t), np.sin(t)])
    coords = [_tangent_coords(sphere[g], centres[j:j + 1], bases[j:j + 1])[0][0]
              for j, g in enumerate(groups)]
    forms = enclosing_ellipses([np.concatenate([x, ring]) for x in coords])
    for j, x in enumerate(coords):
        r = np.sqrt(np.einsum("mi,ik,mk->m", x, forms[j], x)).max(initial=0.0)
        a = forms[j] / (r * margin) ** 2 if r > 0 else forms[j]
        ev, vec = np.linalg.eigh(a)
        ev = np.minimum(ev, 1.0 / min_axis**2)
        forms[j] = (vec * ev) @ vec.T
    return Ellipses(centres, bases, forms)


def _components(groups: list[np.ndarray], faces: np.ndarray, n_vertices: int, min_size: int):
    """Connected pieces (in the mesh graph) of each vertex group with >= ``min_size`` vertices."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    out = []
    for g in groups:
        local = np.full(n_vertices, -1, np.int64)
        local[g] = np.arange(len(g))
        keep = (local[e[:, 0]] >= 0) & (local[e[:, 1]] >= 0)
        le = local[e[keep]]
        graph = coo_matrix((np.ones(len(le)), (le[:, 0], le[:, 1])), shape=(len(g), len(g)))
        n, lab = connected_components(graph, directed=False)
        for c in range(n):
            piece = g[lab == c]
            if len(piece) >= min_size:
                out.append(piece)
    return out


def _csr(lists: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    ptr = np.zeros(len(lists) + 1, np.int64)
    ptr[1:] = np.cumsum([len(x) for x in lists])
    flat = np.concatenate(lists) if lists else np.zeros(0)
    return ptr, flat


def build_local_meshes(points: np.ndarray, blocks: Blocks, sphere: np.ndarray, faces: np.ndarray,
                       r2_vertices: np.ndarray, config: FineConfig | None = None) -> LocalMeshes:
    """Local meshes and clouds for ``points: (N, 3)`` on R2 ``r2_vertices: (V, 3)``.

    ``sphere: (V, 3)`` are R0's vertices (directions are used), ``faces: (F, 3)`` the shared
    triangles. Every vertex ends up in at least one local mesh.
    """
    cfg = config or FineConfig()
    p = np.asarray(points, np.float64)
    r2 = np.asarray(r2_vertices, np.float64)
    s = _unit(np.asarray(sphere, np.float64))
    f = np.asarray(faces, np.int64)
    if r2.shape != s.shape or r2.ndim != 2 or r2.shape[1] != 3:
        raise InputError(f"R2 {r2.shape} and R0 {s.shape} vertices must be the same (V, 3)")
    if len(blocks.owner) != len(p):
        raise InputError(f"blocks were made for {len(blocks.owner)} points, got {len(p)}")
    n_v = len(s)
    nn_vertex = cKDTree(r2).query(p)[1]
    nn_point = cKDTree(p).query(r2)[1]
    point_block = np.repeat(np.arange(blocks.count), np.diff(blocks.member_ptr))
    in_block = np.zeros((blocks.count, len(p)), bool)
    in_block[point_block, blocks.member_idx] = True

    min_v = max(3, int(np.ceil(cfg.min_vertices_fraction * n_v)))
    temp = [np.union1d(nn_vertex[blocks.members(k)], np.flatnonzero(in_block[k, nn_point]))
            for k in range(blocks.count)]
    groups = _components(temp, f, n_v, min_v)
    if not groups:
        groups = [np.arange(n_v)]
    edge = np.linalg.norm(s[f[:, 0]] - s[f[:, 1]], axis=1).mean()
    ell = fit_ellipses(groups, s, cfg.min_axis_edges * edge, cfg.ellipse_margin)
    radius = ell.radius(s)
    inside = radius <= 1.0
    keep = inside.sum(axis=1) >= min_v
    keep &= _point_counts(inside, nn_vertex, nn_point) >= cfg.min_points
    if not keep.any():
        keep[np.argmax(inside.sum(axis=1))] = True
    ell = Ellipses(ell.centres[keep], ell.bases[keep], ell.forms[keep])
    radius, inside = radius[keep], inside[keep]
    _dedupe = np.unique(np.packbits(inside, axis=1), axis=0, return_index=True)[1]
    sel = np.sort(_dedupe)
    ell = Ellipses(ell.centres[sel], ell.bases[sel], ell.forms[sel])
    radius, inside = radius[sel], inside[sel]

    weight = np.where(inside, np.clip(1.0 - radius, 0.0, 1.0), 0.0)
    uncovered = np.flatnonzero(~inside.any(axis=0))
    if len(uncovered):
        best = np.argmin(radius[:, uncovered], axis=0)
        inside[best, uncovered] = True

    v_lists, w_lists, p_lists, pw_lists = [], [], [], []
    for j in range(len(inside)):
        vj = np.flatnonzero(inside[j])
        pj = np.union1d(np.flatnonzero(inside[j, nn_vertex]), nn_point[vj])
        v_lists.append(vj)
        w_lists.append(weight[j, vj])
        p_lists.append(pj)
        pw_lists.append(weight[j, nn_vertex[pj]])
    vp, vi = _csr(v_lists)
    pp, pi = _csr(p_lists)
    return LocalMeshes(vp, vi.astype(np.int64), np.concatenate(w_lists), pp, pi.astype(np.int64),
                       np.concatenate(pw_lists), ell)


def _point_counts(inside: np.ndarray, nn_vertex: np.ndarray, nn_point: np.ndarray) -> np.ndarray:
    """Size of each local cloud implied by the vertex sets ``inside: (J, V)``: (J,)."""
    member = inside[:, nn_vertex].copy()
    rows, cols = np.nonzero(inside)
    member[rows, nn_point[cols]] = True
    return member.sum(axis=1)


def local_faces(faces: np.ndarray, vertex_idx: np.ndarray) -> np.ndarray:
    """Triangles of ``faces: (F, 3)`` with all corners in ``vertex_idx``, renumbered: (Fj, 3)."""
    local = np.full(int(faces.max()) + 1, -1, np.int64)
    local[vertex_idx] = np.arange(len(vertex_idx))
    lf = local[faces]
    return lf[np.all(lf >= 0, axis=1)]
