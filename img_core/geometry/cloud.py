"""The measures of a point cloud that the steps share, taken once per cloud: its point spacing
and its noise. :func:`generate` measures the normalised input cloud and hands the
:class:`CloudFacts` to every step; a step that trains on a subset (its inliers) measures that."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.geometry.surface_fits import surface_noise


@dataclass(frozen=True)
class CloudFacts:
    """What the steps need to know about a cloud of N points, in the cloud's units."""

    count: int
    """N, the points measured (a check that the facts belong to the cloud they come with)."""
    spacing: float
    """Median distance of a point to its nearest neighbour: the unit of every length that the
    configuration gives "in spacings", so the defaults do not depend on the cloud's units."""
    noise: float
    """Noise in point spacings: the robust std of the points' distances to local quadrics
    (:func:`~img_core.geometry.surface_fits.surface_noise`) over ``spacing``. Clean scans and
    meshes read about 0.1 or less; the steps compare it with their ``max_noise``."""

    def check(self, points: np.ndarray) -> CloudFacts:
        """These facts, after checking that they were measured on ``points`` (N, 3)."""
        if len(points) != self.count:
            raise InputError(f"cloud facts measured on {self.count} points, given {len(points)}")
        return self


def point_spacing(points: np.ndarray) -> float:
    """Median distance of a point of ``points: (N, 3)`` to its nearest neighbour."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def noise_spacings(points: np.ndarray, spacing: float | None = None) -> float:
    """The noise of ``points: (N, 3)`` in point spacings (see :attr:`CloudFacts.noise`);
    ``spacing``: their point spacing when the caller has it."""
    s = point_spacing(points) if spacing is None else spacing
    return surface_noise(points) / max(s, 1e-300)


def measure_cloud(points: np.ndarray) -> CloudFacts:
    """The :class:`CloudFacts` of ``points: (N, 3)``."""
    spacing = point_spacing(points)
    return CloudFacts(count=len(points), spacing=spacing, noise=noise_spacings(points, spacing))
