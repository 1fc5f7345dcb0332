"""Dense Sinkhorn on a padded batch of problems: the small ragged ones of the local meshes, and
the coarse solve between cell centroids of a large problem.

Both sets are normalised jointly into the unit sphere, so ``epsilon`` is in squared normalised
distance (the authors' reference: 1e-3); the cost is the squared distance. Iterations run in
the kernel domain with the potentials absorbed into the kernel at every epsilon stage
(log-stabilisation), epsilon shrinking by ``scaling``, then over-relaxed iterations at the final
epsilon until the row marginals are within ``tolerance``. Mass 1 per source keeps a sharp plan's
entries near 1, inside float32; exponents are clamped to [-80, 60], torch's exp being slow below
about -87.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import torch

from img_core.transport.config import SinkhornConfig

log = logging.getLogger(__name__)


_MASKED = -1.0e5  # potential of padded entries: their kernel entries are negligible


TINY = torch.finfo(torch.float32).tiny


def pad(sets: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, L, 3) zero-padded points and (B, L) validity mask of ragged (Li, 3) sets."""
    size = max(s.shape[0] for s in sets)
    out = sets[0].new_zeros((len(sets), size, 3), dtype=torch.float32)
    mask = torch.zeros((len(sets), size), dtype=torch.bool, device=sets[0].device)
    for b, s in enumerate(sets):
        out[b, : s.shape[0]] = s
        mask[b, : s.shape[0]] = True
    return out, mask


def normalise_jointly(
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


def dense_kernel(
    x: torch.Tensor, y: torch.Tensor, f: torch.Tensor, g: torch.Tensor, eps: float,
    out: torch.Tensor | None,
) -> torch.Tensor:
    """(B, N, M) stabilised kernel exp((f_i + g_j - C_ij) / eps), written into ``out``."""
    left, right = _factors(x, y, f, g, eps)
    out = torch.bmm(left, right.transpose(1, 2), out=out)
    # torch's vectorised exp takes a slow path below about -87: clamp into its fast range.
    return out.clamp_(min=-80.0, max=60.0).exp_()


def solve_dense(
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
    f = torch.where(mx, -plan_scores(x, y, g, my, None).amax(2) + x.square().sum(2), 0.0)
    buffer = None
    iterations = 0
    for stage, eps in enumerate(epsilons):
        last = stage == len(epsilons) - 1
        kernel = dense_kernel(x, y, f + pad_f * eps, g + pad_g * eps, eps, buffer)
        buffer = kernel
        u, v, done = scaling_iterations(
            # Row-vector products: several times faster than bmm with a column vector.
            lambda w, k=kernel: torch.bmm(w[:, None], k.transpose(1, 2))[:, 0],  # type: ignore[misc]
            lambda w, k=kernel: torch.bmm(w[:, None], k)[:, 0],  # type: ignore[misc]
            a, b, config.iterations if last else config.stage_iterations,
            config.tolerance if last else None, config.over_relaxation if last else 1.0,
        )
        iterations += done
        f = torch.where(mx, f + eps * u.clamp_min(TINY).log(), 0.0)
        g = torch.where(my, g + eps * v.clamp_min(TINY).log(), 0.0)
    return f, g, iterations


def scaling_iterations(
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
        u_new = a / kv.clamp_min(TINY)
        u = u_new if relax is None else torch.where(a > 0, u_new.pow(relax) * u.pow(1 - relax), 0)
        v_new = b / ktmv(u).clamp_min(TINY)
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


def plan_scores(
    x: torch.Tensor, y: torch.Tensor, g: torch.Tensor, my: torch.Tensor, out: torch.Tensor | None
) -> torch.Tensor:
    """(B, N, M) g_j - |y_j|^2 + 2 x_i.y_j: the row-wise order of the plan entries."""
    left = torch.cat([2.0 * x, torch.ones_like(x[..., :1])], dim=2)
    right = torch.cat([y, torch.where(my, g - y.square().sum(2), -math.inf)[..., None]], dim=2)
    return torch.bmm(left, right.transpose(1, 2), out=out)
