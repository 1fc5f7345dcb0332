"""Sinkhorn for large problems (global mapping's whole cloud against its samples, every step).

Dense between cell centroids (cells of ``coarse_cell``, weighted by their point counts) down to
``coarse_epsilon``; each point then moves with its cell's plan barycentre, and its
``neighbours`` nearest points there (plus ``near_neighbours`` around itself) form a sparse
support, on which the annealing goes on from the coarse potential extended to first order.
A warm start reuses the target potential and, ``support_reuse`` times, the support repriced at
the new positions: consecutive matches that agree matter more to training than exact ones. A
warm solve that ends non-finite or off its marginals is solved cold, so one overflow cannot
poison every later step. On a CPU the cells, the coarse solve, the support and the sparse
iterations are the compiled loops of :mod:`img_core.transport.kernels` (the torch code's
arithmetic, which CUDA keeps). Measurements: docs/benchmark-history.md, "Sinkhorn".
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, replace

import numpy as np
import torch

from img_core.transport import kernels as sinkhorn_kernels
from img_core.transport.config import SinkhornConfig, schedule
from img_core.transport.dense import TINY, dense_kernel, scaling_iterations, solve_dense

log = logging.getLogger(__name__)


_WARM_TOLERANCE_FACTOR = 5.0  # a warm solve this far off its marginals is solved cold


@dataclass(frozen=True)
class Edges:
    """Sparse support of a plan: E (source, target) pairs, in CSR order both ways round."""

    row: torch.Tensor  # (E,) int64 source of each pair, sorted
    col: torch.Tensor  # (E,) int64 target of each pair
    crow: torch.Tensor  # (N + 1,) int64 CSR row offsets
    cost: torch.Tensor  # (E,) float32 squared distance of each pair
    t_row: torch.Tensor  # (E,) int64 target of each pair, sorted (the transpose's CSR)
    t_col: torch.Tensor  # (E,) int64 source of each pair in that order
    t_crow: torch.Tensor  # (M + 1,) int64 CSR offsets of the transpose
    t_cost: torch.Tensor  # (E,) float32 squared distance in that order


def _sorted_unique(keys: torch.Tensor) -> torch.Tensor:
    """Sorted distinct values of an int64 vector (numpy's sort is much faster on CPU)."""
    if keys.device.type == "cpu":
        ordered = np.sort(keys.numpy())
        return torch.from_numpy(ordered[np.r_[True, ordered[1:] != ordered[:-1]]])
    return torch.unique(keys)


def _offsets(sorted_index: torch.Tensor, size: int) -> torch.Tensor:
    """(size + 1,) CSR offsets of a sorted index vector."""
    counts = torch.bincount(sorted_index, minlength=size)
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def _edges(x: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> Edges:
    """Union of candidate pairs: targets ``rows`` (N, k) of each source, sources ``cols`` (M, k)
    of each target; x: (N, 3), y: (M, 3)."""
    n, m = x.shape[0], y.shape[0]
    src = torch.arange(n, device=x.device)[:, None].expand_as(rows)
    dst = torch.arange(m, device=x.device)[:, None].expand_as(cols)
    keys = _sorted_unique(torch.cat([(src * m + rows).flatten(), (cols * m + dst).flatten()]))
    row, col = keys // m, keys % m
    # The transpose is sorted separately (a sort of values is cheaper than an argsort) and its
    # costs recomputed: the same floats, so the two matrices are exact transposes.
    t_keys = _sorted_unique(col * n + row)
    t_row, t_col = t_keys // n, t_keys % n
    return Edges(
        row=row, col=col, crow=_offsets(row, n), cost=(x[row] - y[col]).square().sum(1),
        t_row=t_row, t_col=t_col, t_crow=_offsets(t_row, m),
        t_cost=(x[t_col] - y[t_row]).square().sum(1),
    )


def repriced(edges: Edges, x: torch.Tensor, y: torch.Tensor) -> Edges:
    """The same support with its squared distances recomputed for moved sets x (N, 3), y (M, 3)."""
    return replace(
        edges,
        cost=(x[edges.row] - y[edges.col]).square().sum(1),
        t_cost=(x[edges.t_col] - y[edges.t_row]).square().sum(1),
    )


def _csr(offsets: torch.Tensor, index: torch.Tensor, values: torch.Tensor, shape: tuple) -> (
        torch.Tensor):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        return torch.sparse_csr_tensor(offsets, index, values, shape, check_invariants=False)


def _solve_sparse(
    edges: Edges,
    a: torch.Tensor,
    b: torch.Tensor,
    g: torch.Tensor,
    epsilons: list[float],
    config: SinkhornConfig,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Balanced Sinkhorn restricted to ``edges``; a: (N,) and b: (M,) masses, g: (M,) initial
    target potential. Returns f (N,), g (M,) and the iterations run."""
    n, m = a.shape[0], b.shape[0]
    f = torch.full_like(a, -math.inf).scatter_reduce_(
        0, edges.row, g[edges.col] - edges.cost, reduce="amax").neg_()  # as in solve_dense
    iterations = 0
    for stage, eps in enumerate(epsilons):
        last = stage == len(epsilons) - 1
        logk = (f[edges.row] + g[edges.col] - edges.cost) / eps
        mat = _csr(edges.crow, edges.col, logk.clamp_(min=-80.0, max=60.0).exp_(), (n, m))
        logk = (f[edges.t_col] + g[edges.t_row] - edges.t_cost) / eps
        mat_t = _csr(edges.t_crow, edges.t_col, logk.clamp_(min=-80.0, max=60.0).exp_(), (m, n))
        u, v, done = scaling_iterations(
            lambda w, k=mat: (k @ w[:, None])[:, 0],  # type: ignore[misc]
            lambda w, k=mat_t: (k @ w[:, None])[:, 0],  # type: ignore[misc]
            a, b, config.iterations if last else config.stage_iterations,
            config.tolerance if last else None, config.over_relaxation if last else 1.0,
        )
        iterations += done
        f = f + eps * u.clamp_min(TINY).log()
        g = g + eps * v.clamp_min(TINY).log()
    return f, g, iterations


def knn(points: torch.Tensor, queries: list[torch.Tensor], ks: list[int]) -> torch.Tensor:
    """(Q, sum ks) int64 indices of the k nearest ``points`` (P, 3) of each query set (Q, 3)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points.cpu().numpy())
    found = []
    for query, k in zip(queries, ks):
        k = min(k, points.shape[0])
        if k > 0:
            _, index = tree.query(query.cpu().numpy(), k=k, workers=torch.get_num_threads())
            found.append(np.asarray(index, dtype=np.int64).reshape(-1, k))
    return torch.from_numpy(np.concatenate(found, axis=1)).to(points.device)


def _cluster(points: torch.Tensor, cell: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centroids (C, 3), point counts (C,) and cell label (N,) of the occupied cubic cells."""
    cells = torch.floor(points / cell).long()
    cells -= cells.amin(0)
    span = int(cells.max()) + 1
    keys = (cells[:, 0] * span + cells[:, 1]) * span + cells[:, 2]
    _, label = torch.unique(keys, return_inverse=True)
    size = int(label.max()) + 1
    counts = torch.zeros(size, device=points.device).index_add_(
        0, label, torch.ones_like(points[:, 0]))
    sums = torch.zeros((size, 3), device=points.device).index_add_(0, label, points)
    return sums / counts[:, None], counts, label


def cell_centroids(points: torch.Tensor, config: SinkhornConfig) -> tuple[
        torch.Tensor, torch.Tensor, torch.Tensor]:
    """``_cluster`` at ``config.coarse_cell``, compiled on CPU (the same cells and labels)."""
    if not use_kernels(config, points):
        return _cluster(points, config.coarse_cell)
    centroids, counts, label = sinkhorn_kernels.cells(host(points, np.float32), config.coarse_cell)
    return torch.from_numpy(centroids), torch.from_numpy(counts), torch.from_numpy(label)


def coarse_solve(
    xc: torch.Tensor, yc: torch.Tensor, ax: torch.Tensor, by: torch.Tensor,
    epsilons: list[float], config: SinkhornConfig,
) -> tuple[torch.Tensor, int, torch.Tensor, torch.Tensor]:
    """Dense Sinkhorn between the cell centroids xc (Cx, 3), yc (Cy, 3) with masses ax, by.

    Returns g (Cy,), the iterations, and under the plan at the last epsilon each source cell's
    barycentre (Cx, 3) and each target cell's preimage (Cy, 3). On a CPU a compiled kernel
    (``SinkhornConfig.kernels``): in torch it is hundreds of small tensor operations.
    """
    if use_kernels(config, xc):
        _, gc, iterations, to_y, from_x = sinkhorn_kernels.dense_solve(
            host(xc, np.float32), host(yc, np.float32), host(ax, np.float32), host(by, np.float32),
            np.asarray(epsilons, dtype=np.float64), config.stage_iterations,
            config.iterations, config.tolerance, config.over_relaxation,
        )
        return (torch.from_numpy(gc), int(iterations), torch.from_numpy(to_y),
                torch.from_numpy(from_x))
    mx = torch.ones((1, xc.shape[0]), dtype=torch.bool, device=xc.device)
    my = torch.ones((1, yc.shape[0]), dtype=torch.bool, device=xc.device)
    fc, gc, iterations = solve_dense(xc[None], yc[None], mx, my, torch.zeros_like(by)[None],
                                     epsilons, config, masses=(ax[None], by[None]))
    plan = dense_kernel(xc[None], yc[None], fc, gc, epsilons[-1], None)[0]  # (Cx, Cy)
    return (gc[0], iterations, plan @ yc / plan.sum(1, keepdim=True),
            plan.T @ xc / plan.sum(0)[:, None])


def solve_multiscale(
    x: torch.Tensor, y: torch.Tensor, g0: torch.Tensor | None, config: SinkhornConfig
) -> tuple[Edges, torch.Tensor, torch.Tensor, int]:
    """Sinkhorn for large sets: dense between cell centroids down to ``coarse_epsilon``, then
    sparse on the pairs near each point and near where the coarse plan transports it.

    Args:
        x: (N, 3), y: (M, 3) normalised float32 sets; g0: (M,) warm target potential or None.

    Returns:
        support edges, f (N,), g (M,), iterations (coarse + sparse).
    """
    n, m = x.shape[0], y.shape[0]
    xc, ax, lx = cell_centroids(x, config)
    yc, by, ly = cell_centroids(y, config)
    by = by * (n / m)
    coarse_eps = max(config.coarse_epsilon, config.epsilon)
    coarse = schedule(config.epsilon_start, coarse_eps, config.scaling)
    # Where each source cell goes (Cx, 3) and each target cell comes from (Cy, 3) under the plan.
    gc, it_coarse, to_yc, from_x = coarse_solve(xc, yc, ax, by, coarse, config)
    # Each point moves with its cell: the cell's plan barycentre minus its centroid.
    to_y = x + (to_yc - xc)[lx]
    to_x = y + (from_x - yc)[ly]
    k, near = config.neighbours, config.near_neighbours
    edges = sparse_support(x, y, _neighbours(y, [to_y, x], [k, near], config),
                     _neighbours(x, [to_x], [k], config), config)
    a = torch.ones(n, device=x.device)
    b = torch.full((m,), n / m, device=x.device)
    if g0 is None:
        # First-order extension of the coarse potential: grad g(y) = 2 (y - preimage of y).
        g = gc[ly] + 2.0 * ((y - yc[ly]) * (yc - from_x)[ly]).sum(1)
        fine = schedule(coarse_eps * config.scaling, config.epsilon, config.scaling)
    else:
        fine, g = [config.epsilon], g0
    f, g, it_fine = sparse_solve(edges, a, b, g, fine, config)
    return edges, f, g, it_coarse + it_fine


def use_kernels(config: SinkhornConfig, x: torch.Tensor) -> bool:
    return config.kernels == "auto" and x.device.type == "cpu"


def host(t: torch.Tensor, dtype: type) -> np.ndarray:
    return np.ascontiguousarray(t.numpy(), dtype=dtype)


def _neighbours(
    points: torch.Tensor, queries: list[torch.Tensor], ks: list[int], config: SinkhornConfig
) -> torch.Tensor:
    """``knn``, compiled on CPU (a grid search; the same neighbours up to ties)."""
    if not use_kernels(config, points):
        return knn(points, queries, ks)
    sinkhorn_kernels.use_threads(torch.get_num_threads())
    pts = host(points, np.float32)
    grid = sinkhorn_kernels.grid(pts)
    found = [sinkhorn_kernels.knn(pts, *grid, host(q, np.float32), k)  # type: ignore[call-arg]
             for q, k in zip(queries, ks) if k > 0]
    return torch.from_numpy(np.concatenate(found, axis=1))


def sparse_support(
    x: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
    config: SinkhornConfig,
) -> Edges:
    """``_edges``, compiled on CPU (``SinkhornConfig.kernels``)."""
    if not use_kernels(config, x):
        return _edges(x, y, rows, cols)
    arrays = sinkhorn_kernels.support(
        host(rows, np.int64), host(cols, np.int64), host(x, np.float32), host(y, np.float32))
    return Edges(*(torch.from_numpy(a) for a in arrays))


def sparse_solve(
    edges: Edges, a: torch.Tensor, b: torch.Tensor, g: torch.Tensor, epsilons: list[float],
    config: SinkhornConfig,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``_solve_sparse``, compiled on CPU."""
    if not use_kernels(config, a):
        return _solve_sparse(edges, a, b, g, epsilons, config)
    sinkhorn_kernels.use_threads(torch.get_num_threads())
    f, g, iterations = sinkhorn_kernels.solve(
        edges.crow.numpy(), edges.col.numpy(), host(edges.cost, np.float32),
        edges.t_crow.numpy(), edges.t_col.numpy(), host(edges.t_cost, np.float32),
        host(a, np.float32), host(b, np.float32), host(g, np.float32),
        np.asarray(epsilons, dtype=np.float64),
        config.stage_iterations, config.iterations, config.tolerance, config.over_relaxation,
        torch.get_num_threads(),
    )
    return torch.from_numpy(f), torch.from_numpy(g), int(iterations)


def all_finite(*tensors: torch.Tensor) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)


def converged(edges: Edges, f: torch.Tensor, g: torch.Tensor, config: SinkhornConfig) -> bool:
    """Whether a sparse solve's potentials are finite and its plan's row sums (1 per source)
    are within ``_WARM_TOLERANCE_FACTOR`` x ``config.tolerance`` on average."""
    if not all_finite(f, g):
        return False
    logp = ((f[edges.row] + g[edges.col] - edges.cost) / config.epsilon).clamp_(max=60.0)
    rows = torch.zeros_like(f).index_add_(0, edges.row, logp.exp_())
    return float((rows - 1.0).abs().mean()) <= _WARM_TOLERANCE_FACTOR * config.tolerance
