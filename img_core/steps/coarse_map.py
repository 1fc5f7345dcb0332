"""Step 2, coarse local mapping: 32 local MLPs refine R1 patch by patch, fused into R2."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.geometry.closest import Surface, mean_distance_to_mesh
from img_core.geometry.cloud import CloudFacts, measure_cloud
from img_core.geometry.frames import LocalFrame, local_frame, weighted_fusion
from img_core.geometry.inliers import MIN_INLIERS, clean_share
from img_core.geometry.relax import relax_tangential
from img_core.geometry.sampling import lloyd_samples
from img_core.reference import ReferenceMesh
from img_core.training.mlp import BatchedMLP, FixedTargets, Progress, pad_sets, train_fixed
from img_core.transport.sinkhorn import SinkhornConfig, match_batched

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CoarseConfig:
    """Hyperparameters of coarse local mapping."""

    beta: float = 5.0
    """beta_2: enlargement of each local mesh (about its centroid) before sampling MLP inputs;
    5 as in the authors' demo for clean clouds, and clearly better than 1 on the bunny."""
    epochs: int = 100
    """Training steps (targets: the local cloud)."""
    refine_epochs: int = 0
    """Steps of the paper's second pass, whose targets are the weight-fused outputs of the
    overlapping MLPs; 0 (default): no second pass.

    The fused target of a point averages the outputs of every input matched to it: the
    closest-point feet land on the point, the one-to-one matched samples scattered along the
    surface around it, so the average sits off the point and retraining pulls R2 off the cloud.
    The fine stage dropped its second pass for the same reason (``FineConfig.epochs_second``)."""
    lr: float = 1e-3
    """Adam learning rate at the start of each pass."""
    lr_final: float = 1e-4
    """Learning rate at the end of each pass (cosine decay); 0 or less: constant ``lr``."""
    lloyd_iterations: int = 8
    """Lloyd relaxation iterations of the input samples."""
    min_points: int = 8
    """Local clouds with fewer points leave their local mesh where global mapping put it."""
    keep_better: bool = True
    """Return R1 unchanged when R2 is no closer to the cloud than R1 (mean point-to-triangle
    distance of the cloud's points; no ground truth): a guard for fused real scans, where
    coarse mapping can follow the fusion's noise."""
    dense_vertices: int = 10_000
    """Reference meshes with at least this many vertices train ``dense_factor`` times longer:
    a dense mesh holds the detail of the longer fit once the relaxation (``relax_iterations``)
    has undone the folds it brings; at 2,562 vertices the longer fit gained nothing."""
    dense_factor: float = 2.0
    """Step multiplier of the training (both passes, with a second) on dense reference meshes
    (see ``dense_vertices``)."""
    relax_iterations: int = 20
    """Tangential relaxation of R2 (:mod:`img_core.geometry.relax`) at 36,002 vertices, scaled
    with the vertex count (1 at 2,562) so that it reaches as far across the surface at every
    resolution; 0: none. More iterations cut corners on coarse meshes."""
    relax_step: float = 0.5
    """Fraction of the tangential Laplacian move taken per relaxation iteration, in (0, 1]."""
    closest_point_share: float = 0.7
    """Share of each local MLP's loss on closest-point pairs, the rest on the paper's
    Sinkhorn-matched Lloyd samples; 0: the paper's form.

    A closest-point pair is a point of the local cloud and its closest point on R1: the MLP maps
    that foot (input) onto the point (target). A one-to-one matching between the samples and an
    independent set of points scatters along the surface by about a point spacing, so most of
    each sample's pull is tangential noise and R2 stays off the cloud; a closest-point pair
    pulls only across the surface. The samples stay in the loss because feet exist only where
    points are: alone (share 1) they leave R2's unsupported parts to the MLPs' extrapolation.
    The pairs add one training pair per point to every step (see ``sample_ratio``)."""
    sample_ratio: float = 1.0
    """Lloyd samples drawn on each local mesh per point of its local cloud (the paper: 1, as
    many samples as points), at least ``min_points``. Each step trains on (1 + this) pairs per
    point with the closest-point pairs; 0.5 was faster and as close on clean clouds but farther
    on noisy ones, so the paper's 1 stays."""
    max_noise: float = 0.25
    """Coarse mapping trains on all points only when the cloud's noise
    (:attr:`~img_core.geometry.cloud.CloudFacts.noise`) is at most this many point spacings;
    above it, on the points near R1 (``outlier_factors``), as fine mapping does near R2
    (``FineConfig.max_noise``). inf: always on all points. The clean benchmark shapes and the
    iPhone box scan read well below it; on the paper's noisier clouds the local MLPs otherwise
    follow the moved points."""
    outlier_factors: tuple[float, ...] = (2.0, 1.5, 1.0, 0.75, 0.5)
    """Robust-std factors of the points' distance to R1 tried in turn on a cloud noisier than
    ``max_noise`` (:func:`~img_core.geometry.inliers.clean_share`); the first whose inliers
    read within ``max_noise`` is used. When none does, all points are. Empty: always all points."""
    residual: bool = True
    """Each MLP learns the displacement of its local mesh from R1 (output added to the unenlarged
    input, last layer zeroed so training starts at R1) instead of its position; it converges in
    fewer steps. False: the paper's form (the position)."""

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.refine_epochs < 0:
            raise InputError("coarse epochs must be >= 1 and refine_epochs >= 0, got "
                             f"{self.epochs} and {self.refine_epochs}")
        if not self.sample_ratio > 0:
            raise InputError(f"coarse sample_ratio must be > 0, got {self.sample_ratio}")
        if not self.max_noise >= 0 or not all(f > 0 for f in self.outlier_factors):
            raise InputError("coarse max_noise must be >= 0 and outlier_factors positive, got "
                             f"{self.max_noise} and {self.outlier_factors}")
        if not 0.0 <= self.closest_point_share <= 1.0:
            raise InputError("coarse closest_point_share must be in [0, 1], "
                             f"got {self.closest_point_share}")


