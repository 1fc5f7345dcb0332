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

Why the defaults leave the paper here (bunny, from one R2 at PM 0.348 mm, 2,562 vertices): a
local mesh's polynomial surface is fitted to all of Phi_j, which spans far more than a block and
is no height field at the default tau_e; projecting R2's vertices onto those surfaces gave
0.62-1.2 mm. The sample pairs S_j -> Phi_j are off by up to a point spacing along the surface,
and networks trained mostly on them (alpha 0.5) scatter the vertices (0.39-0.43 mm). Per-vertex
quadric targets weighted 10x, one pass of 100 steps: 0.293 mm.

Correspondences stay fixed. Other departures from the paper, each an option of ``FineConfig``,
all measured (see the report in ``bench_fine``): an MLP predicts the displacement from its input
(``residual``, last layer zero so training starts at R2); a share of each local mesh's pairs is
held out and a mesh whose network does not bring them closer to the cloud keeps R2
(``holdout``); R3 - R2 may not change any edge by more than its length (``max_strain``), and the
displacement is halved around every self-intersection R2 does not have until none is left
(``untangle``), so R3 never has more self-intersections than R2. On a cloud noisier than
``max_noise`` the stage trains on the points near R2 only
(:mod:`img_core.geometry.inliers`), or keeps R2.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import cast

import numpy as np
import torch

from img_core.errors import InputError
from img_core.geometry.closest import mean_distance_to_mesh
from img_core.geometry.cloud import CloudFacts, measure_cloud
from img_core.geometry.inliers import MIN_INLIERS, clean_share, isolated_rounds
from img_core.geometry.sampling import lloyd_samples
from img_core.geometry.surface_fits import (
    fit_surface,
    project_to_local_quadrics,
    sample_surface,
    significant_share,
)
from img_core.reference import ReferenceMesh
from img_core.steps.fine.blocks import (
    default_tau_e,
    divide_into_blocks,
    local_planes,
)
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.fusion import fuse_top_k
from img_core.steps.fine.local_meshes import LocalMeshes, build_local_meshes, local_faces
from img_core.steps.fine.safeguard import limit_strain, untangle
from img_core.steps.fine.scales import ScaleChoice, choose_scales
from img_core.training.mlp import BatchedMLP, FixedTargets, pad_sets, train_fixed
from img_core.transport.sinkhorn import SinkhornConfig, match_batched

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]

_CLOSER = 1e-6
"""Relative margin by which R3 must be closer to the cloud than R2 to replace it."""

_SINKHORN_ENTRIES = 4_000_000
"""Padded cost-matrix entries (problems x N x M) solved in one batched Sinkhorn call."""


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


@dataclass(frozen=True)
class _Local:
    """One local mesh's training data in its local frame (unit radius)."""

    centre: np.ndarray  # (3,)
    scale: float  # local = (world - centre) * scale
    vertices: np.ndarray  # (n, 3) F_j's vertices (local)
    train_vertices: np.ndarray  # (n', 3) the vertices used by the alpha term, n' <= n
    samples: np.ndarray  # (m, 3) S_j (local)
    sample_point: np.ndarray  # (m,) int64 index into Phi_j of each sample's match
    held_out: np.ndarray  # (m,) bool pairs kept out of training to check the result
    surface: np.ndarray  # (n', 3) matched polynomial-surface target of each train vertex


def _check(points: np.ndarray, reference: ReferenceMesh, r2: np.ndarray) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
        raise InputError(f"fine mapping points must be a finite (N, 3) array, got {points.shape}")
    if r2.shape != reference.vertices.shape or not np.isfinite(r2).all():
        raise InputError(
            f"R2 must be finite with the reference's shape {reference.vertices.shape}, "
            f"got {r2.shape}"
        )


