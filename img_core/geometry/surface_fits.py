"""Polynomial height surfaces w = f(u, v) fitted to small point sets (iMG fine local mapping).

A fit lives in a frame (origin, three orthonormal axes): ``"pca"`` uses the points' principal axes
with the height along the least-variance one, ``"world"`` uses x, y -> z as in the paper. The
fitting error is the largest height residual, the paper's E.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from img_core.errors import InputError


def n_coefficients(order: int) -> int:
    """Number of monomials u^i v^j with i + j <= order (21 for order 5)."""
    return (order + 1) * (order + 2) // 2


def order_for(n_points: int, order: int) -> int:
    """Highest order <= ``order`` whose fit is over-determined 1.5 times; 0 if none (too few).

    Fewer points than coefficients would make least squares interpolate them and report E = 0;
    lowering the order keeps E meaningful for small blocks.
    """
    for d in range(order, 0, -1):
        if 1.5 * n_coefficients(d) <= n_points:
            return d
    return 0


def _exponents(order: int) -> np.ndarray:
    return np.array([(i - j, j) for i in range(order + 1) for j in range(i + 1)], dtype=np.int64)


def design_matrix(uv: np.ndarray, order: int) -> np.ndarray:
    """Monomials of ``uv: (..., 2)`` up to ``order``: (..., n_coefficients(order))."""
    e = _exponents(order)
    return uv[..., None, 0] ** e[:, 0] * uv[..., None, 1] ** e[:, 1]


@dataclass(frozen=True)
class SurfaceFit:
    """A fitted height surface; ``axes`` rows are (u, v, w) directions in world coordinates."""

    origin: np.ndarray
    """(3,) float64 frame origin (the points' mean)."""
    axes: np.ndarray
    """(3, 3) float64 orthonormal rows u, v, w."""
    scale: float
    """u and v are divided by this before the polynomial (conditioning)."""
    order: int
    """Polynomial order actually used (0: the constant mean height)."""
    coeffs: np.ndarray
    """(n_coefficients(order),) float64."""

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World ``points: (N, 3)`` -> frame coordinates (N, 3) = (u, v, w)."""
        return (np.asarray(points, np.float64) - self.origin) @ self.axes.T

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """Frame coordinates ``local: (N, 3)`` -> world (N, 3)."""
        return np.asarray(local, np.float64) @ self.axes + self.origin

    def height(self, uv: np.ndarray) -> np.ndarray:
        """Surface height at frame coordinates ``uv: (N, 2)``: (N,)."""
        return design_matrix(np.asarray(uv, np.float64) / self.scale, self.order) @ self.coeffs

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """Height residual |w - f(u, v)| of world ``points: (N, 3)``: (N,)."""
        local = self.to_local(points)
        return np.abs(local[:, 2] - self.height(local[:, :2]))


def _least_squares(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin |a x - b| by normal equations (u, v are scaled to [-1, 1], so they are well
    conditioned, and this is ~10x faster than an SVD for the thousands of block fits)."""
    ata = a.T @ a
    ata[np.diag_indices_from(ata)] += 1e-12 * np.trace(ata) + 1e-300
    try:
        return np.linalg.solve(ata, a.T @ b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def _frame(points: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
    origin = points.mean(axis=0)
    if frame == "world":
        return origin, np.eye(3)
    if frame != "pca":
        raise InputError(f"surface frame must be 'pca' or 'world', got {frame!r}")
    if len(points) < 3:
        return origin, np.eye(3)
    _, _, vt = np.linalg.svd(points - origin, full_matrices=False)
    axes = vt if vt.shape[0] == 3 else np.eye(3)
    if np.linalg.det(axes) < 0:
        axes = axes * np.array([[1.0], [1.0], [-1.0]])
    return origin, axes


def fit_surface(points: np.ndarray, order: int = 5, frame: str = "pca") -> SurfaceFit:
    """Least-squares height surface of ``points: (N, 3)``, N >= 1, order lowered for small N."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise InputError(f"surface points must be a non-empty (N, 3) array, got {p.shape}")
    origin, axes = _frame(p, frame)
    local = (p - origin) @ axes.T
    scale = float(np.abs(local[:, :2]).max()) or 1.0
    d = order_for(len(p), order)
    a = design_matrix(local[:, :2] / scale, d)
    coeffs = _least_squares(a, local[:, 2])
    return SurfaceFit(origin, axes, scale, d, coeffs)


def fitting_error(points: np.ndarray, order: int = 5, frame: str = "pca",
                  min_points: int = 6) -> float:
    """The paper's E: largest height residual of ``points: (N, 3)`` to their fitted surface.

    Sets with fewer than ``min_points`` points are too small to judge and get E = 0.
    """
    if len(points) < max(min_points, 1):
        return 0.0
    return float(fit_surface(points, order, frame).residuals(points).max())


def sample_surface(fit: SurfaceFit, points: np.ndarray, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``n`` random points on ``fit`` over the footprint of ``points: (M, 3)``: (n, 3) world.

    Candidates are drawn uniformly in the points' (u, v) bounding rectangle and the ``n`` closest
    (in u, v) to a point are kept, so the surface is not extrapolated over holes or corners.
    """
    from scipy.spatial import cKDTree

    local = fit.to_local(points)
    lo, hi = local[:, :2].min(axis=0), local[:, :2].max(axis=0)
    uv = rng.uniform(lo, hi, size=(4 * n + 16, 2))
    d, _ = cKDTree(local[:, :2]).query(uv)
    uv = uv[np.argsort(d, kind="stable")[:n]]
    w = fit.height(uv)
    lo_w, hi_w = local[:, 2].min(), local[:, 2].max()
    margin = 0.5 * (hi_w - lo_w) + 1e-12
    w = np.clip(w, lo_w - margin, hi_w + margin)
    return fit.to_world(np.column_stack([uv, w]))


@dataclass(frozen=True)
class QuadricFits:
    """Weighted local quadrics of a batch of queries (:func:`fit_local_quadrics`)."""

    projected: np.ndarray
    """(n, 3) world: each query moved along its fit's height axis onto the fit."""
    design: np.ndarray
    """(n, k, c) monomials of each fit's k points (nearest first)."""
    weights: np.ndarray
    """(n, k) final weights of the points (Gaussian x Tukey)."""
    normal: np.ndarray
    """(n, c, c) A^T W A as solved."""
    query_design: np.ndarray
    """(n, c) monomials of the queries."""
    residuals: np.ndarray
    """(n, k) signed height residuals of the points."""

    def max_residual(self) -> np.ndarray:
        """(n,) the largest |residual| of each fit over its k points (a crease or a corner in
        the neighbourhood, which no quadric follows, shows up there)."""
        return np.abs(self.residuals).max(axis=1)

    def height_stderr(self) -> np.ndarray:
        """(n,) standard error of each fitted height at its query (:func:`_height_stderr`)."""
        return _height_stderr(self.design, self.weights, self.normal, self.query_design,
                              self.residuals)

    def loo_score(self, m: int, quantile: float) -> np.ndarray:
        """(n,) the ``quantile`` of the leave-one-out height errors of each fit's ``m`` nearest
        points: |r_i| / (1 - h_i), h_i = w_i a_i^T (A^T W A)^-1 a_i the point's leverage
        (clipped at 0.98). A fit that follows a few moved points mispredicts its other points
        when each is left out; one that interpolates clean detail predicts them."""
        m = min(m, self.design.shape[1])
        am = self.design[:, :m]
        inv = np.linalg.inv(self.normal)
        lev = self.weights[:, :m] * np.einsum("nkc,ncd,nkd->nk", am, inv, am)
        loo = np.abs(self.residuals[:, :m]) / np.clip(1.0 - lev, 0.02, None)
        return np.quantile(loo, quantile, axis=1)


def fit_local_quadrics(points: np.ndarray, queries: np.ndarray, k: int = 12, order: int = 2,
                       robust: int = 0, bandwidth: float | None = None,
                       tukey: float = 4.685) -> QuadricFits:
    """Per query: the k nearest ``points``' (weighted) principal frame, height along the
    least-variance axis, a least-squares polynomial of ``order`` in (u, v) over them, and the
    query moved along the height axis onto it at its own (u, v).

    ``bandwidth`` (None: uniform weights) weighs each point by exp(-(d / h)^2), d its distance
    to the query and h = ``bandwidth`` x the query's distance to its 6th nearest point, in the
    frame and in the fit (a moving-least-squares surface): the fit then follows the points next
    to the query instead of averaging its whole neighbourhood. ``robust`` > 0 refits that many
    times with Tukey biweights of the residuals (scale: 1.4826 x their median absolute value,
    c = ``tukey``), so outlying points stop pulling the surface. All queries are solved together
    (batched normal equations), so this is fast for tens of thousands of queries. Needs
    ``order`` >= 1 and k >= 1.5 x its coefficient count (:func:`order_for`)."""
    p = np.asarray(points, np.float64)
    q = np.asarray(queries, np.float64)
    k = min(k, len(p))
    if order < 1 or order_for(k, order) != order:
        raise InputError(f"{k} points cannot fit local polynomials of order {order}")
    from scipy.spatial import cKDTree

    dist, nn = cKDTree(p).query(q, k=k)
    nb = p[nn]  # (n, k, 3)
    if bandwidth is None:
        w0 = np.ones(nn.shape)
    else:
        h = bandwidth * dist[:, [min(5, k - 1)]] + 1e-300
        w0 = np.exp(-((dist / h) ** 2))
    origin = np.einsum("nk,nkj->nj", w0, nb) / w0.sum(axis=1, keepdims=True)
    centred = nb - origin[:, None]
    cov = np.einsum("nk,nki,nkj->nij", w0, centred, centred)
    vt = np.linalg.eigh(cov)[1][:, :, ::-1].transpose(0, 2, 1)  # rows u, v, w (least variance)
    local = np.einsum("nkj,nij->nki", centred, vt)
    ql = np.einsum("nj,nij->ni", q - origin, vt)
    scale = np.abs(local[..., :2]).max(axis=(1, 2)) + 1e-12
    a = design_matrix(local[..., :2] / scale[:, None, None], order)  # (n, k, c)
    w = w0
    for it in range(robust + 1):
        ata = np.einsum("nkc,nk,nkd->ncd", a, w, a)
        ata += (1e-9 * np.trace(ata, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(
            a.shape[2])
        rhs = np.einsum("nkc,nk,nk->nc", a, w, local[..., 2])
        coeffs = np.linalg.solve(ata, rhs[..., None])[..., 0]
        if it < robust:
            r = local[..., 2] - np.einsum("nkc,nc->nk", a, coeffs)
            s = tukey * 1.4826 * np.median(np.abs(r), axis=1, keepdims=True) + 1e-12
            w = w0 * np.clip(1.0 - (r / s) ** 2, 0.0, None) ** 2
    aq = design_matrix(ql[:, :2] / scale[:, None], order)
    ql[:, 2] = np.einsum("nc,nc->n", aq, coeffs)
    out = origin + np.einsum("ni,nij->nj", ql, vt)
    r = local[..., 2] - np.einsum("nkc,nc->nk", a, coeffs)
    return QuadricFits(out, a, w, ata, aq, r)


def project_to_local_quadrics(points: np.ndarray, queries: np.ndarray, k: int = 12,
                              order: int = 2, robust: int = 0,
                              bandwidth: float | None = None,
                              residuals: bool = False, tukey: float = 4.685,
                              stderr: bool = False) -> np.ndarray | tuple[np.ndarray, ...]:
    """``queries: (n, 3)`` moved onto height surfaces fitted to their k nearest ``points``
    (:func:`fit_local_quadrics`; the order is lowered for small k). Returns (n, 3) world; with
    ``residuals``, also (n,) the largest height residual of each fit over its k points; with
    ``stderr``, also (n,) the standard error of the fitted height at the query (see
    :func:`_height_stderr`), after the residuals when both are asked for.
    """
    q = np.asarray(queries, np.float64)
    k = min(k, len(points))
    order = order_for(k, order)
    if order == 0:
        extra = [np.zeros(len(q))] * (int(residuals) + int(stderr))
        return (q.copy(), *extra) if extra else q.copy()
    fits = fit_local_quadrics(points, q, k, order, robust, bandwidth, tukey)
    if not (residuals or stderr):
        return fits.projected
    extra = [fits.max_residual()] if residuals else []
    if stderr:
        extra.append(fits.height_stderr())
    return (fits.projected, *extra)


def _height_stderr(a: np.ndarray, w: np.ndarray, ata: np.ndarray, aq: np.ndarray,
                   r: np.ndarray) -> np.ndarray:
    """Standard error of weighted least-squares heights at the queries: (n,).

    ``a: (n, k, c)`` the fits' monomials, ``w: (n, k)`` their final weights, ``ata: (n, c, c)``
    = A^T W A as solved, ``aq: (n, c)`` the queries' monomials, ``r: (n, k)`` the residuals.
    The fitted height is sum_k l_k w_k z_k with l_k = a_k^T (A^T W A)^-1 a_q, so with
    independent height noise of variance s^2 its variance is s^2 sum_k (w_k l_k)^2 (the sandwich
    form: the Gaussian and Tukey weights are not inverse variances). s^2 is the weighted mean
    squared residual, corrected for the c coefficients fitted to the k points. Both parts are
    unchanged when all weights are scaled.
    """
    k, c = a.shape[1], a.shape[2]
    s2 = np.einsum("nk,nk->n", w, r * r) / (w.sum(axis=1) + 1e-300) * k / max(k - c, 1)
    lev = np.einsum("nkc,nc->nk", a, np.linalg.solve(ata, aq[..., None])[..., 0])
    return np.sqrt(s2 * np.einsum("nk,nk->n", w * lev, w * lev))


def significant_share(moves: np.ndarray, stderr: np.ndarray, c: float) -> np.ndarray:
    """Share of each move ``moves: (n, 3)`` to keep: max(0, 1 - c x ``stderr`` / |move|), (n,).

    A soft threshold: a move within c standard errors of its target's height is shrunk towards
    zero by c standard errors, one far beyond them is kept nearly whole. c = 0 keeps all."""
    if c < 0:
        raise InputError(f"significance factor must be >= 0, got {c}")
    if c == 0:
        return np.ones(len(moves))
    length = np.linalg.norm(np.asarray(moves, np.float64), axis=1)
    return np.clip(1.0 - c * np.asarray(stderr, np.float64) / np.maximum(length, 1e-300), 0.0, 1.0)


def surface_noise(points: np.ndarray, k: int = 16) -> float:
    """Robust std (1.4826 x the median) of each point's distance to a quadric fitted to its k
    nearest neighbours (itself included): zero on smooth surfaces sampled densely, where
    distances to local planes would count curvature as noise; it tracks the noise otherwise."""
    p = np.asarray(points, np.float64)
    if len(p) < 7:
        return 0.0
    return float(1.4826 * np.median(np.linalg.norm(
        project_to_local_quadrics(p, p, min(k, len(p))) - p, axis=1)))
