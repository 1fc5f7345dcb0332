"""Sinkhorn correspondences between two point sets (entropic optimal transport, Cuturi 2013).

:func:`match` solves one problem (global mapping, every step, warm-started from the last; large
problems go multiscale) and :func:`match_batched` many small ragged ones as one padded dense
batch (coarse and fine mapping, once per local mesh). Speed and accuracy figures:
docs/benchmark-history.md, "Sinkhorn"; ``python -m img_core.bench.sinkhorn`` measures them.
"""

from __future__ import annotations

import logging

import torch

from img_core.errors import InputError
from img_core.transport.assignment import assign_dense, sparse_assign
from img_core.transport.config import (
    Match,
    SinkhornConfig,
    SinkhornState,
    check_config,
    check_points,
    schedule,
)
from img_core.transport.dense import normalise_jointly, pad, solve_dense
from img_core.transport.multiscale import (
    Edges,
    all_finite,
    converged,
    repriced,
    solve_multiscale,
    sparse_solve,
)

log = logging.getLogger(__name__)


def _problem(
    x: torch.Tensor, y: torch.Tensor, config: SinkhornConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched float32 sets (1, N, 3), (1, M, 3), masks and scale (1,) of one problem."""
    xb = x.detach().to(torch.float32)[None]
    yb = y.detach().to(torch.float32)[None]
    mx = torch.ones(xb.shape[:2], dtype=torch.bool, device=x.device)
    my = torch.ones(yb.shape[:2], dtype=torch.bool, device=y.device)
    if config.normalise:
        xb, yb, scale = normalise_jointly(xb, yb, mx, my)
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
    check_points("x", x)
    check_points("y", y)
    check_config(config)
    if x.device != y.device:
        raise InputError(f"x is on {x.device} but y is on {y.device}")
    n, m = x.shape[0], y.shape[0]
    with torch.no_grad():
        xb, yb, mx, my, scale = _problem(x, y, config)
        g0 = None
        if warm is not None and warm.g.shape == (m,) and all_finite(warm.g):
            ratio = warm.scale / float(scale[0])
            g0 = warm.g.to(device=y.device, dtype=torch.float32) * ratio**2
        elif warm is not None:
            log.debug("warm start ignored: %d targets, state has %d (%s)", m, warm.g.shape[0],
                      "finite" if all_finite(warm.g) else "not finite")
        if n * m <= config.dense_limit:
            if g0 is None:
                epsilons = schedule(config.epsilon_start, config.epsilon, config.scaling)
                g_init = torch.zeros_like(my, dtype=torch.float32)
            else:
                epsilons, g_init = [config.epsilon], g0[None]
            f, g, iterations = solve_dense(xb, yb, mx, my, g_init, epsilons, config)
            index = assign_dense(xb, yb, mx, my, f, g, config.one_to_one)[0]
            f, g = f[0], g[0]
            support, edges, reused = None, None, 0
        else:
            reuse = (
                g0 is not None and warm is not None and isinstance(warm.edges, Edges)
                and warm.reused < config.support_reuse
                and warm.edges.crow.shape[0] == n + 1 and warm.edges.t_crow.shape[0] == m + 1
            )
            if reuse:
                assert warm is not None and isinstance(warm.edges, Edges) and g0 is not None
                edges = repriced(warm.edges, xb[0], yb[0])
                f, g, iterations = sparse_solve(
                    edges, torch.ones(n, device=x.device), torch.full((m,), n / m, device=x.device),
                    g0, [config.epsilon], config,
                )
                reused = warm.reused + 1
            else:
                edges, f, g, iterations = solve_multiscale(xb[0], yb[0], g0, config)
                reused = 0
            if g0 is not None and not converged(edges, f, g, config):
                # A warm potential that does not fit the support can overflow float32 or stall
                # (Max Planck: from the 15th global step on, every later solve inherited NaN
                # potentials and the match fell back to nearest free targets). Solve cold.
                log.debug("warm Sinkhorn solve did not converge; solving cold")
                edges, f, g, iterations = solve_multiscale(xb[0], yb[0], None, config)
                reused = 0
            index = sparse_assign(edges, xb[0], yb[0], f, g, config)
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
    check_config(config)
    if len(xs) != len(ys):
        raise InputError(f"got {len(xs)} source sets but {len(ys)} target sets")
    if not xs:
        return []
    for i, (x, y) in enumerate(zip(xs, ys)):
        check_points(f"xs[{i}]", x)
        check_points(f"ys[{i}]", y)
    with torch.no_grad():
        xb, mx = pad([x.detach().float() for x in xs])
        yb, my = pad([y.detach().float() for y in ys])
        if config.normalise:
            xb, yb, _ = normalise_jointly(xb, yb, mx, my)
        epsilons = schedule(config.epsilon_start, config.epsilon, config.scaling)
        g_init = torch.zeros_like(my, dtype=torch.float32)
        f, g, _ = solve_dense(xb, yb, mx, my, g_init, epsilons, config)
        index = assign_dense(xb, yb, mx, my, f, g, config.one_to_one)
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


__all__ = ["Match", "SinkhornConfig", "SinkhornState", "match", "match_batched", "plan_cost"]
