"""Local coordinate frames shared by coarse and fine mapping, and weighted fusion of outputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LocalFrame:
    """``local = (x - origin) * scale``: a local mesh's centroid at 0, its radius about 1."""

    origin: np.ndarray
    """(3,) centroid of the local mesh in the normalised frame."""
    scale: float
    """1 / the local mesh's largest distance from its centroid (well-conditioned MLP inputs)."""

    def to_local(self, x: np.ndarray) -> np.ndarray:
        return (x - self.origin) * self.scale

    def to_global(self, y: np.ndarray) -> np.ndarray:
        return y / self.scale + self.origin


def local_frame(vertices: np.ndarray) -> LocalFrame:
    """Frame at the centroid of ``vertices`` (n, 3), scaled to unit radius."""
    origin = vertices.mean(axis=0)
    radius = float(np.linalg.norm(vertices - origin, axis=1).max())
    return LocalFrame(origin=origin, scale=1.0 / radius if radius > 0 else 1.0)


def weighted_fusion(
    n_items: int,
    item_ids: np.ndarray,
    values: np.ndarray,
    weights: np.ndarray,
    fallback: np.ndarray,
) -> np.ndarray:
    """Weighted mean of every item's candidate values.

    Args:
        n_items: number of items (vertices or points).
        item_ids: (K,) item each candidate belongs to.
        values: (K, 3) candidate positions.
        weights: (K,) candidate weights (>= 0).
        fallback: (n_items, 3) value of items with no candidate (or zero total weight).
    Returns:
        (n_items, 3) fused positions.
    """
    total = np.bincount(item_ids, weights=weights, minlength=n_items)
    acc = np.zeros((n_items, 3))
    for k in range(3):
        acc[:, k] = np.bincount(item_ids, weights=weights * values[:, k], minlength=n_items)
    out = fallback.astype(np.float64, copy=True)
    has = total > 0
    out[has] = acc[has] / total[has, None]
    return out
