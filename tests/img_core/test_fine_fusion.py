"""Weighted top-k fusion of overlapping local-mesh outputs, against a naive loop."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.steps.fine.fusion import WEIGHT_FLOOR, fuse_top_k, top_k_rows


def _naive(target, weight, values, n, k):
    out = np.full((n, values.shape[1]), np.nan)
    for t in range(n):
        rows = [r for r in range(len(target)) if target[r] == t]
        rows.sort(key=lambda r: (-weight[r], r))
        rows = rows[:k]
        if rows:
            w = np.array([weight[r] + WEIGHT_FLOOR for r in rows])
            out[t] = (values[rows] * w[:, None]).sum(axis=0) / w.sum()
    return out


@pytest.mark.parametrize("k", [1, 3, 5])
def test_top_k_fusion_matches_a_naive_loop(k):
    rng = np.random.default_rng(k)
    n, rows = 40, 300
    target = rng.integers(0, n - 3, rows)  # the last targets get no row
    weight = np.round(rng.uniform(0, 1, rows), 1)  # many ties
    values = rng.normal(size=(rows, 3))
    got = fuse_top_k(target, weight, values, n, k)
    want = _naive(target, weight, values, n, k)
    assert np.allclose(got, want, equal_nan=True)
    assert np.isnan(got[-3:]).all()


def test_top_three_ignores_low_weight_outputs():
    target = np.array([0, 0, 0, 0, 1])
    weight = np.array([0.9, 0.8, 0.7, 0.1, 0.0])
    values = np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [100, 0, 0], [5, 5, 5]])
    keep = top_k_rows(target, weight, 3)
    assert keep.tolist() == [True, True, True, False, True]
    out = fuse_top_k(target, weight, values, 3, 3, fallback=np.full((3, 3), -1.0))
    assert np.allclose(out, [[1, 0, 0], [5, 5, 5], [-1, -1, -1]])  # weight 0 still fuses


def test_bad_fusion_inputs_raise():
    with pytest.raises(InputError, match="must lie in"):
        fuse_top_k(np.array([3]), np.array([1.0]), np.zeros((1, 3)), 3)
    with pytest.raises(InputError, match="weights must be >= 0"):
        fuse_top_k(np.array([0]), np.array([-1.0]), np.zeros((1, 3)), 3)
    with pytest.raises(InputError, match="must match"):
        fuse_top_k(np.array([0, 1]), np.array([1.0]), np.zeros((2, 3)), 3)
