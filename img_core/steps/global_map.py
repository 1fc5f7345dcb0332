"""Step 1, global mapping: one MLP maps the beta_1-enlarged sphere onto the cloud, giving R1."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from img_core.errors import InputError
from img_core.geometry.mesh_ops import vertex_normals
from img_core.geometry.sampling import fibonacci_sphere
from img_core.reference import ReferenceMesh
from img_core.training.mlp import BatchedMLP, FixedTargets, Progress, train_fixed
from img_core.training.optim import CosineDecay, adam
from img_core.transport.sinkhorn import SinkhornConfig, SinkhornState, match

log = logging.getLogger(__name__)

Snapshot = Callable[[int, np.ndarray], None]
"""Called as ``snapshot(step, vertices)`` with the mesh (V, 3), normalised frame, after a
training step; it only looks (the mesh is evaluated without gradients, no random draw)."""


@dataclass(frozen=True)
class GlobalConfig:
    """Hyperparameters of global mapping."""

    beta: float = 5.0
    """beta_1: radius of the sphere the training samples lie on (the cloud is inside radius 1);
    5 as in the authors' demo for clean clouds, clearly better than 2 on the bunny."""
    epochs: int = 800
    """Training steps; the Sinkhorn matching is solved again after every step. 800 (the
    authors' demo: 600): R1 kept improving up to 800 at 36,002 vertices, and the bfloat16 steps
    make them affordable."""
    lr: float = 1e-3
    """Adam learning rate."""
    lr_final: float = 1e-4
    """Learning rate reached by cosine decay at the last step."""
    check_epochs: int = 40
    """Steps after which the normal check runs (and at the end)."""
    max_restarts: int = 3
    """Re-initialisations allowed when the normal check fails."""
    init: str = "ellipsoid"
    """``ellipsoid``: before the Sinkhorn training, fit f1 to map the sphere onto the cloud's
    principal ellipsoid (``init_epochs`` steps on fixed targets, ``init_samples`` samples), so
    that the first matchings pair up points in roughly the right directions. ``random``: start
    from the random initialisation, as in the paper."""
    init_epochs: int = 60
    """Steps of the ellipsoid fit."""
    init_samples: int = 500
    """Sphere samples of the ellipsoid fit."""
    rotate_samples: bool = True
    """Turn the |Pi| Fibonacci samples by a fresh uniformly random rotation before every step,
    and solve each step's matching cold (a warm start's potentials belong to the previous
    samples). False: the paper's fixed samples with warm-started matchings, which fit f1 at
    those samples only, so that a dense R1 spans the gaps between samples matched to different
    parts of the cloud (the webs between the bunny's ears). Figures: docs/benchmark-history.md."""
    early_share: float = 0.5
    """Share of the steps, from the first, that train on ``early_samples`` x |Pi| rotated
    sphere samples instead of |Pi| (with ``rotate_samples`` only); 0: every step on |Pi|. The
    early steps set the shape's layout, which fewer samples fit as well; the last steps, on all
    |Pi|, fit the detail. Global mapping takes about a quarter less at the same accuracy."""
    early_samples: float = 0.5
    """Sphere samples of the early steps as a share of |Pi|, in (0, 1] (see ``early_share``)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.early_share < 1.0:
            raise InputError(f"global early_share must be in [0, 1), got {self.early_share}")
        if not 0.0 < self.early_samples <= 1.0:
            raise InputError(f"global early_samples must be in (0, 1], got {self.early_samples}")


@dataclass(frozen=True)
class GlobalResult:
    """R1 in the normalised frame: ``vertices`` (V, 3), the final loss and the restarts used."""

    vertices: np.ndarray
    loss: float
    restarts: int
    normal_agreement: float
    losses: tuple[float, ...]


def normal_agreement(before: np.ndarray, after: np.ndarray, faces: np.ndarray) -> float:
    """Mean dot product of vertex normals before and after mapping (<= 0: flipped or twisted)."""
    return float(np.mean(np.sum(vertex_normals(before, faces) * vertex_normals(after, faces), 1)))


def principal_ellipsoid(points: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Points of the cloud's principal ellipsoid in the unit ``directions`` (n, 3).

    Centre: the cloud's mean; axes: its principal directions, semi-axes sqrt(3 lambda_k) (those
    of an ellipsoid surface whose points have the cloud's covariance).
    """
    centre = points.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((points - centre).T))
    axes = np.sqrt(3.0 * np.clip(evals, 1e-12, None))
    return centre + ((directions @ evecs) * axes) @ evecs.T


def random_rotation(generator: torch.Generator) -> torch.Tensor:
    """(3, 3) float32 rotation drawn uniformly (from a normalised Gaussian quaternion)."""
    w, x, y, z = torch.randn(4, generator=generator, dtype=torch.float64).tolist()
    return torch.from_numpy(Rotation.from_quat([x, y, z, w]).as_matrix()).float()


def _fit_ellipsoid(
    model: BatchedMLP, points: np.ndarray, config: GlobalConfig, device: torch.device
) -> None:
    """Train f1 on fixed targets: beta_1 * s -> the principal ellipsoid in direction s."""
    if config.init_epochs <= 0:
        return
    dirs = fibonacci_sphere(config.init_samples)
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)[None]  # noqa: E731
    data = FixedTargets(
        as_t(config.beta * dirs),
        as_t(principal_ellipsoid(points, dirs)),
        torch.full((1, len(dirs)), 1.0 / len(dirs), device=device),
    )
    train_fixed(model, data, config.init_epochs, config.lr)


