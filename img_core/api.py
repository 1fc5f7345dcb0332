"""``generate``: a point cloud in, the isomorphic mesh after each iMG step out."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch

from img_core.config import STAGES, ImgConfig
from img_core.errors import InputError
from img_core.geometry.cloud import measure_cloud
from img_core.geometry.holes import fill_holes
from img_core.geometry.intersections import self_intersections
from img_core.geometry.normalize import Normalization, fit_normalization
from img_core.reference import ReferenceMesh, icosphere_reference
from img_core.steps.coarse_map import coarse_mapping
from img_core.steps.fine.safeguard import untangle
from img_core.steps.global_map import global_mapping
from img_core.training.mlp import Progress
from img_core.validate import check_cloud

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageResult:
    """The mesh after one step: ``vertices`` (V, 3) in the input's units and frame."""

    name: str
    vertices: np.ndarray
    seconds: float
    loss: float
    """Final training loss (mean matched distance, normalised units)."""
    details: dict[str, object] = field(default_factory=dict)
    """Stage facts for the report (lengths such as the fine ``tau_e`` in input units)."""

    def self_intersections(self, faces: np.ndarray) -> int:
        """Intersecting triangle pairs of this stage's mesh: the count :func:`generate` made
        when it weighed the stage's hole fill, or a new count."""
        counted = self.details.get("self_intersections")
        if counted is None:
            return self_intersections(self.vertices, faces)
        return int(cast(int, counted))


@dataclass(frozen=True)
class MeshObserver:
    """Watches the mesh while :func:`generate` trains, for a viewer: ``callback(stage, step,
    vertices)`` with vertices (V, 3) in the input's units and frame, every ``every`` training
    steps of global mapping (the sphere growing onto the object). It never changes the result.
    """

    callback: Callable[[str, int, np.ndarray], None]
    every: int = 20
    """Training steps between two looks (>= 1)."""

    def __post_init__(self) -> None:
        if self.every < 1:
            raise InputError(f"observer every must be >= 1, got {self.every}")


