"""Sinkhorn correspondences between two point sets (entropic optimal transport, Cuturi 2013).

Used by global mapping at every training step (N = M ~ 2,500 points) and once per local
mesh by coarse/fine mapping (many small ragged problems, solved as one padded batch).

Choices (measured with ``python -m img_core.bench_sinkhorn``, see its table):

* Both sets are normalised jointly (same centre and scale) into the unit sphere, so ``epsilon``
  is in units of squared normalised distance, as in the authors' reference (eps = 1e-3).
* Cost is the squared distance. It is never stored: the stabilised kernel
  ``exp((f_i + g_j - |x_i - y_j|^2) / eps)`` is a rank-5 matrix product followed by one in-place
  ``exp``, i.e. two passes over one (N, M) buffer per epsilon stage.
* Kernel-domain iterations (two mat-vecs each) with the potentials absorbed into the kernel at
  every epsilon stage (Schmitzer's log-stabilisation): a log-domain iteration costs a
  ``logsumexp`` pass (exp of N*M entries) per half-step, about 10x a mat-vec on CPU.
* Epsilon scaling from ``epsilon_start`` down to ``epsilon`` with a few iterations per stage,
  then iterations at the final epsilon until the row marginals are within ``tolerance``.
* Mass is normalised so that every source has mass 1 (targets N/M): a sharp plan then has
  entries ~1, so the absorbed kernel stays in float32 range across epsilon stages.
* Warm start: only the target potential ``g`` is reused (the source set may be resampled
  between training steps); a warm solve runs at the final epsilon only.
* The match is the row argmax of the plan, then, when N <= M, a greedy fix-up makes it
  one-to-one: a target claimed by several sources keeps the one with the largest plan entry and
  the others take their best free target, repeated until no target is claimed twice.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from img_core.errors import InputError

log = logging.getLogger(__name__)

_MASKED = -1.0e5  # kernel exponent of padded entries: exp() gives exactly 0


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
    tolerance: float = 1e-2
    """Stop when the mean absolute row-marginal error (relative to the mass) is below this."""
    one_to_one: bool = True
    """Fix up the row argmax so that no target is used twice (only possible when N <= M)."""
    normalise: bool = True
    """Centre and scale both sets jointly into the unit sphere before solving."""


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


def _schedule(config: SinkhornConfig) -> list[float]:
    """Epsilons of the cold-start schedule, ending exactly at ``config.epsilon``."""
    stages = math.ceil(
        math.log(config.epsilon / config.epsilon_start) / math.log(config.scaling) - 1e-9
    )
    return [
        max(config.epsilon_start * config.scaling**k, config.epsilon) for k in range(stages)
    ] + [config.epsilon]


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
    g0: torch.Tensor | None,
    config: SinkhornConfig,
) -> tuple[torch.Tensor, torch.Tensor, float, int]:
    """Balanced Sinkhorn on normalised padded sets.

    Args:
        x: (B, N, 3) float32 sources, y: (B, M, 3) float32 targets (padded entries arbitrary).
        mx: (B, N) bool valid sources, my: (B, M) bool valid targets.
        g0: (B, M) warm-start target potential, or None for a cold start.

    Returns:
        f (B, N), g (B, M) potentials (0 at padded entries), final epsilon, iterations run.
    """
    a = mx.float()
    b = my.float() * (mx.sum(1, keepdim=True) / my.sum(1, keepdim=True).clamp_min(1))
    # Padded entries get a hugely negative potential so that their kernel entries are 0.
    pad_f = torch.where(mx, 0.0, _MASKED)
    pad_g = torch.where(my, 0.0, _MASKED)
    f = torch.zeros_like(a)
    g = torch.zeros_like(b) if g0 is None else torch.where(my, g0, 0.0)
    epsilons = [config.epsilon] if g0 is not None else _schedule(config)
    buffer = None
    iterations = 0
    tiny = torch.finfo(torch.float32).tiny
    for stage, eps in enumerate(epsilons):
        last = stage == len(epsilons) - 1
        kernel = _kernel(x, y, f + pad_f * eps, g + pad_g * eps, eps, buffer)
        buffer = kernel
        v = torch.ones_like(b)
        u = torch.ones_like(a)
        for it in range(config.iterations if last else config.stage_iterations):
            kv = torch.bmm(kernel, v[..., None])[..., 0]
            if last and it > 0:
                err = ((u * kv - a).abs().sum(1) / a.sum(1)).max()
                if float(err) < config.tolerance:
                    break
            u = a / kv.clamp_min(tiny)
            ktu = torch.bmm(kernel.transpose(1, 2), u[..., None])[..., 0]
            v = b / ktu.clamp_min(tiny)
            iterations += 1
        f = torch.where(mx, f + eps * u.clamp_min(tiny).log(), 0.0)
        g = torch.where(my, g + eps * v.clamp_min(tiny).log(), 0.0)
    return f, g, epsilons[-1], iterations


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
    batch, n, _ = x.shape
    m = y.shape[1]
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
        top = torch.full((batch * m,), -math.inf, device=x.device)
        top.scatter_reduce_(0, target, value[pending], reduce="amax")
        is_top = value[pending] >= top[target]
        # Ties: the lowest pending position wins.
        first = torch.full((batch * m,), pending.numel(), dtype=torch.long, device=x.device)
        position = torch.arange(pending.numel(), device=x.device)
        first.scatter_reduce_(0, target[is_top], position[is_top], reduce="amin")
        won = position == first[target]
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
    with torch.no_grad():
        xb, yb, mx, my, scale = _problem(x, y, config)
        g0 = None
        if warm is not None and warm.g.shape == (y.shape[0],):
            ratio = warm.scale / float(scale[0])
            g0 = warm.g.to(device=y.device, dtype=torch.float32)[None] * ratio**2
        elif warm is not None:
            log.debug("warm start ignored: %d targets, state has %d", y.shape[0], warm.g.shape[0])
        f, g, eps, iterations = _solve(xb, yb, mx, my, g0, config)
        index = _assign(xb, yb, mx, my, f, g, config.one_to_one)[0]
        cost = float((x.detach() - y.detach()[index]).norm(dim=1).mean())
    state = SinkhornState(f=f[0], g=g[0], epsilon=eps, scale=float(scale[0]),
                          iterations=iterations)
    return Match(index=index, cost=cost, state=state)


def match_batched(
    xs: list[torch.Tensor],
    ys: list[torch.Tensor],
    config: SinkhornConfig | None = None,
) -> list[torch.Tensor]:
    """Solve many small independent problems as one padded batch.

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
        f, g, _, _ = _solve(xb, yb, mx, my, None, config)
        index = _assign(xb, yb, mx, my, f, g, config.one_to_one)
    return [index[i, : x.shape[0]] for i, x in enumerate(xs)]


def plan_cost(
    x: torch.Tensor, y: torch.Tensor, state: SinkhornState, config: SinkhornConfig | None = None
) -> float:
    """Mean Euclidean distance under the soft plan of ``state`` (dense, float64; for checks).

    Args:
        x: (N, 3), y: (M, 3), config: the sets and configuration the state was solved with.
    """
    with torch.no_grad():
        xb, yb, _, _, _ = _problem(x, y, config or SinkhornConfig())
        xd, yd = xb[0].double(), yb[0].double()
        sq = torch.cdist(xd, yd).square()
        logp = (state.f.double()[:, None] + state.g.double()[None] - sq) / state.epsilon
        plan = torch.softmax(logp.flatten(), 0).view_as(sq)
        dist = torch.cdist(x.detach().double(), y.detach().double())
        return float((plan * dist).sum())
