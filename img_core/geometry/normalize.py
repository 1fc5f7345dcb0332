"""One normalisation for every stage: centre the cloud and scale it inside the unit sphere."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from img_core.errors import InputError

MIN_POINTS = 100
"""Fewest input points iMG accepts: below this the 32 local clouds are nearly empty."""


@dataclass(frozen=True)
class Normalization:
    """``normalised = (x - centre) * scale``; the reference sphere (radius 1) encloses the cloud."""

    centre: np.ndarray
    """(3,) float64 centre subtracted from the input."""
    scale: float
    """Factor applied after centring (1 / largest distance from the centre)."""

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) input-frame points -> normalised frame."""
        return (np.asarray(x, dtype=np.float64) - self.centre) * self.scale

    def invert(self, y: np.ndarray) -> np.ndarray:
        """(N, 3) normalised points -> the input's own units and frame."""
        return np.asarray(y, dtype=np.float64) / self.scale + self.centre


def check_points(points: np.ndarray, min_points: int = MIN_POINTS) -> np.ndarray:
    """Validate a point cloud and return it as (N, 3) float64."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"point cloud must be an (N, 3) array, got shape {p.shape}")
    if p.shape[0] == 0:
        raise InputError("point cloud is empty")
    if not np.isfinite(p).all():
        bad = int((~np.isfinite(p)).any(axis=1).sum())
        raise InputError(f"point cloud has {bad} points with NaN or inf coordinates")
    if p.shape[0] < min_points:
        raise InputError(f"point cloud has {p.shape[0]} points; iMG needs at least {min_points}")
    p = p.astype(np.float64)
    if np.ptp(p, axis=0).max() <= 0:
        raise InputError("point cloud has zero extent (all points coincide)")
    return p


def fit_normalization(points: np.ndarray) -> Normalization:
    """Centre on the mean and scale so that the farthest point lies on the unit sphere."""
    p = np.asarray(points, dtype=np.float64)
    centre = p.mean(axis=0)
    radius = float(np.linalg.norm(p - centre, axis=1).max())
    return Normalization(centre=centre, scale=1.0 / radius)
