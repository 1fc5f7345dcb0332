"""Parameters and results of the Sinkhorn matching: :class:`SinkhornConfig` (with its checks
and epsilon schedule), the reusable :class:`SinkhornState` and the :class:`Match`."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import torch

from img_core.errors import InputError

log = logging.getLogger(__name__)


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
    (``img_core.transport.kernels``);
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


def check_points(name: str, points: torch.Tensor) -> None:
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


def check_config(config: SinkhornConfig) -> None:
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


def schedule(start: float, end: float, scaling: float) -> list[float]:
    """Geometric epsilons from ``start`` down to exactly ``end`` ([end] if start <= end)."""
    if start <= end:
        return [end]
    stages = math.ceil(math.log(end / start) / math.log(scaling) - 1e-9)
    return [max(start * scaling**k, end) for k in range(stages)] + [end]