def _prepare(points: np.ndarray, lm: LocalMeshes, r2: np.ndarray, faces: np.ndarray,
             cfg: FineConfig, sinkhorn: SinkhornConfig | None,
             rng: np.random.Generator, skip_faces: np.ndarray | None = None,
             fixed: np.ndarray | None = None) -> list[_Local]:
    """Local frames, Lloyd samples, the vertices' surface targets and the fixed matches.

    ``skip_faces`` (F,) bool: triangles to draw no samples from (filled holes); ``fixed`` (V,)
    bool: vertices whose surface target is their own R2 position."""
    frames, samples, clouds, verts, train, surfs = [], [], [], [], [], []
    local_targets = None
    if cfg.surface_targets == "local":
        local_targets = quadric_targets(points, r2, cfg)
        if fixed is not None:
            local_targets[fixed] = r2[fixed]
    sample_faces = faces if skip_faces is None else faces[~skip_faces]
    for j in range(lm.count):
        p = points[lm.points(j)]
        v = r2[lm.vertices(j)]
        centre = p.mean(axis=0)
        scale = 1.0 / max(float(np.linalg.norm(p - centre, axis=1).max()), 1e-12)
        pl, vl = (p - centre) * scale, (v - centre) * scale
        lf = local_faces(sample_faces, lm.vertices(j)) if len(sample_faces) else sample_faces
        if not len(lf):
            lf = local_faces(faces, lm.vertices(j))
        if len(lf):
            s = lloyd_samples(vl, lf, len(pl), rng)
        else:  # a scattered leftover set: jittered copies of its vertices
            s = vl[rng.integers(0, len(vl), len(pl))] + rng.normal(0, 1e-3, (len(pl), 3))
        frames.append((centre, scale))
        samples.append(s)
        clouds.append(pl)
        verts.append(vl)
        n_train = min(len(vl), int(np.ceil(cfg.vertex_rows * len(pl))))
        sel = np.sort(rng.choice(len(vl), n_train, replace=False))
        train.append(vl[sel])
        if local_targets is not None:
            surfs.append((local_targets[lm.vertices(j)[sel]] - centre) * scale)
        else:
            surfs.append(sample_surface(fit_surface(pl, cfg.order, cfg.frame), pl, n_train, rng))
    n = lm.count
    if local_targets is not None:  # each vertex has its own target: no matching
        idx = _match_grouped(samples, clouds, sinkhorn)
        idx += [np.arange(len(t)) for t in train]
    else:
        idx = _match_grouped(samples + train, clouds + surfs, sinkhorn)
    out = []
    for j in range(n):
        m = len(samples[j])
        held = np.zeros(m, bool)
        n_held = round(cfg.holdout * m) if m >= 10 else 0
        held[rng.choice(m, n_held, replace=False)] = True
        out.append(_Local(frames[j][0], frames[j][1], verts[j], train[j], samples[j], idx[j],
                          held, surfs[j][idx[n + j]]))
    return out


