"""The match from a Sinkhorn plan: each source's row argmax, made one-to-one when N <= M.

The fix-up is greedy: a target claimed by several sources keeps the one with the largest plan
entry and the others take their best free target, until no target is claimed twice (it costs
0-2 % over the plain argmax). For N > M the plain row argmax is returned.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch

from img_core.errors import ImgError
from img_core.transport import kernels as sinkhorn_kernels
from img_core.transport.config import SinkhornConfig
from img_core.transport.dense import plan_scores
from img_core.transport.multiscale import Edges, host, use_kernels

log = logging.getLogger(__name__)


def assign_dense(
    x: torch.Tensor, y: torch.Tensor, mx: torch.Tensor, my: torch.Tensor,
    f: torch.Tensor, g: torch.Tensor, one_to_one: bool,
) -> torch.Tensor:
    """(B, N) int64 target index of each source: plan row argmax, then a one-to-one fix-up."""
    batch, m = x.shape[0], y.shape[1]
    best, index = plan_scores(x, y, g, my, None).max(2)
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
    edges: Edges, score: torch.Tensor, rows: torch.Tensor, taken: torch.Tensor | None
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
    edges: Edges, x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor,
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


def sparse_assign(
    edges: Edges, x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor,
    config: SinkhornConfig,
) -> torch.Tensor:
    """``_assign_sparse``, compiled on CPU."""
    if not use_kernels(config, x):
        return _assign_sparse(edges, x, y, f, g, config.one_to_one)
    choice, rounds = sinkhorn_kernels.assign(
        edges.crow.numpy(), edges.col.numpy(), host(edges.cost, np.float32), host(x, np.float32),
        host(y, np.float32), host(f, np.float32), host(g, np.float32), config.one_to_one,
    )
    if rounds < 0:
        raise ImgError("Sinkhorn assignment produced non-finite plan values")
    log.debug("one-to-one fix-up took %d rounds", rounds)
    return torch.from_numpy(choice)
