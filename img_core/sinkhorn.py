"""Sinkhorn correspondences between two point sets (entropic optimal transport, Cuturi 2013).

Used by global mapping at every training step (N = M ~ 2,500 points: ``match``, with a warm
start) and once per local mesh by coarse/fine mapping (many small ragged problems:
``match_batched``, one padded dense batch with masks).

Choices, measured with ``python -m img_core.bench_sinkhorn`` (2-core CPU, 1 thread, CPU ms;
2,500 x 2,500: dense 270-360 ms, multiscale cold 40-51 ms, warm with the support reused 6-13 ms;
cost of the one-to-one match 1.002-1.033 x the exact Euclidean assignment):

* Both sets are normalised jointly (same centre and scale) into the unit sphere, so ``epsilon``
  is in squared normalised distance, as in the authors' reference (eps = 1e-3).
* Cost is the squared distance (as the reference). Note the exactly W2-optimal matching is
  itself ~2% (surfaces) to ~5% (volumes) above the Euclidean-optimal one.
* Kernel-domain iterations (two mat-vecs each) with the potentials absorbed into the kernel at
  every epsilon stage (log-stabilisation); epsilon scaling by ``scaling`` with
  ``stage_iterations`` per stage, then safeguarded over-relaxed iterations at the final
  epsilon until the row marginals are within ``tolerance``. Mass 1 per source (N/M per
  target) keeps a sharp plan's entries ~1, inside float32 range; exponents are clamped to
  [-80, 60] because torch's exp has a slow path below -87.
* Dense (N * M <= ``dense_limit``): the kernel exp((f_i + g_j - |x_i - y_j|^2) / eps) is a
  rank-5 matrix product and an in-place exp, one (B, N, M) buffer per stage. On this CPU one
  exp pass over 2,500^2 entries takes 15-25 ms, so dense cannot meet 50 ms for the global step.
* Multiscale (large problems): dense Sinkhorn between cell centroids (cells of ``coarse_cell``,
  weighted by point counts) down to ``coarse_epsilon``; each point is moved with its cell's
  plan barycentre and its ``neighbours`` nearest points there (plus ``near_neighbours`` around
  itself) form a sparse support (~45k pairs, both directions, CSR); the coarse potential is
  extended to first order and the annealing goes on on the support. Random subsets instead of
  weighted cells, or no identity candidates, lost 10-80% of the optimal pairs.
* Warm start: only the target potential ``g`` is reused (the source set may be resampled
  between training steps); the sparse stage then runs at the final epsilon only. The sparse
  support is reused too (``support_reuse`` times, repriced at the new positions, then rebuilt):
  on a recorded global-mapping trajectory (bunny, 120 steps) this cut a solve from ~99 to
  ~33 ms and brought the match from 1.30-1.53x to 1.10-1.27x the exact assignment's cost (a
  potential is only meaningful on the support it was solved on). Global mapping PM, 400
  steps: bunny 0.68 -> 0.59 mm, box 0.44 -> 0.31 mm. Solving each rebuilt support cold
  matched closer still but trained worse (0.72 / 0.52 mm): consecutive matches that agree
  with each other matter more than exactness. That was measured while warm solves could go
  NaN (see below); again at 28bafbd (800 steps, 2,562 vertices, seeds 0 / 1), cold on every
  rebuild against the default: bunny 0.417 / 0.358 against 0.372 / 0.362 mm, box 0.233 /
  0.312 against 0.238 / 0.270 mm.
* A warm solve is checked: when its potentials are not finite or its plan's row sums are off
  by more than 5x ``tolerance`` on average, the problem is solved cold (about a third of the
  rebuilt supports in global mapping). Unchecked, one overflowed warm solve (Max Planck,
  2,562 vertices: step 15 of 800) handed NaN potentials to every later one, and the match
  silently became the greedy nearest-free-target assignment, computed densely: 20 s of a 37-s
  global stage. With the check, 2,562 vertices, 5 seeds: global mapping 23 s instead of 37-42,
  the same PM on the clean shapes within their spread, the iPhone scan 1.30 -> 1.21 mm.
* On a CPU the multiscale problem's cells, its coarse dense solve, its support (exact k
  nearest neighbours by a grid search), its sparse iterations and the assignment are compiled
  loops (``img_core.sinkhorn_kernels``, ``SinkhornConfig.kernels``): the same arithmetic as
  the torch code, which CUDA keeps, to float32 rounding, with the dispatch of a few hundred
  small tensor operations gone.
* The match is the row argmax of the plan, then, when N <= M, a greedy fix-up makes it
  one-to-one: a target claimed by several sources keeps the one with the largest plan entry and
  the others take their best free target, repeated until no target is claimed twice (costs
  0-2% over the argmax). For N > M the plain row argmax is returned.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from img_core import sinkhorn_kernels
from img_core.errors import ImgError, InputError

log = logging.getLogger(__name__)

_MASKED = -1.0e5  # potential of padded entries: their kernel entries are negligible
_TINY = torch.finfo(torch.float32).tiny
_WARM_TOLERANCE_FACTOR = 5.0  # a warm solve this far off its marginals is solved cold


@dataclass(frozen=True)
class SinkhornConfig:
    """Parameters of the Sinkhorn solver; defaults meet the speed and accuracy targets."""

    epsilon: float = 1e-3
    """Final entropic blur, in squared distance of the jointly normalised sets (unit sphere)."""
    epsilon_start: float = 1.0
    """First epsilon of the cold-start scaling schedule (about the squared diameter / 4)."""
    scaling: float = 0.5
    """Factor between successive epsilons of the schedule, in (0, 1)."""
    stage_iterations: int = 2
    """Sinkhorn iterations at each epsilon above the final one."""
    iterations: int = 32
    """Maximum Sinkhorn iterations at the final epsilon."""
    tolerance: float = 2e-2
    """Stop when the mean absolute row-marginal error (relative to the mass) is below this."""
    over_relaxation: float = 1.8
    """Over-relaxation factor in [1, 2) of the final-epsilon iterations (1 = plain Sinkhorn)."""
    one_to_one: bool = True
    """Fix up the row argmax so that no target is used twice (only possible when N <= M)."""
    normalise: bool = True
    """Centre and scale both sets jointly into the unit sphere before solving."""
    dense_limit: int = 1_000_000
    """Single problems with N * M above this are solved multiscale (coarse dense + sparse)."""
    coarse_cell: float = 0.15
    """Cell size (normalised units) of the centroids of the coarse solve of a large problem."""
    coarse_epsilon: float = 0.02
    """Epsilon of the coarse solve; its plan picks the sparse support."""
    neighbours: int = 12
    """Candidate targets kept per source (and sources per target) around the coarse plan."""
    near_neighbours: int = 2
    """Candidate targets kept per source around the point itself (identity-like pairs)."""
    support_reuse: int = 4
    """Warm multiscale solves may reuse the previous solve's sparse support (its pairs, repriced
    at the new positions) this many times in a row before it is rebuilt; 0: rebuild every time.
    The support (coarse plan and k-NN queries) is ~3/4 of a warm solve."""
    kernels: str = "auto"
    """Multiscale problems on a CPU: ``auto`` runs the cells, the coarse solve, the sparse
    support, its Sinkhorn iterations and the one-to-one assignment as compiled loops
    (``img_core.sinkhorn_kernels``);
    ``torch``: as torch operations, which CUDA problems always use. The same support and
    arithmetic: the matches agree up to float32 rounding."""


@dataclass(frozen=True)
class SinkhornState:
    """Dual potentials of a solve, reusable as a warm start for a similar problem."""

    f: torch.Tensor
    """(N,) float32 source potential, in squared normalised distance units."""
    g: torch.Tensor
    """(M,) float32 target potential, in squared normalised distance units."""
    epsilon: float
    """Epsilon the potentials belong to."""
    scale: float
    """Normalisation scale used (original distance = normalised distance * scale)."""
    iterations: int
    """Sinkhorn iterations the solve took (all stages)."""
    support: tuple[torch.Tensor, torch.Tensor] | None = None
    """(E,) source and (E,) target indices of the plan's sparse support; None when dense."""
    reused: int = 0
    """Solves in a row that have used this support since it was built."""
    edges: object | None = field(default=None, repr=False)
    """The support in CSR form (internal), for ``SinkhornConfig.support_reuse``."""


