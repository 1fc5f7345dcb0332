"""The final projection's neighbourhood size, chosen for sparse noise (iMG fine local mapping).

The final projection moves each vertex of R3 onto a weighted quadric of its ``surface_k``
nearest points. Those quadrics weigh about five points for six coefficients, so they follow
clean detail closely, and, on a cloud where a share of the points was moved off a surface the
rest lie on exactly (the paper's sparse noise, delta % of the points), they follow the moved
points too. Wider quadrics (more points, wider Gaussian weights) average the moved points out
but round clean detail. Which one fits is told by leave-one-out errors: a quadric that follows a
few moved points mispredicts its other points when each is left out, while one that interpolates
clean detail predicts them (:meth:`QuadricFits.loo_score`).

The choice is made in two steps. The cloud: when the median over the vertices of the
leave-one-out score ratio of the first wider quadrics to the narrow ones is below ``gate``, the
cloud is taken for sparse noise. Per-vertex choices alone cost the clean shapes, whose
narrow-scale scores are inflated by their high leverage. The vertices: on such a cloud each
vertex takes the scale of lowest score among those scoring below ``margin`` x the narrow one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from img_core.geometry.surface_fits import (
    QuadricFits,
    fit_local_quadrics,
    order_for,
    project_to_local_quadrics,
)

SCORE_POINTS = 12
"""Leave-one-out errors are taken over each vertex's this many nearest points at every scale, so
that the scores compare."""
SCORE_QUANTILE = 0.3
"""Quantile of those errors that scores a fit: low, so that the moved points (which no quadric
predicts) do not decide."""


@dataclass(frozen=True)
class ScaleChoice:
    """Result of :func:`choose_scales`."""

    projected: np.ndarray
    """(n, 3) each query on the quadric of its chosen scale."""
    max_residual: np.ndarray
    """(n,) the narrow quadrics' largest residual (for the crease gate)."""
    ratio: float
    """Median over the queries of the first wider scale's score over the narrow one's."""
    scale: np.ndarray
    """(n,) int index of each query's scale (0: the narrow one)."""
    stderr: np.ndarray | None = None
    """(n,) the narrow quadrics' height standard error at each query, when asked for."""


def _fit(points: np.ndarray, queries: np.ndarray, scale: tuple[int, float | None], robust: int,
         tukey: float) -> QuadricFits:
    return fit_local_quadrics(points, queries, k=scale[0], order=2, robust=robust,
                              bandwidth=scale[1], tukey=tukey)


def choose_scales(
    points: np.ndarray,
    queries: np.ndarray,
    narrow: tuple[int, float | None],
    wider: Sequence[tuple[int, float | None]],
    robust: int,
    tukey: float,
    gate: float,
    margin: float,
    stderr: bool = False,
) -> ScaleChoice:
    """Project ``queries: (n, 3)`` onto quadrics of ``points: (N, 3)`` at the scale each needs.

    ``narrow`` and every ``wider`` entry: (points per quadric, Gaussian bandwidth in units of
    the query's distance to its 6th nearest point or None; see :func:`fit_local_quadrics`).
    ``robust`` and ``tukey``: the fits' Tukey refits. ``gate``: the cloud counts as sparse
    noise when the median score ratio is below it (0: never). ``margin``: a wider scale must
    score below this times the narrow one to be chosen. ``stderr``: also return the narrow
    quadrics' standard errors. Narrow quadrics of fewer than 9 points, which
    :func:`project_to_local_quadrics` fits at a lower order, are never replaced.
    """
    n = len(queries)
    keep = np.zeros(n, np.int64)
    if gate <= 0 or order_for(min(narrow[0], len(points)), 2) < 2:
        onto, resid, *se = project_to_local_quadrics(
            points, queries, narrow[0], robust=robust, bandwidth=narrow[1], residuals=True,
            tukey=tukey, stderr=stderr)
        return ScaleChoice(onto, resid, 1.0, keep, se[0] if se else None)
    base = _fit(points, queries, narrow, robust, tukey)
    choice = ScaleChoice(base.projected, base.max_residual(), 1.0, keep,
                         base.height_stderr() if stderr else None)
    usable = [s for s in wider if s[0] <= len(points)]
    if not usable or n == 0:
        return choice
    score0 = base.loo_score(SCORE_POINTS, SCORE_QUANTILE)
    fits = [_fit(points, queries, usable[0], robust, tukey)]
    first = fits[0].loo_score(SCORE_POINTS, SCORE_QUANTILE)
    # Where both fits predict every point exactly (a clean plane) the two scales tie.
    ratios = np.where(score0 > 0, first / np.maximum(score0, 1e-300),
                      np.where(first > 0, np.inf, 1.0))
    ratio = float(np.median(ratios))
    if not ratio < gate:  # a clean cloud: the other scales are not needed
        return replace(choice, ratio=ratio)
    fits += [_fit(points, queries, scale, robust, tukey) for scale in usable[1:]]
    scores = np.stack([first, *(f.loo_score(SCORE_POINTS, SCORE_QUANTILE) for f in fits[1:])])
    eligible = np.where(scores < margin * score0, scores, np.inf)
    best = np.argmin(eligible, axis=0)
    picked = np.isfinite(eligible[best, np.arange(n)])
    scale = np.where(picked, best + 1, 0)
    stack = np.stack([base.projected, *(f.projected for f in fits)])
    return replace(choice, projected=stack[scale, np.arange(n)], ratio=ratio, scale=scale)