@dataclass(frozen=True)
class Generation:
    """Everything ``generate`` produced; every stage's mesh shares ``faces``."""

    reference: ReferenceMesh
    normalization: Normalization
    stages: tuple[StageResult, ...]
    device: str = "cpu"
    """The torch device that ran the MLPs."""
    precision: str = "float32"
    """Arithmetic of the hidden layers in training steps (``ImgConfig.precision``, resolved)."""

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) triangles of the reference mesh, shared by every output."""
        return self.reference.faces

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) vertices of the last stage's mesh."""
        return self.stages[-1].vertices

    def stage(self, name: str) -> StageResult:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` picks CUDA when available; ``cuda`` without a GPU is an error."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda requested but torch sees no CUDA device")
    if device not in ("cpu", "cuda"):
        raise InputError(f"device must be auto, cpu or cuda, got {device!r}")
    return torch.device(device)


PRECISIONS = ("auto", "float32", "bfloat16")


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX tiles (fast bfloat16 matmuls in oneDNN)."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)  # private in torch 2.x
    try:
        return bool(probe()) if probe is not None else False
    except RuntimeError:
        return False


def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """The hidden layers' training dtype for ``precision`` on ``device`` (None: float32).

    ``auto`` picks bfloat16 only where it was measured to pay, a CPU with AMX tiles (training
    steps two to three times faster; docs/benchmark-history.md); elsewhere it keeps float32, and
    ``bfloat16`` forces it anywhere.
    """
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "bfloat16":
        return torch.bfloat16
    if precision == "auto" and device.type == "cpu" and cpu_has_amx():
        return torch.bfloat16
    return None


def precision_name(hidden_dtype: torch.dtype | None) -> str:
    """``float32`` or ``bfloat16``: the name of a :func:`resolve_precision` result."""
    return "float32" if hidden_dtype is None else str(hidden_dtype).removeprefix("torch.")


def check_stages(stages: Sequence[str]) -> tuple[str, ...]:
    """Stages must be a prefix of global, coarse, fine (each step needs the previous one)."""
    names = tuple(s.strip() for s in stages if s.strip())
    if not names or names != STAGES[: len(names)]:
        raise InputError(
            f"stages must be a prefix of {','.join(STAGES)}, got {','.join(names) or '(none)'}"
        )
    return names


def keep_final_fill(filled: int, unfilled: int, start: Callable[[], int]) -> bool:
    """Whether the hole fill after the last step stays, from self-intersection counts: of the
    filled and the unfilled output, and (called only when needed) of the step's input. It stays
    unless it leaves more than both the unfilled output and the step's input have."""
    return filled <= unfilled or filled <= start()


def hold_back_fill(
    unfilled: np.ndarray, filled: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, int, int]:
    """``filled`` (V, 3) with the fill's moves shrunk around every self-intersection that
    ``unfilled`` lacks (:func:`img_core.steps.fine.safeguard.untangle`). Returns the mesh, the
    vertices still moved and its self-intersection count, at most ``unfilled``'s."""
    guarded, held = untangle(unfilled, filled, faces)
    kept = int((np.abs(guarded - unfilled).max(axis=1) > 0).sum())
    log.info("hole fill held back at %d vertices where it added self-intersections", held)
    return guarded, kept, self_intersections(guarded, faces)


def generate(
    points: np.ndarray,
    reference: ReferenceMesh | None = None,
    stages: Sequence[str] = STAGES,
    config: ImgConfig | None = None,
    seed: int = 0,
    device: str | torch.device = "auto",
    progress: Progress | None = None,
    observer: MeshObserver | None = None,
) -> Generation:
    """Deform ``reference`` (default: 2,562-vertex icosphere) onto ``points`` (N, 3).

    Returns the mesh after each requested stage, in the units and frame of ``points``. The same
    seed on the same hardware, thread count and device gives the same mesh, with or without an
    ``observer`` (:class:`MeshObserver`).
    """
    cfg = config or ImgConfig()
    names = check_stages(stages)
    pts = check_cloud(points)
    ref = reference or icosphere_reference(2562, cfg.tau_a)
    dev = resolve_device(device)
    low = resolve_precision(cfg.precision, dev)
    norm = fit_normalization(pts)
    p = norm.apply(pts)
    gen = torch.Generator().manual_seed(int(seed))
    rng = np.random.default_rng(int(seed))
    results: list[StageResult] = []

    cloud = measure_cloud(p)  # the facts every step uses, measured once

    def filled(vertices: np.ndarray, last: bool, start: np.ndarray | None):
        fill = fill_holes(vertices, ref.faces, p, cloud.spacing, cfg.holes)
        # No step follows the last one's fill to untangle it, so where it tangles the mesh
        # beyond both the step's output and its input (``start``; None: the sphere, which has
        # none) it is held back around the pairs it adds (``untangle``: the count ends at most
        # the unfilled output's) rather than undone: undone whole, the unseen bottom of the
        # iPhone scan sagged. Earlier fills are not held back: that lost more than it saved
        # (docs/benchmark-history.md, "api.generate: the last fill").
        # Returns the mesh, the vertices filled, the hole triangles and, where it was counted
        # here, {"self_intersections": n} of the mesh returned (callers need not count again).
        if last and fill.filled.size:
            after = self_intersections(fill.vertices, ref.faces)
            before = self_intersections(vertices, ref.faces)
            start_count = (lambda: 0) if start is None else (
                lambda: self_intersections(start, ref.faces))
            if not keep_final_fill(after, before, start_count):
                guarded, kept, count = hold_back_fill(vertices, fill.vertices, ref.faces)
                return guarded, kept, fill.hole_faces, {"self_intersections": count}
            return fill.vertices, int(fill.filled.size), fill.hole_faces, \
                {"self_intersections": after}
        return fill.vertices, int(fill.filled.size), fill.hole_faces, {}

    t0 = time.perf_counter()
    snapshot = None if observer is None else (
        lambda step, v: observer.callback("global", step, norm.invert(v)), observer.every)
    g = global_mapping(p, ref, cfg.global_map, cfg.sinkhorn, gen, dev, progress, low, snapshot)
    current, n_filled, holes, counted = filled(g.vertices, names[-1] == "global", None)
    results.append(
        StageResult(
            "global", norm.invert(current), time.perf_counter() - t0, g.loss,
            {"restarts": g.restarts, "normal_agreement": g.normal_agreement,
             "init": cfg.global_map.init, "filled_vertices": n_filled, **counted},
        )
    )
    if "coarse" in names:
        t0 = time.perf_counter()
        c = coarse_mapping(p, ref, current, cfg.coarse, cfg.sinkhorn, gen, rng, dev, progress,
                           low, skip_faces=holes, cloud=cloud)
        current, n_filled, holes, counted = filled(c.vertices, names[-1] == "coarse", current)
        results.append(
            StageResult(
                "coarse", norm.invert(current), time.perf_counter() - t0, c.loss,
                {"local_meshes_trained": c.trained, "kept_global": c.kept_r1,
                 "epochs": list(c.epochs), "relax_iterations": c.relax_iterations,
                 "samples": c.samples, "noise_spacings": c.noise,
                 "outliers_left_out": c.outliers, "filled_vertices": n_filled, **counted},
            )
        )
    if "fine" in names:
        from img_core.steps.fine.stage import fine_mapping

        t0 = time.perf_counter()
        f = fine_mapping(p, ref, current, cfg.fine, cfg.sinkhorn, gen, dev, progress, low,
                         skip_faces=holes, cloud=cloud)
        current, n_filled, _, counted = filled(f.vertices, True, current)
        results.append(
            StageResult(
                "fine", norm.invert(current), time.perf_counter() - t0, f.loss,
                {
                    "tau_e": f.tau_e / norm.scale, "blocks": f.n_blocks, "local_meshes": f.n_local,
                    "untangled_vertices": f.untangled, "rejected_local_meshes": f.rejected,
                    "loss_first_pass": f.loss_first, "kept_coarse": f.kept_r2,
                    "noise_spacings": f.noise, "skipped_noisy": f.skipped,
                    "outliers_left_out": f.outliers, "isolated_left_out": f.isolated,
                    "wider_quadric_vertices": f.wider,
                    "filled_vertices": n_filled,
                    **counted,
                },
            )
        )
    return Generation(reference=ref, normalization=norm, stages=tuple(results), device=str(dev),
                      precision=precision_name(low))
