"""The final projection's quadric size chosen for sparse noise (img_core.steps.fine.scales)."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.geometry.cloud import point_spacing
from img_core.geometry.surface_fits import fit_local_quadrics, project_to_local_quadrics
from img_core.steps.fine.scales import choose_scales

NARROW = (12, 0.7)
WIDER = ((20, 1.05), (30, 1.4))


def _plane(rng: np.random.Generator, n: int, moved_share: float, offset: float):
    xy = rng.uniform(-1, 1, (n, 2))
    cloud = np.column_stack([xy, np.zeros(n)])
    spacing = point_spacing(cloud)
    moved = rng.random(n) < moved_share
    cloud[moved, 2] += rng.uniform(-offset, offset, moved.sum()) * spacing
    queries = np.column_stack([rng.uniform(-0.9, 0.9, (400, 2)), np.zeros(400)])
    return cloud, queries, spacing


def _wavy(rng: np.random.Generator, n: int):
    xy = rng.uniform(-1, 1, (n, 2))
    height = lambda uv: 0.08 * np.sin(6 * uv[:, 0]) * np.cos(5 * uv[:, 1])  # noqa: E731
    cloud = np.column_stack([xy, height(xy)])
    quv = rng.uniform(-0.9, 0.9, (400, 2))
    return cloud, np.column_stack([quv, height(quv) + 0.01]), height


def test_the_library_projection_is_the_narrow_fit():
    rng = np.random.default_rng(0)
    cloud, queries, _ = _plane(rng, 1500, 0.4, 2.0)
    fits = fit_local_quadrics(cloud, queries, 12, 2, 5, 0.7, 2.0)
    onto, resid = project_to_local_quadrics(cloud, queries, 12, robust=5, bandwidth=0.7,
                                            tukey=2.0, residuals=True)
    assert np.array_equal(fits.projected, onto) and np.array_equal(fits.max_residual(), resid)
    with pytest.raises(InputError, match="cannot fit"):
        fit_local_quadrics(cloud[:5], queries, 12, 2)


def test_leave_one_out_scores_see_moved_points_and_not_clean_detail():
    """On exact plane points every left-out point is predicted; with 40 % of the points moved
    the narrow quadrics (about five points for six coefficients) mispredict more than wider
    ones, while on a clean wavy surface the wider ones mispredict more."""
    rng = np.random.default_rng(1)
    cloud, queries, _ = _plane(rng, 2500, 0.0, 0.0)
    assert fit_local_quadrics(cloud, queries, 12, 2, 5, 0.7, 2.0).loo_score(12, 0.3).max() < 1e-9
    cloud, queries, _ = _plane(rng, 2500, 0.4, 2.0)
    narrow = fit_local_quadrics(cloud, queries, 12, 2, 5, 0.7, 2.0).loo_score(12, 0.3)
    wide = fit_local_quadrics(cloud, queries, 30, 2, 5, 1.4, 2.0).loo_score(12, 0.3)
    assert np.median(wide / narrow) < 0.8
    cloud, queries, _ = _wavy(rng, 2500)
    narrow = fit_local_quadrics(cloud, queries, 12, 2, 5, 0.7, 2.0).loo_score(12, 0.3)
    wide = fit_local_quadrics(cloud, queries, 30, 2, 5, 1.4, 2.0).loo_score(12, 0.3)
    assert np.median(wide / narrow) > 1.0


def test_sparse_noise_takes_wider_quadrics_and_clean_detail_keeps_the_narrow_ones():
    """A plane with 40 % of its points moved up to 2 spacings: most queries take wider
    quadrics and land closer to the plane; a clean wavy surface keeps every narrow quadric."""
    rng = np.random.default_rng(2)
    cloud, queries, _ = _plane(rng, 2500, 0.4, 2.0)
    narrow = project_to_local_quadrics(cloud, queries, 12, robust=5, bandwidth=0.7, tukey=2.0)
    chosen = choose_scales(cloud, queries, NARROW, WIDER, 5, 2.0, gate=0.8, margin=0.7)
    assert chosen.ratio < 0.5 and (chosen.scale > 0).mean() > 0.6
    assert np.abs(chosen.projected[:, 2]).mean() < 0.4 * np.abs(narrow[:, 2]).mean()
    off = choose_scales(cloud, queries, NARROW, WIDER, 5, 2.0, gate=0.0, margin=0.7)
    assert np.array_equal(off.projected, narrow) and not off.scale.any()
    cloud, queries, height = _wavy(rng, 2500)
    narrow = project_to_local_quadrics(cloud, queries, 12, robust=5, bandwidth=0.7, tukey=2.0)
    kept = choose_scales(cloud, queries, NARROW, WIDER, 5, 2.0, gate=0.8, margin=0.7)
    assert kept.ratio >= 0.8 and not kept.scale.any()
    assert np.array_equal(kept.projected, narrow)
    assert np.abs(kept.projected[:, 2] - height(kept.projected[:, :2])).mean() < 1e-3


def test_narrow_quadrics_of_few_points_are_fitted_at_a_lower_order_and_kept():
    """A ``surface_k`` under 9 points cannot fit a quadric: the narrow fit is the lowered-order
    one of project_to_local_quadrics, with its standard errors, whatever the gate says."""
    rng = np.random.default_rng(3)
    cloud, queries, _ = _plane(rng, 1500, 0.4, 2.0)
    onto, resid, se = project_to_local_quadrics(cloud, queries, 6, robust=5, bandwidth=0.7,
                                                tukey=2.0, residuals=True, stderr=True)
    chosen = choose_scales(cloud, queries, (6, 0.7), WIDER, 5, 2.0, gate=0.8, margin=0.7,
                           stderr=True)
    assert np.array_equal(chosen.projected, onto) and np.array_equal(chosen.max_residual, resid)
    assert np.array_equal(chosen.stderr, se) and not chosen.scale.any()
    wide = choose_scales(cloud, queries, NARROW, WIDER, 5, 2.0, gate=0.8, margin=0.7,
                         stderr=True)
    _, se12 = project_to_local_quadrics(cloud, queries, 12, robust=5, bandwidth=0.7, tukey=2.0,
                                        stderr=True)
    assert wide.scale.any() and np.array_equal(wide.stderr, se12)
    assert choose_scales(cloud, queries, NARROW, WIDER, 5, 2.0, 0.8, 0.7).stderr is None
