"""Normalisation round trip, input validation and the samplers."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.geometry.normalize import check_points, fit_normalization
from img_core.geometry.sampling import fibonacci_sphere, lloyd_samples
from img_core.reference import geodesic_icosphere


def test_normalisation_round_trip_and_encloses() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [30.0, 10.0, 5.0] + [100.0, -20.0, 3.0]
    norm = fit_normalization(pts)
    q = norm.apply(pts)
    assert np.linalg.norm(q, axis=1).max() == pytest.approx(1.0)
    np.testing.assert_allclose(q.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(norm.invert(q), pts, atol=1e-9)


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((0, 3)), "empty"),
        (np.ones((200, 2)), "shape"),
        (np.full((200, 3), np.nan), "NaN"),
        (np.random.default_rng(0).normal(size=(50, 3)), "at least 100"),
        (np.ones((200, 3)), "zero extent"),
    ],
)
def test_bad_clouds_are_rejected(points: np.ndarray, message: str) -> None:
    with pytest.raises(InputError, match=message):
        check_points(points)


def test_fibonacci_sphere_is_uniform() -> None:
    s = fibonacci_sphere(2000, radius=3.0)
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 3.0)
    np.testing.assert_allclose(s.mean(axis=0), 0.0, atol=0.01)
    counts = np.histogram(s[:, 2], bins=10)[0]  # Archimedes: z is uniform on a sphere
    assert counts.min() >= 0.95 * counts.max()


def test_lloyd_samples_lie_on_mesh_and_spread() -> None:
    v, f = geodesic_icosphere(6)
    rng = np.random.default_rng(1)
    s = lloyd_samples(v, f, 200, rng)
    assert s.shape == (200, 3)
    assert np.abs(np.linalg.norm(s, axis=1) - 1.0).max() < 0.02
    d = np.linalg.norm(s[:, None] - s[None], axis=2) + np.eye(200) * 9
    nearest = d.min(axis=1)
    # Relaxed samples are far more even than random ones: nearest gaps vary little.
    assert nearest.std() / nearest.mean() < 0.35