@dataclass(frozen=True)
class CoarseResult:
    """R2 in the normalised frame: ``vertices`` (V, 3) and the mean final loss of the local MLPs."""

    vertices: np.ndarray
    loss: float
    trained: int
    """Local meshes that had enough points to train."""
    kept_r1: bool = False
    """R2 was no closer to the cloud than R1, so R1 was returned (``keep_better``)."""
    epochs: tuple[int, int] = (0, 0)
    """Steps of the two passes that ran, 0 for a second pass that did not (see
    ``CoarseConfig.dense_vertices`` and ``refine_epochs``)."""
    relax_iterations: int = 0
    """Tangential relaxation iterations applied to R2."""
    samples: int = 0
    """Lloyd samples drawn, over all trained local meshes (``CoarseConfig.sample_ratio``)."""
    noise: float = 0.0
    """The cloud's noise in point spacings (:func:`img_core.geometry.cloud.noise_spacings`)."""
    outliers: int = 0
    """Points left out as outliers of a noisy cloud (``CoarseConfig.max_noise``)."""


def pass_epochs(config: CoarseConfig, n_vertices: int) -> tuple[int, int]:
    """Steps of the two training passes for a reference mesh of ``n_vertices``."""
    factor = config.dense_factor if n_vertices >= config.dense_vertices else 1.0
    refine = max(1, round(config.refine_epochs * factor)) if config.refine_epochs > 0 else 0
    return max(1, round(config.epochs * factor)), refine


def sample_count(config: CoarseConfig, n_points: int) -> int:
    """Lloyd samples of a local mesh whose local cloud has ``n_points`` points."""
    return max(config.min_points, round(config.sample_ratio * n_points))


def relax_iterations(config: CoarseConfig, n_vertices: int) -> int:
    """``config.relax_iterations`` (meant for 36,002 vertices) scaled to ``n_vertices``.

    A diffusion over the edge graph reaches about edge * sqrt(iterations) across the surface,
    and the edge length goes as 1 / sqrt(V): the same reach needs iterations in proportion to V.
    """
    if config.relax_iterations <= 0:
        return 0
    return max(1, round(config.relax_iterations * n_vertices / 36_002))


@dataclass(frozen=True)
class _Patch:
    frame: LocalFrame
    members: np.ndarray  # (n_v,) reference vertex ids
    point_ids: np.ndarray  # (n,) ids into the cloud of the local cloud's points, sorted
    point_weights: np.ndarray  # (n,) this local mesh's weight of each point's nearest vertex
    samples: np.ndarray  # (n, 3) local-frame samples on the (unenlarged) local mesh