def _map_vertices(model: BatchedMLP, inputs: np.ndarray, device: torch.device) -> np.ndarray:
    with torch.no_grad():
        x = torch.as_tensor(inputs, dtype=torch.float32, device=device)[None]
        return model(x)[0].double().cpu().numpy()


def global_mapping(
    points: np.ndarray,
    reference: ReferenceMesh,
    config: GlobalConfig,
    sinkhorn: SinkhornConfig,
    generator: torch.Generator,
    device: torch.device,
    progress: Progress | None = None,
    hidden_dtype: torch.dtype | None = None,
    snapshot: tuple[Snapshot, int] | None = None,
) -> GlobalResult:
    """Fit f1 so that f1(beta_1 * sphere samples) matches ``points`` (N, 3), normalised frame.

    Returns R1 = f1(beta_1 * V0). When the normal check fails (mean normal agreement <= 0), the
    network is re-initialised and retrained, at most ``config.max_restarts`` times.
    ``hidden_dtype``: see :class:`BatchedMLP` (None: float32 throughout). ``snapshot``: a
    :data:`Snapshot` and N, to be shown the mesh every N training steps (a viewer's timeline).
    """
    if config.init not in ("ellipsoid", "random"):
        raise InputError(f"global init must be 'ellipsoid' or 'random', got {config.init!r}")
    target = torch.as_tensor(points, dtype=torch.float32, device=device)
    samples = torch.as_tensor(
        fibonacci_sphere(len(points), config.beta), dtype=torch.float32, device=device
    )[None]
    early = torch.as_tensor(
        fibonacci_sphere(max(1, round(config.early_samples * len(points))), config.beta),
        dtype=torch.float32, device=device,
    )[None]
    ref_inputs = config.beta * reference.vertices
    restarts = 0
    while True:
        model = BatchedMLP(1, generator=generator, device=device, hidden_dtype=hidden_dtype)
        if config.init == "ellipsoid":
            _fit_ellipsoid(model, points, config, device)
        ok, loss, losses, agreement = _train(
            model, (early, samples), target, reference, ref_inputs, config, sinkhorn, device,
            progress, generator, snapshot,
        )
        if ok or restarts >= config.max_restarts:
            if not ok:
                log.warning("global mapping: normals still flipped after %d restarts", restarts)
            break
        restarts += 1
        log.info("global mapping: normal check failed (%.3f); restart %d", agreement, restarts)
    vertices = _map_vertices(model, ref_inputs, device)
    return GlobalResult(
        vertices=vertices,
        loss=loss,
        restarts=restarts,
        normal_agreement=agreement,
        losses=tuple(losses),
    )


def _train(
    model: BatchedMLP,
    sample_sets: tuple[torch.Tensor, torch.Tensor],
    target: torch.Tensor,
    reference: ReferenceMesh,
    ref_inputs: np.ndarray,
    config: GlobalConfig,
    sinkhorn: SinkhornConfig,
    device: torch.device,
    progress: Progress | None,
    generator: torch.Generator,
    snapshot: tuple[Snapshot, int] | None = None,
) -> tuple[bool, float, list[float], float]:
    opt = adam(model.parameters(), config.lr)
    sched = CosineDecay(opt, config.epochs, config.lr_final)
    warm: SinkhornState | None = None
    losses: list[float] = []
    best: tuple[float, list[torch.Tensor] | None] = (float("inf"), None)
    agreement = 1.0
    early_steps = round(config.early_share * config.epochs) if config.rotate_samples else 0
    for epoch in range(config.epochs):
        opt.zero_grad(set_to_none=True)
        samples = sample_sets[0] if epoch < early_steps else sample_sets[1]
        if config.rotate_samples:
            out = model(samples @ random_rotation(generator).to(device))[0]
        else:
            out = model(samples)[0]
        m = match(out.detach(), target, sinkhorn, None if config.rotate_samples else warm)
        warm = m.state
        loss = torch.linalg.vector_norm(out - target[m.index], dim=1).mean()
        loss.backward()
        value = float(loss.detach())
        losses.append(value)
        if epoch >= early_steps and value < best[0]:
            best = (value, [p.detach().clone() for p in model.parameters()])
        opt.step()
        sched.step()
        if progress is not None:
            progress("global", epoch + 1, config.epochs)
        if snapshot is not None and (epoch + 1) % snapshot[1] == 0:
            snapshot[0](epoch + 1, _map_vertices(model, ref_inputs, device))
        if epoch + 1 == config.check_epochs:
            agreement = normal_agreement(
                reference.vertices, _map_vertices(model, ref_inputs, device), reference.faces
            )
            if agreement <= 0:
                return False, value, losses, agreement
    if best[1] is not None:
        with torch.no_grad():
            for p, b in zip(model.parameters(), best[1]):
                p.copy_(b)
    agreement = normal_agreement(
        reference.vertices, _map_vertices(model, ref_inputs, device), reference.faces
    )
    return agreement > 0, best[0], losses, agreement
