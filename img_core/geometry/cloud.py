"""Measures of a point cloud that every step uses: its point spacing."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def point_spacing(points: np.ndarray) -> float:
    """Median distance of a point of ``points: (N, 3)`` to its nearest neighbour."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))