def split_cloud(points: np.ndarray, vertices: np.ndarray, members: tuple[np.ndarray, ...]):
    """Local clouds: the points whose nearest vertex of ``vertices`` lies in each local mesh.

    Returns (nearest vertex id per point (N,), list of point-id arrays, one per local mesh).
    """
    _, nearest = cKDTree(vertices).query(points)
    owner = np.zeros((len(members), vertices.shape[0]), dtype=bool)
    for i, m in enumerate(members):
        owner[i, m] = True
    return nearest, [np.flatnonzero(row[nearest]) for row in owner]


def coarse_mapping(
    points: np.ndarray,
    reference: ReferenceMesh,
    r1: np.ndarray,
    config: CoarseConfig,
    sinkhorn: SinkhornConfig,
    generator: torch.Generator,
    rng: np.random.Generator,
    device: torch.device,
    progress: Progress | None = None,
    hidden_dtype: torch.dtype | None = None,
    skip_faces: np.ndarray | None = None,
    cloud: CloudFacts | None = None,
) -> CoarseResult:
    """Deform each local mesh C_i of R1 (V, 3) onto its local cloud of ``points`` (N, 3).

    ``hidden_dtype``: see :class:`BatchedMLP` (None: float32 throughout).
    ``skip_faces``: (F,) bool, triangles of R1 to draw no input samples from: the holes of the
    cloud that were filled (:mod:`~img_core.geometry.holes`).
    Samples there would be matched to the hole's
    rim and drag the filled surface back into it; without them the MLP carries the surrounding
    displacement across.
    """
    local = reference.coarse
    epochs, refine_epochs = pass_epochs(config, r1.shape[0])
    noise = (measure_cloud(points) if cloud is None else cloud.check(points)).noise
    n_all = len(points)
    if noise > config.max_noise and config.outlier_factors:
        inliers = clean_share(points, r1, reference.faces, config.max_noise,
                              config.outlier_factors, "coarse", max(config.min_points, MIN_INLIERS))
        if inliers is None:
            log.info("coarse: cloud noise %.3f point spacings > max_noise %.3f and no share of "
                     "it is cleaner; training on all points", noise, config.max_noise)
        else:
            points = inliers.points
    nearest, clouds = split_cloud(points, r1, local.members)
    weight_of = []
    for i in range(len(local)):
        w = np.zeros(r1.shape[0])
        w[local.members[i]] = local.weights[i]
        weight_of.append(w)

    patches: list[_Patch] = []
    kept: list[int] = []
    for i, ids in enumerate(clouds):
        if ids.shape[0] < config.min_points:
            continue
        members = local.members[i]
        frame = local_frame(r1[members])
        faces = local.faces_of(i, reference.faces)
        if skip_faces is not None:
            keep = ~skip_faces[local.face_ids_of(i, reference.faces)]
            faces = faces[keep] if keep.any() else faces
        samples = lloyd_samples(
            frame.to_local(r1[members]), faces, sample_count(config, ids.shape[0]), rng,
            config.lloyd_iterations
        )
        patches.append(
            _Patch(frame, members, ids, weight_of[i][nearest[ids]], samples)
        )
        kept.append(i)
    if not patches:
        log.warning("coarse mapping: no local cloud has %d points; R2 = R1", config.min_points)
        return CoarseResult(vertices=r1.copy(), loss=float("nan"), trained=0, noise=noise,
                            outliers=n_all - len(points))

    # Fixed correspondences: each sample on C_i <-> a point of X_i (solved once, then frozen).
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
    idx = match_batched(
        [as_t(p.samples) for p in patches],
        [as_t(p.frame.to_local(points[p.point_ids])) for p in patches],
        sinkhorn,
    )
    matched = [p.point_ids[ix.cpu().numpy()] for p, ix in zip(patches, idx)]

    # Training pairs per local mesh: (input on R1's local mesh, id of its target point, loss
    # weight); the loss weights of each local mesh sum to 1.
    share = config.closest_point_share
    src = [p.samples for p in patches]
    loss_share = [np.full(len(p.samples), 1.0 / len(p.samples)) for p in patches]
    if share > 0:
        feet = Surface(r1, reference.faces).closest(points)
        src = [np.concatenate([x, p.frame.to_local(feet[p.point_ids])])
               for x, p in zip(src, patches)]
        matched = [np.concatenate([m, p.point_ids]) for p, m in zip(patches, matched)]
        loss_share = [np.concatenate([(1 - share) * w, np.full(len(p.point_ids),
                                                               share / len(p.point_ids))])
                      for w, p in zip(loss_share, patches)]
    inputs, _ = pad_sets([as_t(config.beta * x) for x in src])
    loss_w = pad_sets([as_t(w[:, None]) for w in loss_share])[0][..., 0]
    base, _ = pad_sets([as_t(x if config.residual else 0 * x) for x in src])

    def targets_from(positions: np.ndarray) -> torch.Tensor:
        t, _ = pad_sets([as_t(p.frame.to_local(positions[m])) for p, m in zip(patches, matched)])
        return t - base

    model = BatchedMLP(len(patches), generator=generator, device=device,
                       hidden_dtype=hidden_dtype)
    if config.residual:
        model.zero_output()
    final = train_fixed(
        model, FixedTargets(inputs, targets_from(points), loss_w), epochs, config.lr,
        progress, "coarse", config.lr_final,
    )
    if refine_epochs > 0:
        # The paper's second pass: targets are the weighted fusion of all MLPs' outputs for
        # each point (see ``CoarseConfig.refine_epochs`` for why it is off by default).
        # Fusion weight of each pair: that of its target point's vertex (point_ids is sorted).
        with torch.no_grad():
            out = (model(inputs) + base).double().cpu().numpy()
        rows = [(m, p.frame.to_global(out[b, : len(m)]),
                 p.point_weights[np.searchsorted(p.point_ids, m)])
                for b, (p, m) in enumerate(zip(patches, matched))]
        fused_points = weighted_fusion(
            points.shape[0],
            np.concatenate([r[0] for r in rows]),
            np.concatenate([r[1] for r in rows]),
            np.concatenate([r[2] for r in rows]),
            points,
        )
        final = train_fixed(
            model, FixedTargets(inputs, targets_from(fused_points), loss_w), refine_epochs,
            config.lr, progress, "coarse (fused targets)", config.lr_final,
        )
    vertices = _fuse_vertices(model, patches, kept, reference, r1, config, as_t)
    n_relax = relax_iterations(config, r1.shape[0])
    vertices = relax_tangential(vertices, reference.faces, r1, n_relax, config.relax_step)
    kept_r1 = False
    if config.keep_better:
        after = mean_distance_to_mesh(vertices, reference.faces, points)
        before = mean_distance_to_mesh(r1, reference.faces, points)
        if not after < before:
            log.info("coarse: R2 is no closer to the cloud than R1 (%.4g vs %.4g); keeping R1",
                     after, before)
            vertices, kept_r1 = r1.copy(), True
    return CoarseResult(vertices=vertices, loss=float(final.mean()), trained=len(patches),
                        kept_r1=kept_r1, epochs=(epochs, refine_epochs),
                        relax_iterations=n_relax, samples=sum(len(p.samples) for p in patches),
                        noise=noise, outliers=n_all - len(points))


def _fuse_vertices(model, patches, kept, reference, r1, config, as_t) -> np.ndarray:
    """R2: each vertex is the w_i-weighted mean of the outputs of the local MLPs containing it.

    Local meshes that were not trained contribute their R1 position with their weight, so the
    blend stays continuous where a part of the object is missing from the cloud.
    """
    local = reference.coarse
    local_vertices, _ = pad_sets([as_t(p.frame.to_local(r1[p.members])) for p in patches])
    with torch.no_grad():
        out = model(config.beta * local_vertices)
        if config.residual:
            out = out + local_vertices
        out = out.double().cpu().numpy()
    ids, vals, ws = [], [], []
    trained = set(kept)
    for b, (p, i) in enumerate(zip(patches, kept)):
        ids.append(p.members)
        vals.append(p.frame.to_global(out[b, : len(p.members)]))
        ws.append(local.weights[i])
    for i in range(len(local)):
        if i not in trained:
            ids.append(local.members[i])
            vals.append(r1[local.members[i]])
            ws.append(local.weights[i])
    return weighted_fusion(
        r1.shape[0], np.concatenate(ids), np.concatenate(vals), np.concatenate(ws), r1
    )
