"""Joint refinement of all views against each other: multi-view point-to-plane least squares.

Neighbour ICP leaves every view a little wrong and the errors add up around the revolution.
Here each round pairs points of every view with the nearest point of any *other* view (all
overlaps, not only neighbours) and solves one sparse linearised least-squares problem for
all views at once; view 0 stays put. Two models:

* ``turn``: the camera is fixed, the object only turns about the turntable axis; unknowns are
  each view's turn and the axis's two in-plane coordinates.
* ``rigid``: each view moves freely (recorded poses); six unknowns per view.
"""

from __future__ import annotations

import itertools

import numpy as np

from capture.fusion.config import FusionConfig
from capture.fusion.register import ViewCloud, sample_rows
from capture.fusion.turntable import Plane, rotation_about_axis

_QUERIES = 500
"""Points per view that look for a partner in the other views, each round."""
_NEIGHBOURS = 6
"""Candidates examined per query point for the nearest point of another view."""


def _rodrigues(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by the rotation vector ``omega`` (3,) (radians)."""
    angle = float(np.linalg.norm(omega))
    if angle < 1e-12:
        return np.eye(3)
    k = omega / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * (kx @ kx)


def _pairs(placed: list[tuple[np.ndarray, np.ndarray]], distance: float):
    """Nearest point of another view for a sample of each view's points, within ``distance``.

    Pairs whose normals disagree by more than 45 degrees (two sides of a thin part) are
    dropped. Returns (p, q, n, i, j): source points, partner points, their mean normals
    (K, 3) and the views (K,) they belong to.
    """
    from scipy.spatial import cKDTree

    pts = np.concatenate([p for p, _ in placed])
    nrm = np.concatenate([n for _, n in placed])
    labels = np.concatenate([np.full(len(p), k) for k, (p, _) in enumerate(placed)])
    starts = np.cumsum([0] + [len(p) for p, _ in placed])
    q_idx = np.concatenate(
        [
            sample_rows(np.arange(a, b)[:, None], _QUERIES)[:, 0]
            for a, b in itertools.pairwise(starts)
        ]
    )
    _, nb = cKDTree(pts).query(pts[q_idx], k=_NEIGHBOURS, distance_upper_bound=distance)
    found = nb < len(pts)
    other = found & (labels[np.where(found, nb, 0)] != labels[q_idx, None])
    has = other.any(axis=1)
    src = q_idx[has]
    dst = nb[has, np.argmax(other[has], axis=1)]
    agree = np.einsum("ki,ki->k", nrm[src], nrm[dst]) > np.cos(np.radians(45.0))
    src, dst = src[agree], dst[agree]
    n = nrm[src] + nrm[dst]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return pts[src], pts[dst], n, labels[src], labels[dst]


def _distance(config: FusionConfig, round_: int) -> float:
    """Pairing distance of a round: wide for the first two (a coarse start), then the ICP one."""
    return config.icp_distance * (2.5 if round_ <= 2 else 1.0)


def _solve(
    rows,
    cols,
    vals,
    r0: np.ndarray,
    n_unknowns: int,
    prior: np.ndarray | None = None,
    offset: np.ndarray | None = None,
) -> np.ndarray:
    """Robust Gauss-Newton step: minimise sum w (r0 + J x)^2 + sum prior (offset + x)^2.

    J is given as COO triplets (rows, cols, vals). ``w`` is 1 / s^2 for residuals within
    3 s, with s their robust spread (1.4826 MAD), and 0 beyond (gross mismatches).
    ``prior``: (n_unknowns,) precisions pulling the accumulated change ``offset`` (+ this
    step) back to zero; None adds only a tiny damping.
    """
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    scale = max(1.4826 * float(np.median(np.abs(r0))), 1e-5)
    w = np.where(np.abs(r0) < 3.0 * scale, 1.0 / scale**2, 0.0)
    jac = sparse.csr_matrix((vals, (rows, cols)), shape=(len(r0), n_unknowns))
    jw = sparse.diags(w) @ jac
    lhs = (jac.T @ jw).tocsc()
    rhs = -(jw.T @ r0)
    if prior is None:
        prior = np.full(n_unknowns, 1e-6 * max(float(lhs.diagonal().mean()), 1e-12))
        offset = np.zeros(n_unknowns)
    lhs = lhs + sparse.diags(prior, format="csc")
    rhs = rhs - prior * offset
    return np.atleast_1d(spsolve(lhs, rhs))


def refine_turns(
    views: list[ViewCloud],
    turns: np.ndarray,
    plane: Plane,
    centre: np.ndarray,
    config: FusionConfig,
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Refine the views' turns (degrees, (N,)) about the axis and the axis point (3,) jointly.

    Returns the new turns, the new axis point and figures (rounds, last largest turn update).
    """
    n_views = len(views)
    a = plane.normal
    u, v = plane.basis()
    turns = np.asarray(turns, dtype=np.float64).copy()
    centre = np.asarray(centre, dtype=np.float64).copy()
    last, rounds = 0.0, 0
    for rounds in range(1, config.refine_iterations + 1):
        mats = [rotation_about_axis(centre, a, float(t)) for t in turns]
        placed = [
            (w.reg_points @ m[:3, :3].T + m[:3, 3], w.reg_normals @ m[:3, :3].T)
            for w, m in zip(views, mats)
        ]
        p, q, n, i, j = _pairs(placed, _distance(config, rounds))
        if len(p) < 10:
            break
        k = np.arange(len(p))
        # d(point)/d(turn) = a x (x - c); d(point)/d(c) = (I - R) on the plane's basis.
        gp = np.cross(p - centre, n) @ a
        gq = np.cross(q - centre, n) @ a
        rot = np.stack([m[:3, :3] for m in mats])
        dr = rot[j] - rot[i]
        gu = np.einsum("ki,kij,j->k", n, dr, u)
        gv = np.einsum("ki,kij,j->k", n, dr, v)
        mi, mj = i > 0, j > 0
        c0 = n_views - 1
        rows = np.concatenate([k[mi], k[mj], k, k])
        cols = np.concatenate([i[mi] - 1, j[mj] - 1, np.full(len(k), c0), np.full(len(k), c0 + 1)])
        vals = np.concatenate([gp[mi], -gq[mj], gu, gv])
        step = _solve(rows, cols, vals, np.einsum("ki,ki->k", n, p - q), n_views + 1)
        turns[1:] += np.degrees(step[:c0])
        centre = centre + step[c0] * u + step[c0 + 1] * v
        last = float(np.degrees(np.max(np.abs(step[:c0])))) if c0 else 0.0
        if last < 1e-3 and rounds > 2:
            break
    return turns, centre, {"refine_rounds": rounds, "refine_last_step_deg": last}


def refine_rigid(
    views: list[ViewCloud],
    transforms: list[np.ndarray],
    centre: np.ndarray,
    config: FusionConfig,
) -> tuple[list[np.ndarray], dict[str, float]]:
    """Refine every view's (4, 4) transform (view 0 fixed) with six unknowns per view.

    Rotations are parametrised about ``centre`` (3,), the object's middle, so that rotation
    and translation unknowns are of similar scale; ``config.pose_prior_deg`` / ``_m`` say how
    far the starting transforms are trusted. Returns the transforms and figures.
    """
    n_views = len(views)
    transforms = [np.asarray(t, dtype=np.float64).copy() for t in transforms]
    # The recorded poses are evidence too: a prior holds each view near its start, mostly
    # where the overlaps cannot tell (an object sliding over itself, like a sphere).
    per_view = np.array([1.0 / np.radians(config.pose_prior_deg) ** 2] * 3
                        + [1.0 / config.pose_prior_m**2] * 3)  # fmt: skip
    prior = np.tile(per_view, n_views - 1)
    moved = np.zeros(6 * (n_views - 1))
    last, rounds = 0.0, 0
    for rounds in range(1, config.refine_iterations + 1):
        placed = [
            (w.reg_points @ t[:3, :3].T + t[:3, 3], w.reg_normals @ t[:3, :3].T)
            for w, t in zip(views, transforms)
        ]
        p, q, n, i, j = _pairs(placed, _distance(config, rounds))
        if len(p) < 10:
            break
        k = np.arange(len(p))
        jp = np.concatenate([np.cross(p - centre, n), n], axis=1)  # (K, 6) for view i
        jq = -np.concatenate([np.cross(q - centre, n), n], axis=1)  # for view j
        mi, mj = i > 0, j > 0
        six = np.arange(6)
        rows = np.concatenate([np.repeat(k[mi], 6), np.repeat(k[mj], 6)])
        cols = np.concatenate(
            [((i[mi] - 1)[:, None] * 6 + six).ravel(), ((j[mj] - 1)[:, None] * 6 + six).ravel()]
        )
        vals = np.concatenate([jp[mi].ravel(), jq[mj].ravel()])
        r0 = np.einsum("ki,ki->k", n, p - q)
        step = _solve(rows, cols, vals, r0, 6 * (n_views - 1), prior, moved)
        moved += step
        step = step.reshape(-1, 6)
        for view, (omega, shift) in enumerate(zip(step[:, :3], step[:, 3:]), start=1):
            delta = np.eye(4)
            delta[:3, :3] = _rodrigues(omega)
            delta[:3, 3] = centre - delta[:3, :3] @ centre + shift
            transforms[view] = delta @ transforms[view]
        last = float(np.degrees(np.max(np.linalg.norm(step[:, :3], axis=1)))) if len(step) else 0.0
        if last < 1e-3 and rounds > 2:
            break
    return transforms, {"refine_rounds": rounds, "refine_last_step_deg": last}