@dataclass(frozen=True)
class Match:
    """Correspondence of each source point to a target point."""

    index: torch.Tensor
    """(N,) int64 index into the targets of each source's partner."""
    cost: float
    """Mean Euclidean distance between the matched pairs, in input units."""
    state: SinkhornState
    """Potentials, for a warm start of the next solve."""


def _check_points(name: str, points: torch.Tensor) -> None:
    if not isinstance(points, torch.Tensor):
        raise InputError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise InputError(f"{name} is empty")
    if not points.is_floating_point():
        raise InputError(f"{name} must be floating point, got {points.dtype}")
    if not bool(torch.isfinite(points).all()):
        raise InputError(f"{name} contains NaN or infinite coordinates")


def _check_config(config: SinkhornConfig) -> None:
    if not (config.epsilon > 0 and config.epsilon_start >= config.epsilon):
        raise InputError("SinkhornConfig needs 0 < epsilon <= epsilon_start")
    if not 0 < config.scaling < 1:
        raise InputError(f"SinkhornConfig.scaling must be in (0, 1), got {config.scaling}")
    if config.iterations < 1 or config.stage_iterations < 0:
        raise InputError("SinkhornConfig needs iterations >= 1 and stage_iterations >= 0")
    if config.support_reuse < 0:
        raise InputError(f"SinkhornConfig.support_reuse must be >= 0, got {config.support_reuse}")
    if config.kernels not in ("auto", "torch"):
        raise InputError(
            f"SinkhornConfig.kernels must be 'auto' or 'torch', got {config.kernels!r}")
    if config.coarse_cell <= 0 or config.neighbours < 1 or config.near_neighbours < 0:
        raise InputError("SinkhornConfig needs coarse_cell > 0, neighbours >= 1 and "
                         "near_neighbours >= 0")


