"""Inliers of a noisy cloud: the points near a mesh that already follows its surface.

Coarse mapping (against R1) and fine mapping (against R2) both train on these when the cloud
reads noisier than their ``max_noise``. A mesh fitted to a noisy cloud lies among the points,
so the points it leaves far away are the moved ones: on Max Planck with noise 40 % / 3 mm the
points within 2 robust stds of R2 are 1,921 of 2,500 (76 % of them unmoved, against 60 % in
the cloud) and their noise falls from 0.40 to 0.14 point spacings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from img_core.fine.blocks import point_spacing
from img_core.fine.surface import surface_noise
from img_core.metrics import point_to_mesh

log = logging.getLogger(__name__)

MIN_INLIERS = 100
"""The fewest points an inlier set may keep (the CLI's floor for any input cloud)."""


@dataclass(frozen=True)
class Inliers:
    """The points kept (M, 3), their point spacing, the factor that kept them, their noise."""

    points: np.ndarray
    spacing: float
    factor: float
    noise: float
    """``noise_spacings`` of ``points``."""


def noise_spacings(points: np.ndarray, spacing: float | None = None) -> float:
    """The noise of ``points: (N, 3)`` in point spacings (``surface.surface_noise``).

    The clean benchmark shapes read 0.00-0.12; the paper's noise 40 % / 3 mm reads 0.19 (box)
    to 0.40 (Max Planck)."""
    s = point_spacing(points) if spacing is None else spacing
    return surface_noise(points) / max(s, 1e-300)


def within(distances: np.ndarray, factor: float) -> np.ndarray:
    """(N,) bool: ``distances`` below ``factor`` robust stds (1.4826 x their median)."""
    return distances < factor * 1.4826 * np.median(distances)


def drop_outliers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  factor: float) -> np.ndarray:
    """The points of ``points: (N, 3)`` within ``factor`` robust stds of the mesh
    ``(vertices (M, 3), faces (F, 3))``, by point-to-triangle distance."""
    return points[within(point_to_mesh(points, vertices, faces), factor)]


def clean_share(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                max_noise: float, factors: tuple[float, ...], stage: str,
                min_points: int = MIN_INLIERS) -> Inliers | None:
    """The largest inlier set, over ``factors`` in turn, whose noise is within ``max_noise``.

    Args:
        points: (N, 3) the cloud.
        vertices, faces: the mesh the distances are measured to.
        factors: robust-std factors tried in order (largest first keeps the most points).
        stage: the name logged with each try.
        min_points: a share with fewer points ends the search.

    Returns:
        The first share that reads within ``max_noise``; None when none does.
    """
    d = point_to_mesh(points, vertices, faces)
    for factor in factors:
        kept = points[within(d, factor)]
        if len(kept) < min_points:
            return None
        spacing = point_spacing(kept)
        noise = noise_spacings(kept, spacing)
        log.info("%s: %d of %d points within %g robust stds, noise %.3f spacings",
                 stage, len(kept), len(points), factor, noise)
        if noise <= max_noise:
            return Inliers(kept, spacing, factor, noise)
    return None
