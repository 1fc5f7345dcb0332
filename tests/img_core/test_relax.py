"""Tangential relaxation: the layout evens out towards the rest layout, the surface stays."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.geometry.closest import Surface
from img_core.geometry.intersections import self_intersections
from img_core.geometry.mesh_ops import vertex_normals
from img_core.geometry.relax import relax_tangential
from img_core.reference import geodesic_icosphere
from img_core.steps.coarse_map import CoarseConfig, pass_epochs, relax_iterations


def scattered(v: np.ndarray, f: np.ndarray, amount: float, seed: int = 0) -> np.ndarray:
    """``v`` on the unit sphere moved randomly along the sphere by ``amount`` edge lengths."""
    rng = np.random.default_rng(seed)
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    jitter = rng.normal(size=v.shape) * amount * edge
    jitter -= np.sum(jitter * v, axis=1, keepdims=True) * v
    out = v + jitter
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def test_relaxation_undoes_tangential_scatter_and_keeps_the_surface():
    v, f = geodesic_icosphere(12)
    bunched = scattered(v, f, 0.8)
    assert self_intersections(bunched, f) > 0
    out = relax_tangential(bunched, f, rest=v, iterations=30)
    before = np.linalg.norm(bunched - v, axis=1).mean()
    after = np.linalg.norm(out - v, axis=1).mean()
    assert after < 0.5 * before  # the scatter is smoothed towards the rest layout
    assert self_intersections(out, f) == 0
    # Every vertex lies on the input surface: within float32 of the scattered mesh's triangles.
    on = Surface(bunched, f).closest(out)
    assert np.abs(out - on).max() < 1e-5
    # ... which is a sphere, up to the chords of its (stretched) triangles.
    radius = np.linalg.norm(out, axis=1)
    assert 1 - radius.min() < 0.05 and radius.max() < 1 + 1e-5 and 1 - radius.mean() < 0.01


def test_relaxation_leaves_a_mesh_at_its_rest_layout_in_place():
    v, f = geodesic_icosphere(8)
    bent = v * np.array([1.0, 0.6, 0.3])  # an ellipsoid: a displacement with no scatter in it
    out = relax_tangential(bent, f, rest=bent, iterations=10)
    np.testing.assert_allclose(out, bent, atol=1e-6)


def test_relaxation_moves_only_along_the_surface():
    v, f = geodesic_icosphere(8)
    bunched = scattered(v, f, 0.2, seed=1)
    out = relax_tangential(bunched, f, rest=v, iterations=1, step=0.5)
    n = vertex_normals(bunched, f)
    move = out - bunched
    normal = np.abs(np.sum(move * n, axis=1))
    # One step moves each vertex across the surface; the normal part is only the projection's
    # return onto the triangles (second order in the step).
    assert normal.sum() < 0.1 * np.linalg.norm(move, axis=1).sum()
    assert np.linalg.norm(move, axis=1).max() > 0


def test_relaxation_refuses_bad_options():
    v, f = geodesic_icosphere(4)
    with pytest.raises(InputError, match="step"):
        relax_tangential(v, f, v, 3, step=0.0)
    with pytest.raises(InputError, match="rest"):
        relax_tangential(v, f, v[:-1], 3)
    np.testing.assert_array_equal(relax_tangential(v, f, v, 0), v)


def test_coarse_schedule_scales_with_the_reference_resolution():
    cfg = CoarseConfig()
    assert relax_iterations(cfg, 36_002) == cfg.relax_iterations
    assert relax_iterations(cfg, 2_562) == max(1, round(cfg.relax_iterations * 2_562 / 36_002))
    assert relax_iterations(cfg, 42) == 1
    assert relax_iterations(CoarseConfig(relax_iterations=0), 36_002) == 0
    assert pass_epochs(cfg, 2_562) == (cfg.epochs, 0)  # no second pass by default
    assert pass_epochs(cfg, 36_002) == (2 * cfg.epochs, 0)
    two = CoarseConfig(refine_epochs=60)
    assert pass_epochs(two, 2_562) == (two.epochs, 60)
    assert pass_epochs(two, 36_002) == (2 * two.epochs, 120)
    assert pass_epochs(replace(two, dense_factor=1.0), 36_002) == (two.epochs, 60)
