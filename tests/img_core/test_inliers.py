"""Inliers of a noisy cloud: robust-std cut, noise reading, the clean share near a mesh, the
isolated outliers of sparse noise."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.geometry.cloud import measure_cloud, noise_spacings, point_spacing
from img_core.geometry.inliers import (
    clean_share,
    isolated_outliers,
    isolated_rounds,
    one_sided,
    signed_offsets,
    within,
)
from img_core.geometry.metrics import point_to_mesh
from img_core.reference import icosphere_reference


@pytest.fixture
def on_ellipsoid(ellipsoid):
    """``on_ellipsoid(n, seed)``: n random points on the ellipsoid."""
    return lambda n, seed: ellipsoid.points(np.random.default_rng(seed).normal(size=(n, 3)))


@pytest.fixture
def mesh_on_ellipsoid(ellipsoid):
    """The 2,562-vertex reference laid on the ellipsoid: (vertices, faces)."""
    ref = icosphere_reference(2562)
    return ellipsoid.radial(ref.directions), ref.faces


def test_within_cuts_at_factor_robust_stds_of_the_median():
    d = np.array([1.0] * 9 + [2.9, 3.0, 10.0])  # median 1: robust std 1.4826
    np.testing.assert_array_equal(within(d, 2.0), [True] * 10 + [False, False])
    assert within(d, 10.0).all()


def test_noise_reading_is_low_on_a_clean_surface_and_high_with_moved_points(
        on_ellipsoid, move_points):
    clean = on_ellipsoid(2500, 0)
    noisy, _ = move_points(clean, np.random.default_rng(1), 0.6, 0.05)
    assert noise_spacings(clean) < 0.05
    assert noise_spacings(noisy) > 0.4
    # in point spacings: the reading does not change with the cloud's scale
    assert np.isclose(noise_spacings(10 * noisy), noise_spacings(noisy))


def test_cloud_facts_hold_the_spacing_and_noise_and_belong_to_their_cloud(
        on_ellipsoid, move_points):
    noisy, _ = move_points(on_ellipsoid(2500, 0), np.random.default_rng(1), 0.6, 0.05)
    facts = measure_cloud(noisy)
    assert facts.count == len(noisy)
    assert facts.spacing == point_spacing(noisy)
    assert facts.noise == noise_spacings(noisy) > 0.4
    assert facts.check(noisy) is facts
    with pytest.raises(InputError, match="2500 points, given 2499"):
        facts.check(noisy[1:])


def test_clean_share_keeps_the_unmoved_points_and_reads_within_max_noise(
        mesh_on_ellipsoid, on_ellipsoid, move_points):
    vertices, faces = mesh_on_ellipsoid
    noisy, moved = move_points(on_ellipsoid(2500, 2), np.random.default_rng(3), 0.6, 0.05)
    share = clean_share(noisy, vertices, faces, 0.25, (2.0, 1.5, 1.0, 0.75, 0.5), "test")
    assert share is not None and share.noise <= 0.25
    kept = {tuple(p) for p in share.points}
    assert all(tuple(p) in kept for p in noisy[~moved])
    assert sum(tuple(p) in kept for p in noisy[moved]) < 0.5 * moved.sum()
    assert share.factor in (2.0, 1.5, 1.0, 0.75, 0.5)
    assert np.isclose(share.noise, noise_spacings(share.points))


def test_clean_share_is_none_when_no_factor_gets_clean_enough_or_too_few_points_stay(
        mesh_on_ellipsoid, on_ellipsoid, move_points):
    vertices, faces = mesh_on_ellipsoid
    noisy, _ = move_points(on_ellipsoid(2500, 4), np.random.default_rng(5), 0.6, 0.05)
    assert clean_share(noisy, vertices, faces, 0.0, (2.0,), "test") is None
    assert clean_share(noisy, vertices, faces, 0.25, (2.0,), "test", min_points=3000) is None
    assert clean_share(noisy, vertices, faces, 0.25, (), "test") is None


def test_signed_offsets_are_positive_outside_a_closed_mesh_and_negative_inside(
        mesh_on_ellipsoid, on_ellipsoid):
    vertices, faces = mesh_on_ellipsoid
    on = on_ellipsoid(200, 6)
    out = signed_offsets(1.05 * on, vertices, faces)
    inside = signed_offsets(0.95 * on, vertices, faces)
    assert (out > 0).all() and (inside < 0).all()
    # the size is the distance to the surface where the closest point lies inside a triangle,
    # and less (its normal component) where it lies on an edge
    dist = point_to_mesh(1.05 * on, vertices, faces)
    assert (np.abs(out) <= dist + 1e-5).all()
    assert np.median(np.abs(dist - np.abs(out))) < 1e-5
    assert 0.01 < np.median(out) < 0.05


def test_isolated_outliers_finds_the_points_moved_off_a_surface_the_rest_lie_on(
        mesh_on_ellipsoid, on_ellipsoid, move_points):
    vertices, faces = mesh_on_ellipsoid
    clean = on_ellipsoid(2500, 7)
    noisy, moved = move_points(clean, np.random.default_rng(8), 0.2, 0.05)
    flagged = isolated_outliers(noisy, vertices, faces, 4.0)
    far = moved & (np.abs(signed_offsets(noisy, vertices, faces)) > 0.01)
    assert flagged[far].mean() > 0.9  # those moved by more than a fifth of the amplitude
    # a chord's sag makes a few unmoved points stand out: far under FineConfig.isolated_share
    assert flagged[~moved].mean() < 0.005
    assert isolated_outliers(clean, vertices, faces, 4.0).mean() < 0.005


def test_isolated_outliers_leaves_a_region_the_mesh_misses_as_a_whole(
        mesh_on_ellipsoid, on_ellipsoid):
    """A mesh 3 % too small over a whole cap: every point there stands off it, together."""
    vertices, faces = mesh_on_ellipsoid
    cap = vertices[:, 0] > 0.5
    shrunk = vertices.copy()
    shrunk[cap] *= 0.97
    flagged = isolated_outliers(on_ellipsoid(2500, 9), shrunk, faces, 4.0)
    assert flagged.mean() < 0.02  # under FineConfig.isolated_share: no points left out
    assert not isolated_outliers(on_ellipsoid(2500, 9), shrunk, faces, np.inf).any()


def test_later_rounds_find_the_moved_points_the_first_round_missed(
        mesh_on_ellipsoid, on_ellipsoid, move_points):
    """40 % of the points moved: the least moved hide among each other in the first round."""
    vertices, faces = mesh_on_ellipsoid
    clean = on_ellipsoid(2500, 7)
    noisy, moved = move_points(clean, np.random.default_rng(10), 0.4, 0.05)
    once = isolated_rounds(noisy, vertices, faces, 4.0, 0.02, 1, 100)
    np.testing.assert_array_equal(once, isolated_outliers(noisy, vertices, faces, 4.0))
    thrice = isolated_rounds(noisy, vertices, faces, 4.0, 0.02, 3, 100)
    assert (thrice | ~once).all()  # the first round's points stay left out
    assert thrice[moved].sum() > 1.1 * once[moved].sum()
    assert thrice[~moved].mean() < 0.01
    # a round that keeps too few points, or flags under the share, leaves nothing out
    assert not isolated_rounds(noisy, vertices, faces, 4.0, 0.02, 3, 2400).any()
    assert not isolated_rounds(clean, vertices, faces, 4.0, 0.02, 3, 100).any()


def test_a_floor_on_the_robust_std_flags_only_the_farther_moved_points(
        mesh_on_ellipsoid, on_ellipsoid, move_points):
    """The floor (FineConfig.isolated_dense_floor on dense meshes) raises the bar: what it flags
    is a subset of the unfloored test's, the farthest-moved points stay flagged, and a floor far
    above the moves flags nothing."""
    vertices, faces = mesh_on_ellipsoid
    noisy, moved = move_points(on_ellipsoid(2500, 7), np.random.default_rng(8), 0.2, 0.05)
    plain = isolated_outliers(noisy, vertices, faces, 4.0)
    np.testing.assert_array_equal(plain, isolated_outliers(noisy, vertices, faces, 4.0, floor=0))
    floored = isolated_outliers(noisy, vertices, faces, 4.0, floor=0.004)
    assert (plain | ~floored).all() and floored.sum() < plain.sum()
    far = moved & (np.abs(signed_offsets(noisy, vertices, faces)) > 0.03)
    assert floored[far].mean() > 0.9
    assert not isolated_outliers(noisy, vertices, faces, 4.0, floor=1.0).any()
    assert not isolated_rounds(noisy, vertices, faces, 4.0, 0.02, 3, 100, floor=1.0).any()


def test_one_sided_needs_both_the_share_and_a_significant_split():
    assert one_sided(np.array([1.0] * 46 + [-1.0] * 2), 0.8)  # 96 %: a box's rounded edges
    assert one_sided(-np.array([1.0] * 44 + [-1.0] * 6), 0.8)  # 88 % inside: a bridged hollow
    assert not one_sided(np.array([1.0] * 31 + [-1.0] * 17), 0.8)  # 65 %: moved points
    assert not one_sided(np.array([1.0] * 8 + [-1.0] * 2), 0.8)  # 80 % of 10: chance
    assert not one_sided(np.ones(48), 1.0)  # the check off
    assert not one_sided(np.zeros(0), 0.8)


def test_points_a_mesh_cuts_off_all_on_one_side_are_not_left_out(
        mesh_on_ellipsoid, on_ellipsoid, move_points):
    """A belt of the mesh pulled 3 % in, as a mesh rounds a box's edge: the clean points over it
    stand off alone, all outside; the side check keeps them, yet still finds moved points."""
    vertices, faces = mesh_on_ellipsoid
    belt = vertices.copy()
    belt[np.abs(vertices[:, 0]) < 0.03] *= 0.97
    clean = on_ellipsoid(2500, 7)
    flagged = isolated_outliers(clean, belt, faces, 4.0)
    assert flagged.mean() > 0.01
    assert (signed_offsets(clean[flagged], belt, faces) > 0).all()
    unchecked = isolated_rounds(clean, belt, faces, 4.0, 0.01, 3, 100)
    np.testing.assert_array_equal(unchecked & flagged, flagged)
    assert not isolated_rounds(clean, belt, faces, 4.0, 0.01, 3, 100, max_side_share=0.8).any()
    noisy, moved = move_points(clean, np.random.default_rng(8), 0.2, 0.05)
    checked = isolated_rounds(noisy, vertices, faces, 4.0, 0.02, 3, 100, max_side_share=0.8)
    np.testing.assert_array_equal(checked, isolated_rounds(noisy, vertices, faces, 4.0, 0.02, 3,
                                                           100))
    assert checked[moved].mean() > 0.5 and checked[~moved].mean() < 0.01
