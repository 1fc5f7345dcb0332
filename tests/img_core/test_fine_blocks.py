"""Block division of fine local mapping: polynomial fits, splitting, merging, enlargement."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.geometry.surface_fits import (
    fit_surface,
    fitting_error,
    n_coefficients,
    order_for,
    project_to_local_quadrics,
    sample_surface,
    significant_share,
    surface_noise,
)
from img_core.steps.fine.blocks import (
    default_tau_e,
    divide_into_blocks,
    estimate_noise,
    point_spacing,
)
from img_core.steps.fine.config import FineConfig


def _plane(n: int, rng: np.random.Generator, tilt: bool) -> np.ndarray:
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.3 * xy[:, 0] - 0.2 * xy[:, 1] if tilt else np.zeros(n)
    return np.column_stack([xy, z])


def _sphere_cap(n: int, rng: np.random.Generator, half_angle: float) -> np.ndarray:
    z = rng.uniform(np.cos(half_angle), 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def test_quintic_surface_is_fitted_exactly_and_orders_drop_for_small_sets():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, size=(200, 2))
    z = 0.1 + xy[:, 0] ** 5 - 0.5 * xy[:, 0] ** 2 * xy[:, 1] ** 3 + 0.2 * xy[:, 1]
    pts = np.column_stack([xy, z])
    assert n_coefficients(5) == 21
    assert fitting_error(pts, 5, "world") < 1e-9
    assert fitting_error(pts, 3, "world") > 1e-3
    assert [order_for(n, 5) for n in (4, 5, 9, 15, 23, 32, 500)] == [0, 1, 2, 3, 4, 5, 5]
    assert fitting_error(pts[:5], 5, "world", min_points=6) == 0.0


def test_pca_frame_fits_vertical_plane_that_world_frame_cannot():
    rng = np.random.default_rng(1)
    p = _plane(300, rng, tilt=False)[:, [0, 2, 1]]  # the plane y = 0, a wall for z = f(x, y)
    assert fitting_error(p, 5, "pca") < 1e-9
    assert fitting_error(p, 5, "world") > 0.5


def test_surface_samples_lie_on_the_fit_within_the_footprint():
    rng = np.random.default_rng(2)
    p = _sphere_cap(400, rng, 0.6)
    fit = fit_surface(p, 5, "pca")
    s = sample_surface(fit, p, 150, rng)
    assert s.shape == (150, 3)
    assert np.abs(np.linalg.norm(s, axis=1) - 1).max() < 5e-3
    assert np.arccos(s[:, 2].min()) < 0.65


def test_local_quadric_projection_puts_offset_points_on_a_sphere():
    """Queries 3 % off a densely sampled unit sphere land on it (a quadric fits a sphere's
    neighbourhood to second order) and move along the normal, not sideways."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=(4000, 3))
    cloud = d / np.linalg.norm(d, axis=1, keepdims=True)
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    queries = u * rng.choice([0.97, 1.03], size=(300, 1))
    out = project_to_local_quadrics(cloud, queries, k=12)
    assert out.shape == queries.shape
    assert np.abs(np.linalg.norm(out, axis=1) - 1).mean() < 2e-3
    assert np.abs(np.linalg.norm(out, axis=1) - 1).max() < 1e-2
    assert np.degrees(np.arccos(np.clip(np.sum(out / np.linalg.norm(out, axis=1, keepdims=True)
                                                * u, axis=1), -1, 1))).max() < 0.5
    flat = _plane(500, rng, tilt=True)
    lifted = flat[:50] + 0.05 * np.cross(flat[1] - flat[0], flat[2] - flat[0])
    on = project_to_local_quadrics(flat, lifted, k=12)
    assert fitting_error(np.vstack([flat, on]), 1, "pca") < 1e-9


def test_weighted_quadrics_follow_a_wavy_surface_closer():
    """z = 0.05 sin(12x) cos(12y), sampled sparsely for its waves: a quadric over 12 neighbours
    averages the curvature away, the Gaussian-weighted one follows the points next to the query
    (the bandwidth's whole purpose), and both land queries 0.05 off the surface back on it."""
    rng = np.random.default_rng(7)

    def height(xy):
        return 0.05 * np.sin(12 * xy[:, 0]) * np.cos(12 * xy[:, 1])

    xy = rng.uniform(-1, 1, (1500, 2))
    cloud = np.column_stack([xy, height(xy)])
    qxy = rng.uniform(-0.8, 0.8, (400, 2))
    queries = np.column_stack([qxy, height(qxy) + rng.choice([-0.05, 0.05], 400)])
    errors = {}
    for bw in (None, 0.7):
        out = project_to_local_quadrics(cloud, queries, k=12, bandwidth=bw)
        errors[bw] = np.abs(out[:, 2] - height(out[:, :2])).mean()
    assert errors[0.7] < 0.85 * errors[None]
    assert errors[0.7] < 0.002