def _schedule(start: float, end: float, scaling: float) -> list[float]:
    """Geometric epsilons from ``start`` down to exactly ``end`` ([end] if start <= end)."""
    if start <= end:
        return [end]
    stages = math.ceil(math.log(end / start) / math.log(scaling) - 1e-9)
    return [max(start * scaling**k, end) for k in range(stages)] + [end]


def _pad(sets: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, L, 3) zero-padded points and (B, L) validity mask of ragged (Li, 3) sets."""
    size = max(s.shape[0] for s in sets)
    out = sets[0].new_zeros((len(sets), size, 3), dtype=torch.float32)
    mask = torch.zeros((len(sets), size), dtype=torch.bool, device=sets[0].device)
    for b, s in enumerate(sets):
        out[b, : s.shape[0]] = s
        mask[b, : s.shape[0]] = True
    return out, mask


def _normalise(
    x: torch.Tensor, y: torch.Tensor, mx: torch.Tensor, my: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Jointly centre and scale each problem into the unit sphere; returns x, y, scale (B,)."""
    nx = mx.sum(1, keepdim=True).clamp_min(1)
    ny = my.sum(1, keepdim=True).clamp_min(1)
    centre = 0.5 * ((x * mx[..., None]).sum(1) / nx + (y * my[..., None]).sum(1) / ny)
    x = x - centre[:, None]
    y = y - centre[:, None]
    rx = (x.square().sum(2) * mx).amax(1)
    ry = (y.square().sum(2) * my).amax(1)
    scale = torch.maximum(rx, ry).sqrt().clamp_min(1e-12)
    return x / scale[:, None, None], y / scale[:, None, None], scale


def _factors(
    x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor, eps: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 5), (B, M, 5) factors whose product is (f_i + g_j - |x_i - y_j|^2) / eps."""
    left = torch.cat([x * (2.0 / eps), ((f - x.square().sum(2)) / eps)[..., None],
                      torch.ones_like(f)[..., None]], dim=2)
    right = torch.cat([y, torch.ones_like(g)[..., None],
                       ((g - y.square().sum(2)) / eps)[..., None]], dim=2)
    return left, right


def _kernel(
    x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor, eps: float,
    out: torch.Tensor | None,
) -> torch.Tensor:
    """(B, N, M) stabilised kernel exp((f_i + g_j - C_ij) / eps), written into ``out``."""
    left, right = _factors(x, y, f, g, eps)
    out = torch.bmm(left, right.transpose(1, 2), out=out)
    # torch's vectorised exp takes a slow path below about -87: clamp into its fast range.
    return out.clamp_(min=-80.0, max=60.0).exp_()


def _solve(
    x: torch.Tensor,
    y: torch.Tensor,
    mx: torch.Tensor,
    my: torch.Tensor,
    g: torch.Tensor,
    epsilons: list[float],
    config: SinkhornConfig,
    masses: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Balanced dense Sinkhorn on normalised padded sets, one kernel per epsilon stage.

    Args:
        x: (B, N, 3) float32 sources, y: (B, M, 3) float32 targets (padded entries arbitrary).
        mx: (B, N) bool valid sources, my: (B, M) bool valid targets.
        g: (B, M) initial target potential (zeros for a cold start).
        epsilons: the stages; all but the last run ``config.stage_iterations`` iterations.
        masses: (B, N), (B, M) point masses, equal totals per problem; default 1 per source.

    Returns:
        f (B, N), g (B, M) potentials (0 at padded entries), iterations run.
    """
    if masses is None:
        a = mx.float()
        b = my.float() * (mx.sum(1, keepdim=True) / my.sum(1, keepdim=True).clamp_min(1))
    else:
        a, b = masses
    # Padded entries get a hugely negative potential so that their kernel entries vanish.
    pad_f = torch.where(mx, 0.0, _MASKED)
    pad_g = torch.where(my, 0.0, _MASKED)
    g = torch.where(my, g, 0.0)
    # f starts as the hard c-transform of g so that every kernel row peaks at exp(0) = 1:
    # with f = 0 a warm g would push whole rows outside the clamped exponent range.
    f = torch.where(mx, -_scores(x, y, g, my, None).amax(2) + x.square().sum(2), 0.0)
    buffer = None
    iterations = 0
    for stage, eps in enumerate(epsilons):
        last = stage == len(epsilons) - 1
        kernel = _kernel(x, y, f + pad_f * eps, g + pad_g * eps, eps, buffer)
        buffer = kernel
        u, v, done = _iterate(
            # Row-vector products: several times faster than bmm with a column vector.
            lambda w, k=kernel: torch.bmm(w[:, None], k.transpose(1, 2))[:, 0],
            lambda w, k=kernel: torch.bmm(w[:, None], k)[:, 0],
            a, b, config.iterations if last else config.stage_iterations,
            config.tolerance if last else None, config.over_relaxation if last else 1.0,
        )
        iterations += done
        f = torch.where(mx, f + eps * u.clamp_min(_TINY).log(), 0.0)
        g = torch.where(my, g + eps * v.clamp_min(_TINY).log(), 0.0)
    return f, g, iterations