def hole_interior(faces: np.ndarray, hole_faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the vertices whose every triangle of ``faces: (F, 3)`` is in ``hole_faces``
    (F,) bool, the inside of the filled holes (their rim vertices also touch the surface)."""
    around = np.bincount(faces.ravel(), minlength=n_vertices)
    in_holes = np.bincount(faces[hole_faces].ravel(), minlength=n_vertices)
    return (around > 0) & (in_holes == around)


def quadric_targets(points: np.ndarray, queries: np.ndarray, cfg: FineConfig,
                    final: bool = False) -> np.ndarray:
    """``queries`` projected onto their weighted local quadrics with ``cfg``'s settings: the
    vertex targets use ``surface_robust`` and ``surface_tukey``; the final projection's narrow
    quadrics (``final``; :func:`_final_scales` chooses among sizes) use ``final_robust``,
    ``final_tukey`` and the bandwidth scaled by ``final_bandwidth_scale``."""
    h = cfg.surface_bandwidth
    bandwidth_scale = cfg.final_bandwidth_scale if final else 1.0
    robust = cfg.final_robust if final else cfg.surface_robust
    tukey = cfg.final_tukey if final else cfg.surface_tukey
    return cast(np.ndarray, project_to_local_quadrics(
        points, queries, cfg.surface_k, robust=robust,
        bandwidth=None if h is None else h * bandwidth_scale, tukey=tukey))


def _match_grouped(xs: list[np.ndarray], ys: list[np.ndarray],
                   config: SinkhornConfig | None) -> list[np.ndarray]:
    """Sinkhorn matches of each ``xs[i]`` into ``ys[i]``, batched by similar size.

    The default config takes the plan's row argmax (as the authors' code does) without the
    one-to-one fix-up, which is slow on many small padded problems.
    """
    cfg = config or SinkhornConfig(one_to_one=False)
    sizes = np.array([max(len(x), len(y)) for x, y in zip(xs, ys)])
    out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(xs)
    for g in _chunks(sizes**2, _SINKHORN_ENTRIES, max_ratio=2.0):
        got = match_batched([torch.as_tensor(xs[i], dtype=torch.float32) for i in g],
                            [torch.as_tensor(ys[i], dtype=torch.float32) for i in g], cfg)
        for i, idx in zip(g, got):
            out[i] = idx.numpy().astype(np.int64)
    return out


def _chunks(sizes: np.ndarray, max_rows: int, max_ratio: float = 1.25,
            max_items: int | None = None) -> list[np.ndarray]:
    """Indices grouped by similar size: B * (largest size) <= ``max_rows``, B <= ``max_items``
    and the largest size at most ``max_ratio`` times the smallest, so padding wastes little."""
    order = np.argsort(sizes, kind="stable")
    groups: list[np.ndarray] = []
    cur: list[int] = []
    for j in order:
        size = max(int(sizes[j]), 1)
        if cur and ((len(cur) + 1) * size > max_rows
                    or (max_items is not None and len(cur) >= max_items)
                    or size > max_ratio * max(int(sizes[cur[0]]), 1)):
            groups.append(np.array(cur))
            cur = []
        cur.append(int(j))
    if cur:
        groups.append(np.array(cur))
    return groups


def _batch(locs: list[_Local], targets: list[np.ndarray], alpha: float, beta: float,
           gain: float | None, device: torch.device) -> FixedTargets:
    """Padded (input, target, weight) rows: samples -> targets, then (alpha > 0) vertices ->
    surface samples; weights 1/m and alpha/n give the two means of loss L3."""
    ins, outs, ws = [], [], []
    for loc, t in zip(locs, targets):
        n = len(loc.train_vertices) if alpha > 0 else 0
        x = np.concatenate([loc.samples, loc.train_vertices[:n]])
        y = np.concatenate([t, loc.surface[:n]])
        if gain is not None:  # residual mode: the network predicts (y - x) / gain
            y = (y - x) / gain
        fit = ~loc.held_out
        w = np.concatenate([fit / max(int(fit.sum()), 1), np.full(n, alpha / max(n, 1))])
        ins.append(torch.as_tensor(beta * x, dtype=torch.float32))
        outs.append(torch.as_tensor(y, dtype=torch.float32))
        ws.append(torch.as_tensor(w, dtype=torch.float32)[:, None])
    x_in, _ = pad_sets(ins)
    y_out, _ = pad_sets(outs)
    w_pad, _ = pad_sets(ws)
    return FixedTargets(x_in.to(device), y_out.to(device), w_pad[..., 0].to(device))


def _outputs(model: BatchedMLP, locs: list[_Local], beta: float, gain: float | None,
             device: torch.device) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-frame outputs at each local mesh's samples and vertices."""
    xs = [torch.as_tensor(beta * np.concatenate([c.samples, c.vertices]), dtype=torch.float32)
          for c in locs]
    x, _ = pad_sets(xs)
    with torch.no_grad():
        y = model(x.to(device)).double().cpu().numpy()
    res = []
    for b, c in enumerate(locs):
        m, n = len(c.samples), len(c.vertices)
        out = y[b, : m + n]
        if gain is not None:
            out = gain * out + np.concatenate([c.samples, c.vertices])
        world = out / c.scale + c.centre
        res.append((world[:m], world[m:]))
    return res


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
    spanned (:mod:`~img_core.geometry.holes`). No samples are
    drawn from them, and the vertices inside
    (every triangle around them a hole's) stay where the fill put them: the quadrics of the
    nearest points, a hole's width away on its rim, dragged them into the object (the iPhone
    box scan at 36,002 vertices, seed 0: 36 of them moved 3-43 mm into the cube's open bottom
    and fine PM went from coarse's 1.230 to 1.351 mm).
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
    locs = _prepare(p, lm, r2, reference.faces, cfg, sinkhorn, rng, skip_faces, fixed)
    t2 = time.perf_counter()
    log.info("fine: tau_e=%.4g, %d blocks, %d local meshes", tau, blocks.count, lm.count)

    rows = np.array([len(c.samples) + len(c.train_vertices) for c in locs])
    groups = _chunks(rows, cfg.max_rows_per_chunk, max_items=cfg.max_models_per_chunk)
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
        targets = [_cloud_targets(p, lm, j, locs[j]) for j in g]
        model = BatchedMLP(len(g), generator=gen, device=dev, hidden_dtype=hidden_dtype)
        if cfg.residual:  # start every displacement at exactly zero: R3 = R2 before training
            model.zero_output()
        data = _batch(sub, targets, cfg.alpha, cfg.beta_3, gain, dev)
        loss1[g] = unit * train_fixed(model, data, cfg.epochs, cfg.lr, tick, "fine",
                                      cfg.lr_final).cpu().numpy()
        for j, out in zip(g, _outputs(model, sub, cfg.beta_3, gain, dev)):
            first[j] = out
        models.append(model)

    second = cfg.epochs_second > 0
    fused = _fused_point_targets(p, lm, locs, first, cfg.keep_point_weight) if second else p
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
            data = _batch(sub, targets, 0.0, cfg.beta_3, gain, dev)
            loss2[g] = unit * train_fixed(model, data, cfg.epochs_second, cfg.lr, tick,
                                          "fine", cfg.lr_final).cpu().numpy()
            outs = _outputs(model, sub, cfg.beta_3, gain, dev)
        for j, out in zip(g, outs):
            final[j] = out[1]
            if normals is not None and not _improves(p, normals, lm, j, locs[j], out[0]):
                final[j] = r2[lm.vertices(j)]
                rejected += 1
    t3 = time.perf_counter()

    fused_r3 = fuse_top_k(lm.vertex_idx, lm.vertex_weight, np.concatenate(final), len(r2),
                          cfg.top_k, fallback=r2)
    r3, reverted, kept_r2, wider = _finish(p, r2, fused_r3, reference.faces, cfg, spacing,
                                           gate_noise, fixed)
    t4 = time.perf_counter()
    sizes = np.column_stack([np.diff(lm.vertex_ptr), np.diff(lm.point_ptr)])
    return FineResult(r3, tau, blocks.count, lm.count, sizes, float(loss1.mean()),
                      float(loss2.mean()),
                      {"divide": t1 - t0, "prepare": t2 - t1, "train": t3 - t2, "fuse": t4 - t3},
                      fused_r3, reverted, rejected, kept_r2, noise, False, n_outliers,
                      n_isolated, wider)


def _finish(p: np.ndarray, r2: np.ndarray, fused_r3: np.ndarray, faces: np.ndarray,
            cfg: FineConfig, spacing: float, gate_noise: float,
            fixed: np.ndarray | None = None) -> tuple[np.ndarray, int, bool, int]:
    """R3 from the fused network outputs (the ``fixed`` (V,) bool vertices at R2, and not
    projected): the final projection, the strain limit, untangling and ``keep_better``;
    returns (R3, vertices reverted by untangling, whether R2 was kept, vertices projected onto
    wider quadrics)."""
    r3 = fused_r3 if fixed is None else np.where(fixed[:, None], r2, fused_r3)
    wider = 0
    if (cfg.final_projection and cfg.surface_targets == "local"
            and gate_noise <= cfg.final_max_noise):
        r3 = limit_strain(r2, r3, faces, cfg.max_strain)
        choice = _final_scales(p, r3, cfg, stderr=cfg.final_stderr > 0)
        onto = choice.projected
        wider = int((choice.scale > 0).sum())
        if wider:
            log.info("fine: sparse noise: %d of %d vertices projected onto wider quadrics",
                     wider, len(r3))
        share = np.clip(1.0 - choice.max_residual / max(cfg.final_crease * spacing, 1e-300),
                        0.0, 1.0)
        if choice.stderr is not None:
            share *= significant_share(onto - r3, choice.stderr, cfg.final_stderr)
        if fixed is not None:
            share[fixed] = 0.0
        r3 = r3 + share[:, None] * (onto - r3)
    r3 = limit_strain(r2, r3, faces, cfg.max_strain)
    reverted = 0
    # keep_better is checked before untangling too: when R3 is no better, skip that work.
    sparse = wider > 0
    r2_distance = cloud_distance(p, r2, faces, cfg, sparse) if cfg.keep_better else 0.0
    kept_r2 = cfg.keep_better and not _closer(p, r3, faces, cfg, r2_distance, sparse)
    if cfg.untangle and not kept_r2:
        r3, reverted = untangle(r2, r3, faces)
        kept_r2 = cfg.keep_better and not _closer(p, r3, faces, cfg, r2_distance, sparse)
    if kept_r2:
        r3 = r2.copy()
    return r3, reverted, kept_r2, wider


def _final_scales(p: np.ndarray, r3: np.ndarray, cfg: FineConfig,
                  stderr: bool = False) -> ScaleChoice:
    """The final projection's quadrics of ``r3``'s vertices: ``cfg``'s final settings, their
    size chosen for sparse noise (:mod:`img_core.steps.fine.scales`; the narrow ones alone when
    ``final_scale_gate`` is 0, as ``quadric_targets(..., final=True)``)."""
    h = cfg.surface_bandwidth
    h = None if h is None else h * cfg.final_bandwidth_scale
    wider = [(k, None if h is None else h * f) for k, f in cfg.final_scales]
    return choose_scales(p, r3, (cfg.surface_k, h), wider, cfg.final_robust, cfg.final_tukey,
                         cfg.final_scale_gate, cfg.final_scale_margin, stderr)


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


def cloud_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                   cfg: FineConfig, sparse: bool = False) -> float:
    """The two-sided distance of a mesh ``(vertices, faces)`` to a cloud ``points``, the
    cloud's analogue of the PM distance: the mean of the points' distance to the mesh's
    triangles and the vertices' distance to the cloud's surface (their projection onto its local
    quadrics, ``quadric_targets``). No ground truth is involved. On a ``sparse`` noise cloud
    (the final projection's test, :mod:`img_core.steps.fine.scales`) the vertices' side uses the
    quadrics of the scale each vertex needs: the narrow ones follow the moved points, and with
    them R2 at 36,002 vertices (box 40 % / 1 mm, seed 0) seemed closer than an R3 0.032 mm
    nearer the truth (0.2157 against 0.1833 mm).

    The points' side alone favours a coarse mesh whose vertices stand off the surface: its
    chords then pass closer to the points between them. Max Planck at 2,562 vertices (seed 0,
    the sphere samples rotated): R2 0.1175 mm from the truth, R3 0.0981, but the points were
    0.0893 (normalised) from both, so R3 was thrown away; the rabbit with noise 20 % / 5 mm:
    R2 0.271, R3 0.238, thrown away too. Two-sided, both keep R3. The vertices' side uses
    quadrics, not the points' tangent planes: the surface curves away from a tangent plane, and
    the planes' side rewards vertices outside a sphere by about a tenth of the chords' sag.
    """
    if sparse:
        onto = _final_scales(points, vertices, replace(cfg, final_scale_gate=np.inf)).projected
    else:
        onto = quadric_targets(points, vertices, cfg)
    off = float(np.linalg.norm(onto - vertices, axis=1).mean())
    return 0.5 * (mean_distance_to_mesh(vertices, faces, points) + off)


