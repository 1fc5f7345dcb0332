"""Hole fill: flat gaps with no points are spanned by the harmonic interpolation of their rim."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.fine.blocks import point_spacing
from img_core.holes import HoleConfig, fill_holes, flatness, harmonic_fill
from img_core.metrics import point_to_mesh
from img_core.reference import geodesic_icosphere

HOLE = 0.7  # the bottom face has no points where |x|, |y| < HOLE (a turntable's contact patch)


def cube_mesh(frequency: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere pushed onto the cube [-1, 1]^3 (each vertex scaled to max |coordinate| 1)."""
    v, f = geodesic_icosphere(frequency)
    return v / np.abs(v).max(axis=1, keepdims=True), f


def cube_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform points on the cube's surface, none in the middle of the bottom face."""
    axis = rng.integers(0, 3, n)
    side = rng.choice([-1.0, 1.0], n)
    p = rng.uniform(-1, 1, (n, 3))
    p[np.arange(n), axis] = side
    in_hole = (p[:, 2] == -1.0) & (np.abs(p[:, :2]).max(axis=1) < HOLE)
    return p[~in_hole]


def dented(v: np.ndarray) -> np.ndarray:
    """The bottom face pushed into the cube inside the hole, deepest (0.28) at its centre."""
    out = v.copy()
    m = np.abs(v[:, :2]).max(axis=1)
    bottom = np.isclose(v[:, 2], -1.0) & (m < HOLE)
    out[bottom, 2] += 0.4 * (HOLE - m[bottom])
    return out


def test_harmonic_fill_spans_a_planar_rim_with_a_plane():
    v, f = cube_mesh(8)
    free = np.isclose(v[:, 2], -1.0) & (np.abs(v[:, :2]).max(axis=1) < 0.9)
    out = harmonic_fill(dented(v) + free[:, None] * [0.0, 0.0, 0.3], f, free)
    assert free.sum() > 20
    np.testing.assert_allclose(out[free, 2], -1.0, atol=1e-9)
    np.testing.assert_array_equal(out[~free], dented(v)[~free])
    assert np.abs(out[free, :2]).max() < 1.0  # the filled vertices stay inside the rim


def test_a_dented_turntable_hole_is_filled_flat_and_the_rest_is_untouched():
    rng = np.random.default_rng(0)
    v, f = cube_mesh()
    points = cube_points(3000, rng)
    mesh = dented(v)
    res = fill_holes(mesh, f, points, point_spacing(points), HoleConfig())
    assert res.holes == 1
    assert res.filled.size > 50
    moved = np.zeros(len(v), bool)
    moved[res.filled] = True
    np.testing.assert_array_equal(res.vertices[~moved], mesh[~moved])
    # Truth: the bottom face's grid. The dent was up to 0.28 deep; the fill leaves the sliver of
    # it within ``support`` spacings of the rim, where vertices count as supported.
    g = np.linspace(-0.6, 0.6, 13)
    grid = np.stack([*np.meshgrid(g, g), -np.ones((13, 13))], axis=-1).reshape(-1, 3)
    before = point_to_mesh(grid, mesh, f)
    after = point_to_mesh(grid, res.vertices, f)
    assert before.max() > 0.2
    assert after.max() < 0.25 * before.max()
    assert after.mean() < 0.1 * before.mean()


def test_a_curved_hole_is_left_alone_unless_flatness_allows_it():
    rng = np.random.default_rng(1)
    v, f = geodesic_icosphere(10)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = d[d[:, 2] > -0.3]  # the cap below z = -0.3 is missing: a round hole, not a flat one
    spacing = point_spacing(points)
    res = fill_holes(v, f, points, spacing, HoleConfig())
    assert res.holes == 0 and res.filled.size == 0
    np.testing.assert_array_equal(res.vertices, v)
    loose = fill_holes(v, f, points, spacing, HoleConfig(flatness=1.0))
    assert loose.holes == 1 and loose.filled.size > 20
    # The membrane over the missing cap is flatter than the sphere: it rises towards the rim.
    assert loose.vertices[loose.filled, 2].mean() > v[loose.filled, 2].mean() + 0.1


def test_flatness_and_the_fill_options():
    rng = np.random.default_rng(2)
    plane = np.c_[rng.uniform(-1, 1, (50, 2)), np.zeros(50)]
    assert flatness(plane) < 1e-12
    assert flatness(rng.normal(size=(500, 3))) > 0.8
    v, f = cube_mesh(8)
    points = cube_points(1500, rng)
    mesh = dented(v)
    off = fill_holes(mesh, f, points, point_spacing(points), replace(HoleConfig(), enabled=False))
    np.testing.assert_array_equal(off.vertices, mesh)
    assert off.filled.size == 0
    far = fill_holes(mesh, f, points + 100.0, point_spacing(points), HoleConfig())
    np.testing.assert_array_equal(far.vertices, mesh)  # nothing supported: nothing to fill from
    with pytest.raises(InputError, match="support"):
        fill_holes(mesh, f, points, 0.1, HoleConfig(support=0.0))
    with pytest.raises(InputError, match="one entry per vertex"):
        harmonic_fill(mesh, f, np.zeros(3, bool))