def _iterate(
    kmv: Callable[[torch.Tensor], torch.Tensor],
    ktmv: Callable[[torch.Tensor], torch.Tensor],
    a: torch.Tensor,
    b: torch.Tensor,
    iterations: int,
    tolerance: float | None,
    omega: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Sinkhorn scaling iterations u = a / Kv, v = b / K^T u from u = v = 1.

    Stops early when the relative L1 row-marginal error (free from the next K v) is below
    ``tolerance``. Returns u, v and the number of iterations run.
    """
    u = torch.ones_like(a)
    v = torch.ones_like(b)
    safe = (u, v)
    relax = None  # per-problem over-relaxation factor, (B, 1) or (1,), from iteration 2 on
    done = 0
    for it in range(iterations):
        kv = kmv(v)
        if tolerance is not None and it > 0:
            err = (u * kv - a).abs().sum(-1) / a.sum(-1)
            bad = ~torch.isfinite(err)
            if relax is not None and bool(bad.any()):
                # Over-relaxation diverged there: back to its last finite scalings, omega = 1.
                log.debug("Sinkhorn over-relaxation diverged; continuing with omega = 1")
                bad = bad[..., None]
                u, v = torch.where(bad, safe[0], u), torch.where(bad, safe[1], v)
                relax = torch.where(bad, 1.0, relax)
                kv = kmv(v)
                err = (u * kv - a).abs().sum(-1) / a.sum(-1)
            if float(err.max()) < tolerance:
                break
            safe = (u, v)
        u_new = a / kv.clamp_min(_TINY)
        u = u_new if relax is None else torch.where(a > 0, u_new.pow(relax) * u.pow(1 - relax), 0)
        v_new = b / ktmv(u).clamp_min(_TINY)
        v = v_new if relax is None else torch.where(b > 0, v_new.pow(relax) * v.pow(1 - relax), 0)
        if omega != 1.0 and relax is None:
            relax = torch.full((*a.shape[:-1], 1), omega, device=a.device)
        done += 1
    # Problems whose last iterations overflowed (no check follows them) get their last finite
    # scalings back.
    bad = ~(torch.isfinite(u).all(-1, keepdim=True) & torch.isfinite(v).all(-1, keepdim=True))
    if bool(bad.any()):
        u, v = torch.where(bad, safe[0], u), torch.where(bad, safe[1], v)
    return u, v, done


def _scores(
    x: torch.Tensor, y: torch.Tensor, g: torch.Tensor, my: torch.Tensor, out: torch.Tensor | None
) -> torch.Tensor:
    """(B, N, M) g_j - |y_j|^2 + 2 x_i.y_j: the row-wise order of the plan entries."""
    left = torch.cat([2.0 * x, torch.ones_like(x[..., :1])], dim=2)
    right = torch.cat([y, torch.where(my, g - y.square().sum(2), -math.inf)[..., None]], dim=2)
    return torch.bmm(left, right.transpose(1, 2), out=out)


def _assign(
    x: torch.Tensor, y: torch.Tensor, mx: torch.Tensor, my: torch.Tensor,
    f: torch.Tensor, g: torch.Tensor, one_to_one: bool,
) -> torch.Tensor:
    """(B, N) int64 target index of each source: plan row argmax, then a one-to-one fix-up."""
    batch, m = x.shape[0], y.shape[1]
    best, index = _scores(x, y, g, my, None).max(2)
    fixable = one_to_one & (mx.sum(1) <= my.sum(1))
    if not bool(fixable.any()):
        return index
    rows = torch.nonzero(mx & fixable[:, None])  # (R, 2): problem, source
    prob, src = rows[:, 0], rows[:, 1]
    choice = index[prob, src]
    value = best[prob, src] + f[prob, src] - x[prob, src].square().sum(1)
    taken = torch.zeros(batch * m, dtype=torch.bool, device=x.device)
    pending = torch.arange(rows.shape[0], device=x.device)
    rounds = 0
    while pending.numel() > 0:
        rounds += 1
        target = prob[pending] * m + choice[pending]
        won = _winners(target, value[pending], batch * m)
        taken[target[won]] = True
        pending = pending[~won]
        if pending.numel() == 0:
            break
        # Losers pick their best free target: plan entries of their rows, taken ones masked.
        pb, ps = prob[pending], src[pending]
        xs = x[pb, ps]  # (L, 3)
        if batch == 1:
            row = 2.0 * xs @ y[0].T + (g[0] - y[0].square().sum(1))
        else:
            ys = y[pb]  # (L, M, 3), small problems only
            row = 2.0 * torch.einsum("lc,lmc->lm", xs, ys) + g[pb] - ys.square().sum(2)
        row = row.masked_fill(~my[pb] | taken.view(batch, m)[pb], -math.inf)
        best_l, choice_l = row.max(1)
        choice[pending] = choice_l
        value[pending] = best_l + f[pb, ps] - xs.square().sum(1)
    log.debug("one-to-one fix-up took %d rounds", rounds)
    index = index.clone()
    index[prob, src] = choice
    return index


@dataclass(frozen=True)
class _Edges:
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


def _edges(x: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> _Edges:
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
    return _Edges(
        row=row, col=col, crow=_offsets(row, n), cost=(x[row] - y[col]).square().sum(1),
        t_row=t_row, t_col=t_col, t_crow=_offsets(t_row, m),
        t_cost=(x[t_col] - y[t_row]).square().sum(1),
    )


def _repriced(edges: _Edges, x: torch.Tensor, y: torch.Tensor) -> _Edges:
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
    edges: _Edges,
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
        0, edges.row, g[edges.col] - edges.cost, reduce="amax").neg_()  # as in _solve
    iterations = 0
    for stage, eps in enumerate(epsilons):
        last = stage == len(epsilons) - 1
        logk = (f[edges.row] + g[edges.col] - edges.cost) / eps
        mat = _csr(edges.crow, edges.col, logk.clamp_(min=-80.0, max=60.0).exp_(), (n, m))
        logk = (f[edges.t_col] + g[edges.t_row] - edges.t_cost) / eps
        mat_t = _csr(edges.t_crow, edges.t_col, logk.clamp_(min=-80.0, max=60.0).exp_(), (m, n))
        u, v, done = _iterate(
            lambda w, k=mat: (k @ w[:, None])[:, 0],
            lambda w, k=mat_t: (k @ w[:, None])[:, 0],
            a, b, config.iterations if last else config.stage_iterations,
            config.tolerance if last else None, config.over_relaxation if last else 1.0,
        )
        iterations += done
        f = f + eps * u.clamp_min(_TINY).log()
        g = g + eps * v.clamp_min(_TINY).log()
    return f, g, iterations


def _knn(points: torch.Tensor, queries: list[torch.Tensor], ks: list[int]) -> torch.Tensor:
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


def _cells(points: torch.Tensor, config: SinkhornConfig) -> tuple[
        torch.Tensor, torch.Tensor, torch.Tensor]:
    """``_cluster`` at ``config.coarse_cell``, compiled on CPU (the same cells and labels)."""
    if not _compiled(config, points):
        return _cluster(points, config.coarse_cell)
    centroids, counts, label = sinkhorn_kernels.cells(_np(points, np.float32), config.coarse_cell)
    return torch.from_numpy(centroids), torch.from_numpy(counts), torch.from_numpy(label)


def _coarse_solve(
    xc: torch.Tensor, yc: torch.Tensor, ax: torch.Tensor, by: torch.Tensor,
    epsilons: list[float], config: SinkhornConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense Sinkhorn between the cell centroids xc (Cx, 3), yc (Cy, 3) with masses ax, by.

    Returns g (Cy,), the iterations, and under the plan at the last epsilon each source cell's
    barycentre (Cx, 3) and each target cell's preimage (Cy, 3). On a CPU a compiled kernel
    (``SinkhornConfig.kernels``): ~300 x 300 cells and ~19 iterations were ~400 tensor
    operations, 5.3 ms of a 16-21 ms global-step match.
    """
    if _compiled(config, xc):
        _, gc, iterations, to_y, from_x = sinkhorn_kernels.dense_solve(
            _np(xc, np.float32), _np(yc, np.float32), _np(ax, np.float32), _np(by, np.float32),
            np.asarray(epsilons, dtype=np.float64), config.stage_iterations,
            config.iterations, config.tolerance, config.over_relaxation,
        )
        return (torch.from_numpy(gc), int(iterations), torch.from_numpy(to_y),
                torch.from_numpy(from_x))
    mx = torch.ones((1, xc.shape[0]), dtype=torch.bool, device=xc.device)
    my = torch.ones((1, yc.shape[0]), dtype=torch.bool, device=xc.device)
    fc, gc, iterations = _solve(xc[None], yc[None], mx, my, torch.zeros_like(by)[None], epsilons,
                                config, masses=(ax[None], by[None]))
    plan = _kernel(xc[None], yc[None], fc, gc, epsilons[-1], None)[0]  # (Cx, Cy)
    return (gc[0], iterations, plan @ yc / plan.sum(1, keepdim=True),
            plan.T @ xc / plan.sum(0)[:, None])


def _multiscale(
    x: torch.Tensor, y: torch.Tensor, g0: torch.Tensor | None, config: SinkhornConfig
) -> tuple[_Edges, torch.Tensor, torch.Tensor, int]:
    """Sinkhorn for large sets: dense between cell centroids down to ``coarse_epsilon``, then
    sparse on the pairs near each point and near where the coarse plan transports it.

    Args:
        x: (N, 3), y: (M, 3) normalised float32 sets; g0: (M,) warm target potential or None.

    Returns:
        support edges, f (N,), g (M,), iterations (coarse + sparse).
    """
    n, m = x.shape[0], y.shape[0]
    xc, ax, lx = _cells(x, config)
    yc, by, ly = _cells(y, config)
    by = by * (n / m)
    coarse_eps = max(config.coarse_epsilon, config.epsilon)
    coarse = _schedule(config.epsilon_start, coarse_eps, config.scaling)
    # Where each source cell goes (Cx, 3) and each target cell comes from (Cy, 3) under the plan.
    gc, it_coarse, to_yc, from_x = _coarse_solve(xc, yc, ax, by, coarse, config)
    # Each point moves with its cell: the cell's plan barycentre minus its centroid.
    to_y = x + (to_yc - xc)[lx]
    to_x = y + (from_x - yc)[ly]
    k, near = config.neighbours, config.near_neighbours
    edges = _support(x, y, _neighbours(y, [to_y, x], [k, near], config),
                     _neighbours(x, [to_x], [k], config), config)
    a = torch.ones(n, device=x.device)
    b = torch.full((m,), n / m, device=x.device)
    if g0 is None:
        # First-order extension of the coarse potential: grad g(y) = 2 (y - preimage of y).
        g = gc[ly] + 2.0 * ((y - yc[ly]) * (yc - from_x)[ly]).sum(1)
        fine = _schedule(coarse_eps * config.scaling, config.epsilon, config.scaling)
    else:
        fine, g = [config.epsilon], g0
    f, g, it_fine = _sparse_solve(edges, a, b, g, fine, config)
    return edges, f, g, it_coarse + it_fine


def _winners(
    target: torch.Tensor, value: torch.Tensor, size: int
) -> torch.Tensor:
    """(P,) bool: for each claimed target (P,) in [0, size), the one claim with the largest
    value wins (ties: the first)."""
    top = torch.full((size,), -math.inf, device=value.device)
    top.scatter_reduce_(0, target, value, reduce="amax")
    is_top = value >= top[target]
    position = torch.arange(target.numel(), device=value.device)
    first = torch.full((size,), target.numel(), dtype=torch.long, device=value.device)
    first.scatter_reduce_(0, target[is_top], position[is_top], reduce="amin")
    won = position == first[target]
    if not bool(won.any()):  # only NaN values could do this; never loop forever
        raise ImgError("Sinkhorn assignment produced non-finite plan values")
    return won


def _edge_argmax(
    edges: _Edges, score: torch.Tensor, rows: torch.Tensor, taken: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """For each source in ``rows`` (R,), its edge of largest score whose target is not
    ``taken`` (M,) bool: (R,) target (-1 if none) and score (-inf if none)."""
    starts = edges.crow[rows]
    lengths = edges.crow[rows + 1] - starts
    owner = torch.repeat_interleave(torch.arange(rows.numel(), device=rows.device), lengths)
    first_of_owner = torch.cumsum(lengths, 0) - lengths
    ids = starts[owner] + torch.arange(owner.numel(), device=rows.device) - first_of_owner[owner]
    cols = edges.col[ids]
    values = score[ids]
    if taken is not None:
        values = values.masked_fill(taken[cols], -math.inf)
    best = torch.full((rows.numel(),), -math.inf, device=score.device)
    best.scatter_reduce_(0, owner, values, reduce="amax")
    hit = (values >= best[owner]) & (values > -math.inf)
    position = torch.arange(ids.numel(), device=score.device)
    first = torch.full((rows.numel(),), ids.numel(), dtype=torch.long, device=score.device)
    first.scatter_reduce_(0, owner[hit], position[hit], reduce="amin")
    found = first < ids.numel()
    target = torch.where(found, cols[first.clamp_max(max(ids.numel() - 1, 0))], -1)
    return target, best


def _best_free(
    x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor, rows: torch.Tensor,
    taken: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Best untaken target of each source in ``rows`` over all targets (dense rows)."""
    g_safe = torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)
    row = 2.0 * x[rows] @ y.T + (g_safe - y.square().sum(1))
    best, idx = row.masked_fill(taken[None], -math.inf).max(1)
    return idx, best + torch.nan_to_num(f[rows], nan=0.0) - x[rows].square().sum(1)


def _assign_sparse(
    edges: _Edges, x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor,
    one_to_one: bool,
) -> torch.Tensor:
    """(N,) int64 plan row argmax over the support, made one-to-one when N <= M."""
    n, m = x.shape[0], y.shape[0]
    score = f[edges.row] + g[edges.col] - edges.cost  # log plan entry (times eps)
    choice, value = _edge_argmax(edges, score, torch.arange(n, device=x.device), None)
    taken = torch.zeros(m, dtype=torch.bool, device=x.device)
    empty = torch.nonzero(choice < 0).flatten()
    if empty.numel() > 0:  # no finite plan entry on the support (e.g. underflow): look densely
        choice[empty], value[empty] = _best_free(x, y, f, g, empty, taken)
    if not one_to_one or n > m:
        return choice
    pending = torch.arange(n, device=x.device)
    rounds = 0
    while pending.numel() > 0:
        rounds += 1
        won = _winners(choice[pending], value[pending], m)
        taken[choice[pending[won]]] = True
        pending = pending[~won]
        if pending.numel() == 0:
            break
        c, v = _edge_argmax(edges, score, pending, taken)
        choice[pending], value[pending] = c, v
        # Sources whose candidates are all taken look at every free target.
        stuck = pending[c < 0]
        if stuck.numel() > 0:
            choice[stuck], value[stuck] = _best_free(x, y, f, g, stuck, taken)
    log.debug("one-to-one fix-up took %d rounds", rounds)
    return choice


def _compiled(config: SinkhornConfig, x: torch.Tensor) -> bool:
    return config.kernels == "auto" and x.device.type == "cpu"


def _np(t: torch.Tensor, dtype: type) -> np.ndarray:
    return np.ascontiguousarray(t.numpy(), dtype=dtype)


def _neighbours(
    points: torch.Tensor, queries: list[torch.Tensor], ks: list[int], config: SinkhornConfig
) -> torch.Tensor:
    """``_knn``, compiled on CPU (a grid search; the same neighbours up to ties)."""
    if not _compiled(config, points):
        return _knn(points, queries, ks)
    sinkhorn_kernels.use_threads(torch.get_num_threads())
    pts = _np(points, np.float32)
    grid = sinkhorn_kernels.grid(pts)
    found = [sinkhorn_kernels.knn(pts, *grid, _np(q, np.float32), k)
             for q, k in zip(queries, ks) if k > 0]
    return torch.from_numpy(np.concatenate(found, axis=1))


def _support(
    x: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
    config: SinkhornConfig,
) -> _Edges:
    """``_edges``, compiled on CPU (``SinkhornConfig.kernels``)."""
    if not _compiled(config, x):
        return _edges(x, y, rows, cols)
    arrays = sinkhorn_kernels.support(
        _np(rows, np.int64), _np(cols, np.int64), _np(x, np.float32), _np(y, np.float32))
    return _Edges(*(torch.from_numpy(a) for a in arrays))


def _sparse_solve(
    edges: _Edges, a: torch.Tensor, b: torch.Tensor, g: torch.Tensor, epsilons: list[float],
    config: SinkhornConfig,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``_solve_sparse``, compiled on CPU."""
    if not _compiled(config, a):
        return _solve_sparse(edges, a, b, g, epsilons, config)
    sinkhorn_kernels.use_threads(torch.get_num_threads())
    f, g, iterations = sinkhorn_kernels.solve(
        edges.crow.numpy(), edges.col.numpy(), _np(edges.cost, np.float32),
        edges.t_crow.numpy(), edges.t_col.numpy(), _np(edges.t_cost, np.float32),
        _np(a, np.float32), _np(b, np.float32), _np(g, np.float32),
        np.asarray(epsilons, dtype=np.float64),
        config.stage_iterations, config.iterations, config.tolerance, config.over_relaxation,
        torch.get_num_threads(),
    )
    return torch.from_numpy(f), torch.from_numpy(g), int(iterations)


def _sparse_assign(
    edges: _Edges, x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor,
    config: SinkhornConfig,
) -> torch.Tensor:
    """``_assign_sparse``, compiled on CPU."""
    if not _compiled(config, x):
        return _assign_sparse(edges, x, y, f, g, config.one_to_one)
    choice, rounds = sinkhorn_kernels.assign(
        edges.crow.numpy(), edges.col.numpy(), _np(edges.cost, np.float32), _np(x, np.float32),
        _np(y, np.float32), _np(f, np.float32), _np(g, np.float32), config.one_to_one,
    )
    if rounds < 0:
        raise ImgError("Sinkhorn assignment produced non-finite plan values")
    log.debug("one-to-one fix-up took %d rounds", rounds)
    return torch.from_numpy(choice)


def _finite(*tensors: torch.Tensor) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)


def _converged(edges: _Edges, f: torch.Tensor, g: torch.Tensor, config: SinkhornConfig) -> bool:
    """Whether a sparse solve's potentials are finite and its plan's row sums (1 per source)
    are within ``_WARM_TOLERANCE_FACTOR`` x ``config.tolerance`` on average."""
    if not _finite(f, g):
        return False
    logp = ((f[edges.row] + g[edges.col] - edges.cost) / config.epsilon).clamp_(max=60.0)
    rows = torch.zeros_like(f).index_add_(0, edges.row, logp.exp_())
    return float((rows - 1.0).abs().mean()) <= _WARM_TOLERANCE_FACTOR * config.tolerance


def _problem(
    x: torch.Tensor, y: torch.Tensor, config: SinkhornConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched float32 sets (1, N, 3), (1, M, 3), masks and scale (1,) of one problem."""
    xb = x.detach().to(torch.float32)[None]
    yb = y.detach().to(torch.float32)[None]
    mx = torch.ones(xb.shape[:2], dtype=torch.bool, device=x.device)
    my = torch.ones(yb.shape[:2], dtype=torch.bool, device=y.device)
    if config.normalise:
        xb, yb, scale = _normalise(xb, yb, mx, my)
    else:
        scale = torch.ones(1, device=x.device)
    return xb, yb, mx, my, scale


def match(
    x: torch.Tensor,
    y: torch.Tensor,
    config: SinkhornConfig | None = None,
    warm: SinkhornState | None = None,
) -> Match:
    """Sinkhorn correspondence of each source point to a target point.

    Args:
        x: (N, 3) float sources. y: (M, 3) float targets, on the same device.
        config: solver parameters (defaults: ``SinkhornConfig()``).
        warm: state of a previous solve with the same targets (same M); its target potential
            starts the solve at the final epsilon. Ignored when M differs.

    Returns:
        ``Match`` with the (N,) partner indices, their mean distance and the new state.
    """
    config = config or SinkhornConfig()
    _check_points("x", x)
    _check_points("y", y)
    _check_config(config)
    if x.device != y.device:
        raise InputError(f"x is on {x.device} but y is on {y.device}")
    n, m = x.shape[0], y.shape[0]
    with torch.no_grad():
        xb, yb, mx, my, scale = _problem(x, y, config)
        g0 = None
        if warm is not None and warm.g.shape == (m,) and _finite(warm.g):
            ratio = warm.scale / float(scale[0])
            g0 = warm.g.to(device=y.device, dtype=torch.float32) * ratio**2
        elif warm is not None:
            log.debug("warm start ignored: %d targets, state has %d (%s)", m, warm.g.shape[0],
                      "finite" if _finite(warm.g) else "not finite")
        if n * m <= config.dense_limit:
            if g0 is None:
                epsilons = _schedule(config.epsilon_start, config.epsilon, config.scaling)
                g_init = torch.zeros_like(my, dtype=torch.float32)
            else:
                epsilons, g_init = [config.epsilon], g0[None]
            f, g, iterations = _solve(xb, yb, mx, my, g_init, epsilons, config)
            index = _assign(xb, yb, mx, my, f, g, config.one_to_one)[0]
            f, g = f[0], g[0]
            support, edges, reused = None, None, 0
        else:
            reuse = (
                g0 is not None and isinstance(warm.edges, _Edges)
                and warm.reused < config.support_reuse
                and warm.edges.crow.shape[0] == n + 1 and warm.edges.t_crow.shape[0] == m + 1
            )
            if reuse:
                edges = _repriced(warm.edges, xb[0], yb[0])
                f, g, iterations = _sparse_solve(
                    edges, torch.ones(n, device=x.device), torch.full((m,), n / m, device=x.device),
                    g0, [config.epsilon], config,
                )
                reused = warm.reused + 1
            else:
                edges, f, g, iterations = _multiscale(xb[0], yb[0], g0, config)
                reused = 0
            if g0 is not None and not _converged(edges, f, g, config):
                # A warm potential that does not fit the support can overflow float32 or stall
                # (Max Planck: from the 15th global step on, every later solve inherited NaN
                # potentials and the match fell back to nearest free targets). Solve cold.
                log.debug("warm Sinkhorn solve did not converge; solving cold")
                edges, f, g, iterations = _multiscale(xb[0], yb[0], None, config)
                reused = 0
            index = _sparse_assign(edges, xb[0], yb[0], f, g, config)
            support = (edges.row, edges.col)
        cost = float((x.detach() - y.detach()[index]).norm(dim=1).mean())
    state = SinkhornState(f=f, g=g, epsilon=config.epsilon, scale=float(scale[0]),
                          iterations=iterations, support=support, reused=reused, edges=edges)
    return Match(index=index, cost=cost, state=state)


def match_batched(
    xs: list[torch.Tensor],
    ys: list[torch.Tensor],
    config: SinkhornConfig | None = None,
) -> list[torch.Tensor]:
    """Solve many small independent problems as one padded dense batch.

    Args:
        xs: B source sets (Ni, 3). ys: B target sets (Mi, 3), same device.
        config: solver parameters, shared by all problems.

    Returns:
        B int64 tensors (Ni,): index into ``ys[i]`` of each source's partner.
    """
    config = config or SinkhornConfig()
    _check_config(config)
    if len(xs) != len(ys):
        raise InputError(f"got {len(xs)} source sets but {len(ys)} target sets")
    if not xs:
        return []
    for i, (x, y) in enumerate(zip(xs, ys)):
        _check_points(f"xs[{i}]", x)
        _check_points(f"ys[{i}]", y)
    with torch.no_grad():
        xb, mx = _pad([x.detach().float() for x in xs])
        yb, my = _pad([y.detach().float() for y in ys])
        if config.normalise:
            xb, yb, _ = _normalise(xb, yb, mx, my)
        epsilons = _schedule(config.epsilon_start, config.epsilon, config.scaling)
        g_init = torch.zeros_like(my, dtype=torch.float32)
        f, g, _ = _solve(xb, yb, mx, my, g_init, epsilons, config)
        index = _assign(xb, yb, mx, my, f, g, config.one_to_one)
    return [index[i, : x.shape[0]] for i, x in enumerate(xs)]


def plan_cost(
    x: torch.Tensor, y: torch.Tensor, state: SinkhornState, config: SinkhornConfig | None = None
) -> float:
    """Mean Euclidean distance under the soft plan of ``state`` (float64; for checks).

    The plan is exp((f_i + g_j - |x_i - y_j|^2) / eps) normalised to mass 1, over the sparse
    support of a multiscale solve (its potentials mean nothing elsewhere) or over all pairs.

    Args:
        x: (N, 3), y: (M, 3), config: the sets and configuration the state was solved with.
    """
    with torch.no_grad():
        xb, yb, _, _, _ = _problem(x, y, config or SinkhornConfig())
        xd, yd = xb[0].double(), yb[0].double()
        f, g = state.f.double(), state.g.double()
        if state.support is None:
            rows = torch.arange(len(xd)).repeat_interleave(len(yd))
            cols = torch.arange(len(yd)).repeat(len(xd))
        else:
            rows, cols = state.support
        logp = (f[rows] + g[cols] - (xd[rows] - yd[cols]).square().sum(1)) / state.epsilon
        plan = torch.softmax(logp, 0)
        dist = (x.detach().double()[rows] - y.detach().double()[cols]).norm(dim=1)
        return float((plan * dist).sum())
