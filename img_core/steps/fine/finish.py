"""The end of the fine step: R3's final projection onto its own local quadrics, the safeguards
that follow it, and the check that R3 is closer to the cloud than R2 (``keep_better``)."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import cast

import numpy as np

from img_core.geometry.closest import mean_distance_to_mesh
from img_core.geometry.surface_fits import (
    project_to_local_quadrics,
    significant_share,
)
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.safeguard import limit_strain, untangle
from img_core.steps.fine.scales import ScaleChoice, choose_scales

log = logging.getLogger(__name__)

_CLOSER = 1e-6
"""Relative margin by which R3 must be closer to the cloud than R2 to replace it."""


def quadric_targets(points: np.ndarray, queries: np.ndarray, cfg: FineConfig,
                    final: bool = False) -> np.ndarray:
    """``queries`` projected onto their weighted local quadrics with ``cfg``'s settings: the
    vertex targets use ``surface_robust`` and ``surface_tukey``; the final projection's narrow
    quadrics (``final``; :func:`final_scales` chooses among sizes) use ``final_robust``,
    ``final_tukey`` and the bandwidth scaled by ``final_bandwidth_scale``."""
    h = cfg.surface_bandwidth
    bandwidth_scale = cfg.final_bandwidth_scale if final else 1.0
    robust = cfg.final_robust if final else cfg.surface_robust
    tukey = cfg.final_tukey if final else cfg.surface_tukey
    return cast(np.ndarray, project_to_local_quadrics(
        points, queries, cfg.surface_k, robust=robust,
        bandwidth=None if h is None else h * bandwidth_scale, tukey=tukey))


def finish(p: np.ndarray, r2: np.ndarray, fused_r3: np.ndarray, faces: np.ndarray,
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
        choice = final_scales(p, r3, cfg, stderr=cfg.final_stderr > 0)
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


def final_scales(p: np.ndarray, r3: np.ndarray, cfg: FineConfig,
                  stderr: bool = False) -> ScaleChoice:
    """The final projection's quadrics of ``r3``'s vertices: ``cfg``'s final settings, their
    size chosen for sparse noise (:mod:`img_core.steps.fine.scales`; the narrow ones alone when
    ``final_scale_gate`` is 0, as ``quadric_targets(..., final=True)``)."""
    h = cfg.surface_bandwidth
    h = None if h is None else h * cfg.final_bandwidth_scale
    wider = [(k, None if h is None else h * f) for k, f in cfg.final_scales]
    return choose_scales(p, r3, (cfg.surface_k, h), wider, cfg.final_robust, cfg.final_tukey,
                         cfg.final_scale_gate, cfg.final_scale_margin, stderr)


def cloud_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                   cfg: FineConfig, sparse: bool = False) -> float:
    """The two-sided distance of a mesh ``(vertices, faces)`` to a cloud ``points``, the
    cloud's analogue of the PM distance: the mean of the points' distance to the mesh's
    triangles and the vertices' distance to the cloud's surface (their projection onto its local
    quadrics, ``quadric_targets``). No ground truth is involved. On a ``sparse`` noise cloud
    (the final projection's test, :mod:`img_core.steps.fine.scales`) the vertices' side uses the
    quadrics of the scale each vertex needs: the narrow ones follow the moved points.

    The points' side alone favours a coarse mesh whose vertices stand off the surface: its
    chords then pass closer to the points between them, and R3 would be thrown away where it is
    nearer the truth. The vertices' side uses quadrics, not the points' tangent planes: the
    surface curves away from a tangent plane, and the planes' side rewards vertices outside it.
    """
    if sparse:
        onto = final_scales(points, vertices, replace(cfg, final_scale_gate=np.inf)).projected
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
