"""Step 3 of iMG, fine local mapping: R2 -> R3 by hundreds of local MLPs, batched in chunks.

Per local mesh F_j (see ``local_meshes``) with local cloud Phi_j, in a local frame (centred on
Phi_j, scaled to unit radius):

* S_j: Lloyd samples on F_j, as many as Phi_j has points, Sinkhorn-matched to Phi_j;
* V_j: F_j's vertices (a random subset of at most ``vertex_rows`` x |Phi_j| of them on fine
  reference meshes) with surface targets s^p: by default each vertex's projection onto a quadric
  fitted to its nearest cloud points, Gaussian-weighted by their distance to it
  (``surface_targets="local"``, ``surface_bandwidth``); in the paper's form
  (``"polynomial"``), Sinkhorn matches among samples of Phi_j's polynomial surface;
* pass 1 trains f_j(beta_3 s) ~ p and f_j(beta_3 v) ~ s^p (loss L3, weight alpha on the second);
* pass 2 (off by default) retrains on fused targets (each point: weighted mean of the pass-1
  outputs of every local mesh holding it, plus the point itself) with alpha = 0;
* R3: every vertex is the weighted mean of f_j(beta_3 v) over its top-k local meshes.

Why the defaults leave the paper here: a local mesh's polynomial surface is fitted to all of
Phi_j, which spans far more than a block and is no height field at the default tau_e, so
projecting onto it moves R2 away from the cloud; and the sample pairs S_j -> Phi_j are off by up
to a point spacing along the surface, so networks trained mostly on them scatter the vertices.
Per-vertex quadric targets with a heavy weight avoid both (docs/benchmark-history.md).

Correspondences stay fixed. Other departures from the paper, each an option of ``FineConfig``:
an MLP predicts the displacement from its input (``residual``, last layer zero so training starts
at R2); a share of each local mesh's pairs can be held out and a mesh whose network does not
bring them closer to the cloud keeps R2 (``holdout``); R3 - R2 may not change any edge by more
than its length (``max_strain``), and the displacement is halved around every self-intersection
R2 does not have until none is left (``untangle``), so R3 never has more self-intersections than
R2. On a cloud noisier than ``max_noise`` the stage trains on the points near R2 only
(:mod:`img_core.geometry.inliers`), or keeps R2.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from img_core.errors import InputError
from img_core.geometry.cloud import CloudFacts, measure_cloud
from img_core.geometry.inliers import MIN_INLIERS, clean_share, isolated_rounds
from img_core.reference import ReferenceMesh
from img_core.steps.fine.batches import (
    batch,
    chunks,
    cloud_targets,
    fused_point_targets,
    improves,
    outputs,
    prepare,
)
from img_core.steps.fine.blocks import (
    default_tau_e,
    divide_into_blocks,
    local_planes,
)
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.finish import finish
from img_core.steps.fine.fusion import fuse_top_k
from img_core.steps.fine.local_meshes import build_local_meshes
from img_core.training.mlp import BatchedMLP, train_fixed
from img_core.transport.sinkhorn import SinkhornConfig

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class FineResult:
    """R3 and what fine local mapping did to get there (normalised frame)."""

    vertices: np.ndarray
    """(V, 3) float64 R3."""
    tau_e: float
    """Block fitting threshold used."""
    n_blocks: int
    """Blocks after splitting and merging."""
    n_local: int
    """Local meshes trained (the paper's N_F)."""
    local_sizes: np.ndarray
    """(N_F, 2) int64 vertices and points of each local mesh."""
    loss_first: float
    """Mean per-mesh loss at the end of pass 1."""
    loss_second: float
    """Mean per-mesh loss at the end of pass 2."""
    seconds: dict[str, float]
    """Wall time of "divide", "prepare", "train" and "fuse" (fusion and guards)."""
    unguarded: np.ndarray
    """(V, 3) float64 the fused R3 before the strain limit and untangling (diagnostics)."""
    untangled: int
    """Vertices whose displacement the untangling reduced."""
    rejected: int
    """Local meshes left at R2 because their held-out pairs did not get closer to the cloud."""
    kept_r2: bool = False
    """R3 was no closer to the cloud than R2, so R2 was returned (``keep_better``)."""
    noise: float = 0.0
    """The cloud's noise in point spacings (``surface.surface_noise``)."""
    skipped: bool = False
    """The noise exceeded ``FineConfig.max_noise``: nothing was trained, R3 = R2."""
    outliers: int = 0
    """Points left out as outliers of a noisy cloud (``FineConfig.outlier_factors``)."""
    isolated: int = 0
    """Points left out as isolated outliers (``FineConfig.isolated_factor``)."""
    wider: int = 0
    """Vertices the final projection moved onto wider quadrics (``FineConfig.final_scale_gate``:
    sparse noise); 0 on clean clouds."""

    @property
    def loss(self) -> float:
        """Final training loss (pass 2, mean over local meshes, local units)."""
        return self.loss_second


def _check(points: np.ndarray, reference: ReferenceMesh, r2: np.ndarray) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
        raise InputError(f"fine mapping points must be a finite (N, 3) array, got {points.shape}")
    if r2.shape != reference.vertices.shape or not np.isfinite(r2).all():
        raise InputError(
            f"R2 must be finite with the reference's shape {reference.vertices.shape}, "
            f"got {r2.shape}"
        )


def hole_interior(faces: np.ndarray, hole_faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the vertices whose every triangle of ``faces: (F, 3)`` is in ``hole_faces``
    (F,) bool, the inside of the filled holes (their rim vertices also touch the surface)."""
    around = np.bincount(faces.ravel(), minlength=n_vertices)
    in_holes = np.bincount(faces[hole_faces].ravel(), minlength=n_vertices)
    return (around > 0) & (in_holes == around)


def fine_mapping(
    points: np.ndarray,
    reference: ReferenceMesh,
    r2_vertices: np.ndarray,
    config: FineConfig | None = None,
    sinkhorn: SinkhornConfig | None = None,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    progress: Progress | None = None,
    hidden_dtype: torch.dtype | None = None,
    skip_faces: np.ndarray | None = None,
    cloud: CloudFacts | None = None,
) -> FineResult:
    """Deform R2 ``r2_vertices: (V, 3)`` onto ``points: (N, 3)`` (normalised frame) -> R3.

    ``hidden_dtype``: see :class:`BatchedMLP` (None: float32 throughout).
    ``skip_faces``: (F,) bool, the triangles of the holes of the cloud that the last fill
    spanned (:mod:`~img_core.geometry.holes`). No samples are drawn from them, and the vertices
    inside (every triangle around them a hole's) stay where the fill put them: the quadrics of
    the nearest points, a hole's width away on its rim, would drag them into the object.
    ``cloud``: the facts of ``points`` when the caller measured them (None: measured here).
    """
    cfg = config or FineConfig()
    p = np.asarray(points, np.float64)
    r2 = np.asarray(r2_vertices, np.float64)
    _check(p, reference, r2)
    fixed = None
    if skip_faces is not None:
        skip_faces = np.asarray(skip_faces, bool)
        if skip_faces.shape != (len(reference.faces),):
            raise InputError(f"skip_faces has shape {skip_faces.shape}, expected "
                             f"({len(reference.faces)},)")
        if skip_faces.any():
            fixed = hole_interior(reference.faces, skip_faces, len(r2))
        else:
            skip_faces = None
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=gen)))
    dev = torch.device(device)
    t0 = time.perf_counter()
    facts = measure_cloud(p) if cloud is None else cloud.check(p)
    spacing, noise = facts.spacing, facts.noise
    n_outliers = n_isolated = 0
    gate_noise = noise
    if noise > cfg.max_noise:
        share = clean_share(p, r2, reference.faces, cfg.max_noise, cfg.outlier_factors, "fine",
                            max(cfg.min_points, MIN_INLIERS))
        if share is None:
            log.info("fine: cloud noise %.3f point spacings > max_noise %.3f and no share of "
                     "it is cleaner; keeping R2", noise, cfg.max_noise)
            return FineResult(r2.copy(), 0.0, 0, 0, np.zeros((0, 2), np.int64), 0.0, 0.0,
                              {"divide": time.perf_counter() - t0, "prepare": 0.0,
                               "train": 0.0, "fuse": 0.0}, r2.copy(), 0, 0, True, noise, True)
        n_outliers = len(p) - len(share.points)
        p, spacing = share.points, share.spacing
    else:
        p, spacing, gate_noise, n_isolated = _drop_isolated(p, r2, reference.faces, cfg, spacing,
                                                            noise)
    tau = default_tau_e(p, cfg, spacing)
    blocks = divide_into_blocks(p, tau, cfg)
    lm = build_local_meshes(p, blocks, reference.directions, reference.faces, r2, cfg)
    t1 = time.perf_counter()
    locs = prepare(p, lm, r2, reference.faces, cfg, sinkhorn, rng, skip_faces, fixed)
    t2 = time.perf_counter()
    log.info("fine: tau_e=%.4g, %d blocks, %d local meshes", tau, blocks.count, lm.count)

    rows = np.array([len(c.samples) + len(c.train_vertices) for c in locs])
    groups = chunks(rows, cfg.max_rows_per_chunk, max_items=cfg.max_models_per_chunk)
    total = len(groups) * (cfg.epochs + cfg.epochs_second)
    done = [0]

    def tick(_task: str, _i: int, _n: int) -> None:
        done[0] += 1
        if progress is not None:
            progress("fine", done[0], total)

    gain = cfg.residual_gain if cfg.residual else None
    unit = gain or 1.0  # losses are reported in local units
    models, loss1 = [], np.zeros(lm.count)
    first: list[tuple[np.ndarray, np.ndarray]] = [None] * lm.count  # type: ignore[list-item]
    for g in groups:
        sub = [locs[j] for j in g]
        targets = [cloud_targets(p, lm, j, locs[j]) for j in g]
        model = BatchedMLP(len(g), generator=gen, device=dev, hidden_dtype=hidden_dtype)
        if cfg.residual:  # start every displacement at exactly zero: R3 = R2 before training
            model.zero_output()
        data = batch(sub, targets, cfg.alpha, cfg.beta_3, gain, dev)
        loss1[g] = unit * train_fixed(model, data, cfg.epochs, cfg.lr, tick, "fine",
                                      cfg.lr_final).cpu().numpy()
        for j, out in zip(g, outputs(model, sub, cfg.beta_3, gain, dev)):
            first[j] = out
        models.append(model)

    second = cfg.epochs_second > 0
    fused = fused_point_targets(p, lm, locs, first, cfg.keep_point_weight) if second else p
    normals = local_planes(p)[1] if cfg.holdout > 0 else None
    rejected = 0
    loss2 = loss1.copy()
    final: list[np.ndarray] = [None] * lm.count  # type: ignore[list-item]
    for g, model in zip(groups, models):
        sub = [locs[j] for j in g]
        outs = [first[j] for j in g]
        if second:
            targets = [(fused[lm.points(j)][locs[j].sample_point] - locs[j].centre)
                       * locs[j].scale for j in g]
            data = batch(sub, targets, 0.0, cfg.beta_3, gain, dev)
            loss2[g] = unit * train_fixed(model, data, cfg.epochs_second, cfg.lr, tick,
                                          "fine", cfg.lr_final).cpu().numpy()
            outs = outputs(model, sub, cfg.beta_3, gain, dev)
        for j, out in zip(g, outs):
            final[j] = out[1]
            if normals is not None and not improves(p, normals, lm, j, locs[j], out[0]):
                final[j] = r2[lm.vertices(j)]
                rejected += 1
    t3 = time.perf_counter()

    fused_r3 = fuse_top_k(lm.vertex_idx, lm.vertex_weight, np.concatenate(final), len(r2),
                          cfg.top_k, fallback=r2)
    r3, reverted, kept_r2, wider = finish(p, r2, fused_r3, reference.faces, cfg, spacing,
                                           gate_noise, fixed)
    t4 = time.perf_counter()
    sizes = np.column_stack([np.diff(lm.vertex_ptr), np.diff(lm.point_ptr)])
    return FineResult(r3, tau, blocks.count, lm.count, sizes, float(loss1.mean()),
                      float(loss2.mean()),
                      {"divide": t1 - t0, "prepare": t2 - t1, "train": t3 - t2, "fuse": t4 - t3},
                      fused_r3, reverted, rejected, kept_r2, noise, False, n_outliers,
                      n_isolated, wider)


def _drop_isolated(points: np.ndarray, r2: np.ndarray, faces: np.ndarray, cfg: FineConfig,
                   spacing: float, noise: float) -> tuple[np.ndarray, float, float, int]:
    """The cloud without its isolated outliers (``FineConfig.isolated_factor``, up to
    ``isolated_rounds`` rounds; on an R2 denser than ``isolated_max_density``, with the
    cloud's robust std floored at ``isolated_dense_floor`` spacings): (points, spacing, noise,
    points left out)."""
    dense = len(r2) > cfg.isolated_max_density * len(points)
    drop = isolated_rounds(points, r2, faces, cfg.isolated_factor, cfg.isolated_share,
                           cfg.isolated_rounds, max(cfg.min_points, MIN_INLIERS),
                           floor=cfg.isolated_dense_floor * spacing if dense else 0.0,
                           max_side_share=cfg.isolated_max_side_share)
    n = int(drop.sum())
    if n == 0:
        return points, spacing, noise, 0
    kept = points[~drop]
    facts = measure_cloud(kept)
    log.info("fine: %d isolated outliers of %d points left out", n, len(points))
    return kept, facts.spacing, facts.noise, n


