"""Local meshes of fine local mapping: elliptic cylinders on R0, coverage, weights, clouds."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.reference import geodesic_icosphere
from img_core.steps.fine.blocks import divide_into_blocks
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.local_meshes import (
    Ellipses,
    build_local_meshes,
    enclosing_ellipses,
    local_faces,
    tangent_basis,
)

AXES = np.array([1.0, 0.7, 0.5])


@pytest.fixture(scope="module")
def ellipsoid_case():
    """Points on an ellipsoid, R0 a 642-vertex icosphere and R2 = R0 pushed onto the ellipsoid."""
    rng = np.random.default_rng(0)
    s, f = geodesic_icosphere(8)
    d = rng.normal(size=(1500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = d * AXES
    r2 = s * AXES
    cfg = FineConfig()
    blocks = divide_into_blocks(points, 0.01, cfg)
    lm = build_local_meshes(points, blocks, s, f, r2, cfg)
    return SimpleNamespace(points=points, s=s, f=f, r2=r2, cfg=cfg, blocks=blocks, lm=lm)


def test_enclosing_ellipse_of_an_ellipse_outline_is_that_ellipse():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    rot = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    outline = np.column_stack([0.3 * np.cos(t), 0.1 * np.sin(t)]) @ rot.T
    inner = 0.5 * outline[::3]
    form = enclosing_ellipses([np.concatenate([outline, inner])], tol=1e-6)[0]
    expected = rot @ np.diag([1 / 0.3**2, 1 / 0.1**2]) @ rot.T
    assert np.allclose(form, expected, rtol=1e-3)


def test_elliptic_radius_is_the_geodesic_angle_over_the_semi_axes():
    s, _ = geodesic_icosphere(8)
    centre = np.array([[0.0, 0.0, 1.0]])
    basis = tangent_basis(centre)
    ell = Ellipses(centre, basis, np.diag([1 / 0.6**2, 1 / 0.3**2])[None])
    r = ell.radius(s)[0]
    front = s[:, 2] > -0.99
    x = s[front] @ basis[0].T  # tangent components, then scaled to the geodesic angle
    ang = np.arccos(s[front, 2])
    norm = np.linalg.norm(x, axis=1)
    geo = x * np.divide(ang, norm, out=np.zeros_like(ang), where=norm > 0)[:, None]
    naive = np.sqrt((geo[:, 0] / 0.6) ** 2 + (geo[:, 1] / 0.3) ** 2)
    assert np.allclose(r[front], naive, atol=1e-9)
    assert np.isinf(r[~front]).all()
    assert ell.radius(centre)[0, 0] == pytest.approx(0.0)  # weight 1 at the centre
    for axis, semi in ((0, 0.6), (1, 0.3)):  # weight 0 on the boundary, both axes
        tip = np.sin(semi) * basis[0, axis] + np.cos(semi) * centre[0]
        assert ell.radius(tip[None])[0, 0] == pytest.approx(1.0)
    assert np.allclose(ell.semi_axes(), [[0.6, 0.3]])


def test_every_vertex_is_covered_and_weights_are_one_minus_radius(ellipsoid_case):
    c = ellipsoid_case
    assert c.lm.count >= 4
    covered = np.bincount(c.lm.vertex_idx, minlength=len(c.s))
    assert (covered >= 1).all()
    assert (np.bincount(c.lm.point_idx, minlength=len(c.points)) >= 1).all()
    radius = c.lm.ellipses.radius(c.s)
    for j in range(c.lm.count):
        v, w = c.lm.vertices(j), c.lm.weights(j)
        r = radius[j, v]
        assert ((w >= 0) & (w <= 1)).all()
        inside = r <= 1
        assert np.allclose(w[inside], 1 - r[inside])
        assert (w[~inside] == 0).all()  # leftover vertices joined the nearest ellipse
        assert set(np.flatnonzero(radius[j] <= 1).tolist()) <= set(v.tolist())


def test_local_clouds_hold_the_points_whose_nearest_vertex_is_in_the_mesh(ellipsoid_case):
    c = ellipsoid_case
    nn_vertex = cKDTree(c.r2).query(c.points)[1]
    nn_point = cKDTree(c.points).query(c.r2)[1]
    for j in range(c.lm.count):
        v = c.lm.vertices(j)
        expected = np.union1d(np.flatnonzero(np.isin(nn_vertex, v)), nn_point[v])
        assert np.array_equal(c.lm.points(j), expected)
        assert len(c.lm.points(j)) >= c.cfg.min_points


def test_each_local_mesh_is_one_cap_with_faces(ellipsoid_case):
    c = ellipsoid_case
    for j in range(c.lm.count):
        lf = local_faces(c.f, c.lm.vertices(j))
        assert len(lf) > 0
        assert lf.max() < len(c.lm.vertices(j))


def test_dropping_small_local_clouds_keeps_coverage(ellipsoid_case):
    c = ellipsoid_case
    strict = FineConfig(min_points=200)
    lm2 = build_local_meshes(c.points, c.blocks, c.s, c.f, c.r2, strict)
    assert lm2.count < c.lm.count
    assert (np.bincount(lm2.vertex_idx, minlength=len(c.s)) >= 1).all()


def test_mismatched_inputs_raise(ellipsoid_case):
    c = ellipsoid_case
    with pytest.raises(InputError, match="same \\(V, 3\\)"):
        build_local_meshes(c.points, c.blocks, c.s, c.f, c.r2[:-1], c.cfg)
    with pytest.raises(InputError, match="blocks were made for"):
        build_local_meshes(c.points[:-1], c.blocks, c.s, c.f, c.r2, c.cfg)