def test_surface_noise_ignores_curvature_and_sees_noise():
    """A dense sphere and a plane read (almost) zero, although the sphere's points lie well off
    their neighbourhoods' planes; 40 % of the points moved by U[-0.05, 0.05] (1.5 spacings, as
    the paper's 40 % / 3 mm on the bunny) read as noise."""
    rng = np.random.default_rng(6)
    d = rng.normal(size=(3000, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True)
    spacing = point_spacing(sphere)
    assert surface_noise(sphere) < 0.02 * spacing
    assert estimate_noise(sphere) > 5 * surface_noise(sphere)
    assert surface_noise(_plane(2000, rng, tilt=True)) < 1e-9
    noisy = sphere.copy()
    moved = rng.choice(len(noisy), 1200, replace=False)
    noisy[moved] += rng.uniform(-0.05, 0.05, (1200, 3))
    assert surface_noise(noisy) > 0.25 * point_spacing(noisy)


@pytest.mark.parametrize("frame", ["pca", "world"])
def test_a_plane_needs_one_block(frame):
    rng = np.random.default_rng(3)
    p = _plane(2000, rng, tilt=False)
    blocks = divide_into_blocks(p, tau_e=1e-4, config=FineConfig(frame=frame))
    assert blocks.count == 1
    assert set(blocks.members(0).tolist()) == set(range(len(p)))


def test_a_tilted_plane_needs_one_block_in_the_pca_frame():
    rng = np.random.default_rng(4)
    blocks = divide_into_blocks(_plane(2000, rng, tilt=True), 1e-4, FineConfig(frame="pca"))
    assert blocks.count == 1


def test_a_sphere_cap_needs_more_blocks_as_tau_shrinks():
    rng = np.random.default_rng(5)
    p = _sphere_cap(2500, rng, 1.2)
    counts = [divide_into_blocks(p, tau, FineConfig()).count for tau in (0.05, 3e-3, 2e-4)]
    assert counts[0] == 1
    assert counts[0] < counts[1] < counts[2]


def test_blocks_pass_the_threshold_cover_every_point_and_overlap():
    rng = np.random.default_rng(6)
    p = _sphere_cap(2500, rng, 1.2)
    cfg = FineConfig(max_split=6)
    tau = 2e-3
    b = divide_into_blocks(p, tau, cfg)
    assert (b.errors <= tau).all()
    for k in range(b.count):  # the error is that of the points the block owns
        own = np.flatnonzero(b.owner == k)
        assert fitting_error(p[own], cfg.order, cfg.frame, cfg.min_fit_points) <= tau
        assert set(own.tolist()) <= set(b.members(k).tolist())
    sizes = np.diff(b.member_ptr)
    assert sizes.sum() > len(p)  # enlarged blocks overlap
    inside = np.all((p[:, None] >= b.mins[None]) & (p[:, None] <= b.maxs[None]), axis=2)
    assert inside[np.arange(len(p)), b.owner].all()


def test_tau_e_default_follows_spacing_and_noise():
    rng = np.random.default_rng(7)
    p = _plane(3000, rng, tilt=True)
    h = point_spacing(p)
    assert 0.01 < h < 0.04
    assert estimate_noise(p) < 1e-9
    assert default_tau_e(p, FineConfig()) == pytest.approx(h)
    noisy = p + rng.normal(0, 0.01, p.shape) * np.array([0, 0, 1])
    assert 0.005 < estimate_noise(noisy) < 0.015
    assert default_tau_e(noisy, FineConfig()) > default_tau_e(p, FineConfig()) + 0.01
    assert default_tau_e(p, FineConfig(tau_e=0.5)) == 0.5
    scaled = default_tau_e(p * 100, FineConfig())
    assert scaled == pytest.approx(100 * default_tau_e(p, FineConfig()))


def test_bad_inputs_raise():
    with pytest.raises(InputError, match="tau_e must be positive"):
        divide_into_blocks(np.zeros((10, 3)), 0.0)
    with pytest.raises(InputError, match="finite non-empty"):
        divide_into_blocks(np.full((10, 3), np.nan), 1.0)
    with pytest.raises(InputError, match="frame must be"):
        FineConfig(frame="local")


def test_tighter_tukey_weights_reject_sparse_outliers():
    """A plane with 15 % of its points moved 1.5 spacings off it (sparse noise, as the paper's
    noise on the box's faces): queries 0.3 spacings off land closer to the plane with c = 2 and
    5 refits (the final projection's default) than with Tukey's usual c = 4.685 and 2 refits,
    which keeps the moved points in the fit."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, (2000, 2))
    cloud = np.column_stack([xy, np.zeros(2000)])
    spacing = point_spacing(cloud)
    moved = rng.random(2000) < 0.15
    cloud[moved, 2] += rng.choice([-1.5, 1.5], moved.sum()) * spacing
    queries = np.column_stack([rng.uniform(-0.9, 0.9, (400, 2)),
                               rng.choice([-0.3, 0.3], 400) * spacing])
    usual = project_to_local_quadrics(cloud, queries, 12, robust=2, bandwidth=0.7)
    tight = project_to_local_quadrics(cloud, queries, 12, robust=5, bandwidth=0.7, tukey=2.0)
    assert np.abs(tight[:, 2]).mean() < 0.8 * np.abs(usual[:, 2]).mean()
    assert np.abs(tight[:, 2]).mean() < 0.15 * spacing


def test_quadric_height_stderr_matches_the_scatter_over_noise_draws():
    """The standard error the fit reports is the spread of the fitted height over fresh noise:
    one plane layout, 200 draws of Gaussian height noise, Gaussian-weighted quadrics."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (1500, 2))
    queries = np.column_stack([rng.uniform(-0.8, 0.8, (150, 2)), np.zeros(150)])
    sigma = 0.3 * point_spacing(np.column_stack([xy, np.zeros(1500)]))
    heights, errors = [], []
    for _ in range(200):
        cloud = np.column_stack([xy, rng.normal(0, sigma, 1500)])
        out, se = project_to_local_quadrics(cloud, queries, 12, bandwidth=0.7, stderr=True)
        heights.append(out[:, 2])
        errors.append(se)
    scatter = np.std(heights, axis=0)
    predicted = np.mean(errors, axis=0)
    assert 0.75 < np.median(predicted / scatter) < 1.33
    assert np.corrcoef(predicted, scatter)[0, 1] > 0.5
    exact = np.column_stack([xy, 0.3 * xy[:, 0] - 0.2 * xy[:, 1]])  # any frame fits it
    _, resid, se = project_to_local_quadrics(exact, queries, 12, bandwidth=0.7, residuals=True,
                                             stderr=True)
    assert se.max() < 1e-9 and resid.max() < 1e-9


def test_significant_share_shrinks_moves_by_their_standard_errors():
    moves = np.array([[3.0, 0, 0], [0, 0.5, 0], [0, 0, 0], [1.0, 1.0, 0]])
    se = np.array([1.0, 1.0, 1.0, 0.0])
    assert np.allclose(significant_share(moves, se, 1.0), [2 / 3, 0, 0, 1])
    assert np.allclose(significant_share(moves, se, 0.0), 1)
    with pytest.raises(InputError, match="significance"):
        significant_share(moves, se, -1.0)


def test_shrunk_moves_follow_sparse_noise_less():
    """A plane with 60 % of its points moved by N(0, 1 spacing) (the paper's 60 % cells): queries
    on the plane projected onto their tight-Tukey quadrics move off it; shrunk by two standard
    errors they end closer to it, and on a clean sphere the shrink leaves them within 1e-3."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-1, 1, (2500, 2))
    cloud = np.column_stack([xy, np.zeros(2500)])
    spacing = point_spacing(cloud)
    moved = rng.random(2500) < 0.6
    cloud[moved, 2] += rng.normal(0, spacing, moved.sum())
    queries = np.column_stack([rng.uniform(-0.9, 0.9, (400, 2)), np.zeros(400)])
    onto, se = project_to_local_quadrics(cloud, queries, 12, robust=5, bandwidth=0.7, tukey=2.0,
                                         stderr=True)
    shrunk = queries + significant_share(onto - queries, se, 2.0)[:, None] * (onto - queries)
    assert np.abs(shrunk[:, 2]).mean() < 0.8 * np.abs(onto[:, 2]).mean()
    d = rng.normal(size=(4000, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True)
    u = rng.normal(size=(300, 3))
    off = 1.03 * u / np.linalg.norm(u, axis=1, keepdims=True)
    onto, se = project_to_local_quadrics(sphere, off, 12, robust=5, bandwidth=0.7, tukey=2.0,
                                         stderr=True)
    shrunk = off + significant_share(onto - off, se, 2.0)[:, None] * (onto - off)
    assert np.abs(np.linalg.norm(shrunk, axis=1) - 1).mean() < 1e-3
