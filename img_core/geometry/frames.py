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
    fallback: np.ndarray | None,
) -> np.ndarray:
    """Weighted mean of every item's candidate values (coarse fusion; fine fusion after top-k).

    Args:
        n_items: number of items (vertices or points).
        item_ids: (K,) item each candidate belongs to.
        values: (K, D) candidate positions.
        weights: (K,) candidate weights (>= 0).
        fallback: (n_items, D) value of items with no candidate (or zero total weight); NaN
            there if None.
    Returns:
        (n_items, D) float64 fused positions.
    """
    total = np.bincount(item_ids, weights=weights, minlength=n_items)
    acc = np.stack(
        [np.bincount(item_ids, weights=weights * values[:, k], minlength=n_items)
         for k in range(values.shape[1])],
        axis=1,
    )
    if fallback is None:
        out = np.full((n_items, values.shape[1]), np.nan)
    else:
        out = np.asarray(fallback, np.float64).copy()
    has = total > 0
    out[has] = acc[has] / total[has, None]
    return out
