"""Weighted top-k fusion of the outputs of overlapping local meshes (iMG step 3c)."""

from __future__ import annotations

import numpy as np

from img_core.errors import InputError
from img_core.geometry.frames import weighted_fusion

WEIGHT_FLOOR = 1e-4
"""Added to every weight so that a vertex covered only by mesh boundaries (weight 0) still fuses."""


def top_k_rows(target: np.ndarray, weight: np.ndarray, k: int) -> np.ndarray:
    """Mask (R,) of the rows holding, per target, the ``k`` largest weights (ties: first rows).

    ``target: (R,) int`` says which output each row contributes to, ``weight: (R,)`` its weight.
    """
    order = np.lexsort((np.arange(len(target)), -weight, target))
    t = target[order]
    start = np.r_[0, np.flatnonzero(t[1:] != t[:-1]) + 1]
    run = np.zeros(len(t), np.int64)
    run[start] = 1
    group_start = np.maximum.accumulate(np.where(run == 1, np.arange(len(t)), 0))
    keep = np.zeros(len(target), bool)
    keep[order] = (np.arange(len(t)) - group_start) < k
    return keep


def fuse_top_k(target: np.ndarray, weight: np.ndarray, values: np.ndarray, n_targets: int,
               k: int = 3, fallback: np.ndarray | None = None) -> np.ndarray:
    """Per target, the weighted mean of the values of its ``k`` highest-weight rows.

    Args:
        target: (R,) int in [0, n_targets), the output (vertex or point) each row is for.
        weight: (R,) float >= 0, e.g. the local mesh weight w^F_j of that vertex.
        values: (R, 3) float, the local mesh's output for that vertex.
        n_targets: number of outputs.
        k: rows kept per target (the paper: 3).
        fallback: (n_targets, 3) used where a target has no row; NaN if None.

    Returns:
        (n_targets, 3) float64.
    """
    target = np.asarray(target, np.int64)
    weight = np.asarray(weight, np.float64)
    values = np.asarray(values, np.float64)
    if not (target.ndim == 1 and weight.shape == target.shape
            and values.shape == (len(target), values.shape[-1])):
        raise InputError("fusion target (R,), weight (R,) and values (R, D) must match")
    if len(target) and (target.min() < 0 or target.max() >= n_targets):
        raise InputError(f"fusion targets must lie in [0, {n_targets})")
    if (weight < 0).any() or k < 1:
        raise InputError("fusion weights must be >= 0 and k >= 1")
    keep = top_k_rows(target, weight, k)
    return weighted_fusion(n_targets, target[keep], values[keep], weight[keep] + WEIGHT_FLOOR,
                           fallback)
