"""Hole fill: flat gaps with no points are spanned by the harmonic interpolation of their rim."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from img_core.api import hold_back_fill, keep_final_fill
from img_core.errors import InputError
from img_core.geometry.cloud import point_spacing
from img_core.geometry.holes import HoleConfig, fill_holes, flatness, harmonic_fill
from img_core.geometry.intersections import self_intersections
from img_core.geometry.metrics import point_to_mesh
from img_core.reference import geodesic_icosphere

HOLE = 0.7  # the bottom face has no points where |x|, |y| < HOLE (a turntable's contact patch)


def cube_mesh(frequency: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere pushed onto the cube [-1, 1]^3 (each vertex scaled to max |coordinate| 1)."""
    v, f = geodesic_icosphere(frequency)
    return v / np.abs(v).max(axis=1, keepdims=True), f


def dented(v: np.ndarray) -> np.ndarray:
    """The bottom face pushed into the cube inside the hole (from 0.15 inside its edge, so that
    the rim stays flat), deepest (0.22) at its centre."""
    out = v.copy()
    m = np.abs(v[:, :2]).max(axis=1)
    depth = 0.4 * np.clip(HOLE - 0.15 - m, 0.0, None)
    bottom = np.isclose(v[:, 2], -1.0)
    out[bottom, 2] += depth[bottom]
    return out


def test_harmonic_fill_spans_a_planar_rim_with_a_plane():
    v, f = cube_mesh()
    free = np.isclose(v[:, 2], -1.0) & (np.abs(v[:, :2]).max(axis=1) < 0.6)
    out = harmonic_fill(v + free[:, None] * [0.0, 0.0, 0.3], f, free)
    assert free.sum() > 20
    np.testing.assert_allclose(out[free, 2], -1.0, atol=1e-9)
    np.testing.assert_array_equal(out[~free], v[~free])
    assert np.abs(out[free, :2]).max() < 1.0  # the filled vertices stay inside the rim


def test_a_dented_turntable_hole_is_filled_flat_and_the_rest_is_untouched(holed_cube):
    v, f = cube_mesh()
    points = holed_cube(24, 1.0, HOLE)
    mesh = dented(v)
    res = fill_holes(mesh, f, points, point_spacing(points), HoleConfig())
    assert res.holes == 1
    assert res.filled.size > 50
    moved = np.zeros(len(v), bool)
    moved[res.filled] = True
    np.testing.assert_array_equal(res.vertices[~moved], mesh[~moved])
    g = np.linspace(-0.6, 0.6, 13)
    grid = np.stack([*np.meshgrid(g, g), -np.ones((13, 13))], axis=-1).reshape(-1, 3)
    before = point_to_mesh(grid, mesh, f)
    after = point_to_mesh(grid, res.vertices, f)
    assert before.max() > 0.15
    assert after.max() < 1e-6  # the bottom face is flat again


def test_a_missing_cap_is_left_alone_but_filled_when_the_mesh_dents_into_it():
    v, f = geodesic_icosphere(10)
    d, _ = geodesic_icosphere(30)
    points = d[d[:, 2] > -0.5]  # the cap below z = -0.5 is missing: its rim is a flat circle
    spacing = point_spacing(points)
    res = fill_holes(v, f, points, spacing, HoleConfig())  # the mesh bulges out of the rim
    assert res.holes == 0 and res.filled.size == 0
    np.testing.assert_array_equal(res.vertices, v)
    cap = v[:, 2] < -0.5
    inward = v.copy()
    inward[cap, 2] = -1.0 - inward[cap, 2]  # the cap mirrored into the sphere: a dent
    res = fill_holes(inward, f, points, spacing, HoleConfig())
    assert res.holes == 1
    in_cap = res.filled[cap[res.filled]]
    assert in_cap.size == cap.sum()  # the whole dent
    np.testing.assert_allclose(res.vertices[in_cap, 2], -0.5, atol=0.1)  # near the rim's plane
    # Besides the dent, only a few vertices on its rim, with no point within free_radius.
    rim = res.filled[~cap[res.filled]]
    assert rim.size <= 8 and np.all(np.abs(v[rim, 2] + 0.5) < 0.02)
    # With free_radius at the support radius only unsupported vertices are filled in, and the
    # rim holds them on its plane.
    tight = fill_holes(inward, f, points, spacing, HoleConfig(free_radius=1.5))
    assert tight.filled.size > 20 and np.isin(tight.filled, np.flatnonzero(cap)).all()
    np.testing.assert_allclose(tight.vertices[tight.filled, 2], -0.5, atol=0.05)
    strict = fill_holes(inward, f, points, spacing, HoleConfig(flatness=0.01))
    assert strict.holes == 0  # a rim made of a coarse mesh's vertices is not flat to 1 %


def test_flatness_and_the_fill_options(holed_cube):
    rng = np.random.default_rng(2)
    plane = np.c_[rng.uniform(-1, 1, (50, 2)), np.zeros(50)]
    assert flatness(plane) < 1e-12
    assert flatness(rng.normal(size=(500, 3))) > 0.8
    v, f = cube_mesh(8)
    points = holed_cube(16, 1.0, HOLE)
    mesh = dented(v)
    off = fill_holes(mesh, f, points, point_spacing(points), replace(HoleConfig(), enabled=False))
    np.testing.assert_array_equal(off.vertices, mesh)
    assert off.filled.size == 0
    with pytest.raises(InputError, match="free_radius"):
        fill_holes(mesh, f, points, point_spacing(points), HoleConfig(free_radius=-1.0))
    far = fill_holes(mesh, f, points + 100.0, point_spacing(points), HoleConfig())
    np.testing.assert_array_equal(far.vertices, mesh)  # nothing supported: nothing to fill from
    with pytest.raises(InputError, match="support"):
        fill_holes(mesh, f, points, 0.1, HoleConfig(support=0.0))
    with pytest.raises(InputError, match="one entry per vertex"):
        harmonic_fill(mesh, f, np.zeros(3, bool))


def test_the_last_fill_stays_unless_it_tangles_beyond_the_steps_input_and_output():
    asked = []

    def start(n):
        return lambda: asked.append(n) or n

    assert keep_final_fill(5, 5, start(0)) and not asked  # adds none: no need to count the input
    assert keep_final_fill(406, 403, start(413))  # iPhone scan after fine, 36,002 V, seed 3
    assert not keep_final_fill(77, 75, start(70))
    assert not keep_final_fill(1, 0, start(0))  # global as the last step starts from the sphere
    assert asked == [413, 70, 0]


def test_a_last_fill_that_tangles_is_held_back_only_where_it_does():
    v, f = geodesic_icosphere(8)
    # A "fill" that flattens the cap z > 0.8 onto its plane and pushes one equator vertex
    # through the sphere's far side: only the second move tangles the mesh.
    filled = v.copy()
    cap = v[:, 2] > 0.8
    filled[cap, 2] = 0.8
    poke = int(np.argmax(v[:, 0] - np.abs(v[:, 2])))
    filled[poke] = [-1.5, 0.0, 0.0]
    assert self_intersections(v, f) == 0 and self_intersections(filled, f) > 0
    guarded, kept, count = hold_back_fill(v, filled, f)
    assert count == self_intersections(guarded, f) == 0
    np.testing.assert_array_equal(guarded[cap], filled[cap])  # the flat cap stays
    assert np.linalg.norm(guarded[poke] - v[poke]) <= 0.5 * np.linalg.norm(filled[poke] - v[poke])
    assert kept >= cap.sum()