def _closer(points: np.ndarray, r3: np.ndarray, faces: np.ndarray, cfg: FineConfig,
            r2_distance: float, sparse: bool = False) -> bool:
    """Whether R3's ``cloud_distance`` is below ``r2_distance`` (R2's) by more than the
    networks' float32 rounding (``_CLOSER``): an untrained R3 is R2 to that rounding, and exact
    float64 distances would otherwise tell them apart."""
    distance = cloud_distance(points, r3, faces, cfg, sparse)
    closer = distance < (1.0 - _CLOSER) * r2_distance
    if not closer:
        log.info("fine: R3 is no closer to the cloud than R2 (%.4g vs %.4g); keeping R2",
                 distance, r2_distance)
    return closer


def _cloud_targets(points: np.ndarray, lm: LocalMeshes, j: int, loc: _Local) -> np.ndarray:
    """Pass-1 targets of local mesh ``j``: the matched points of Phi_j, local frame (m_j, 3)."""
    return (points[lm.points(j)][loc.sample_point] - loc.centre) * loc.scale


def _improves(points: np.ndarray, normals: np.ndarray, lm: LocalMeshes, j: int, loc: _Local,
              at_samples: np.ndarray) -> bool:
    """Whether local mesh ``j``'s network brought its held-out samples closer to their points.

    The distance is measured along each matched point's normal: the tangential offset of a
    matched pair is sampling noise (about a point spacing), the normal one is the actual error.
    (Against the neighbourhood means instead of the points, clean convex parts are judged
    against a shrunken surface and good meshes get rejected.)
    """
    held = loc.held_out
    if not held.any():
        return True
    ids = lm.points(j)[loc.sample_point[held]]
    n = normals[ids]
    before = loc.samples[held] / loc.scale + loc.centre
    d_before = np.abs(np.einsum("ij,ij->i", before - points[ids], n)).mean()
    d_after = np.abs(np.einsum("ij,ij->i", at_samples[held] - points[ids], n)).mean()
    return bool(d_after < d_before)


def _fused_point_targets(points: np.ndarray, lm: LocalMeshes, locs: list[_Local],
                         first: list[tuple[np.ndarray, np.ndarray]],
                         keep_point_weight: float) -> np.ndarray:
    """Per point, the weighted mean of every local mesh's pass-1 output for it (N, 3).

    The point itself joins with weight ``keep_point_weight`` (the authors' code: 1), which keeps
    the second pass anchored to the data where the local meshes disagree.
    """
    tgt, wts, vals = [], [], []
    for j, loc in enumerate(locs):
        pj = lm.points(j)[loc.sample_point]
        tgt.append(pj)
        wts.append(lm.point_weights(j)[loc.sample_point])
        vals.append(first[j][0])
    if keep_point_weight > 0:
        tgt.append(np.arange(len(points)))
        wts.append(np.full(len(points), keep_point_weight))
        vals.append(points)
    t = np.concatenate(tgt)
    return fuse_top_k(t, np.concatenate(wts), np.concatenate(vals), len(points),
                      k=len(t), fallback=points)
