"""Fixtures shared by the test folders."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest


def _holed_cube(per_side: int, half: float, hole: float) -> np.ndarray:
    """(N, 3) a grid of ``per_side`` x ``per_side`` points on each face of the cube
    [-half, half]^3, none on the bottom face (z = -half) where |x|, |y| < ``hole``: the contact
    patch of a turntable scan."""
    g = ((np.arange(per_side) + 0.5) / per_side * 2 - 1) * half
    a, b = (x.ravel() for x in np.meshgrid(g, g))
    p = np.concatenate([np.insert(np.c_[a, b], axis, side, axis=1)
                        for axis in range(3) for side in (-half, half)])
    return p[~((p[:, 2] == -half) & (np.abs(p[:, :2]).max(axis=1) < hole))]


@pytest.fixture
def holed_cube() -> Callable[[int, float, float], np.ndarray]:
    """``holed_cube(per_side, half, hole)``: a cube's face grids with a hole in the bottom."""
    return _holed_cube


def _move_points(points: np.ndarray, rng: np.random.Generator, share: float,
                 amplitude: float) -> tuple[np.ndarray, np.ndarray]:
    """A copy of ``points`` (N, 3) with ``share`` of them moved by U[-amplitude, amplitude] per
    coordinate (the paper's noise model), and the (N,) bool mask of the moved ones."""
    noisy = points.copy()
    moved = np.zeros(len(points), bool)
    moved[rng.choice(len(points), int(share * len(points)), replace=False)] = True
    noisy[moved] += rng.uniform(-amplitude, amplitude, (int(moved.sum()), 3))
    return noisy, moved


@pytest.fixture
def move_points() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    """``move_points(points, rng, share, amplitude)``: noisy copy and the moved-point mask."""
    return _move_points


@dataclass(frozen=True)
class Ellipsoid:
    """The ellipsoid of semi-axes ``axes`` about the origin that several tests fit meshes to."""

    axes: np.ndarray

    def points(self, draws: np.ndarray) -> np.ndarray:
        """Normal ``draws`` (N, 3) made unit and scaled by the axes: (N, 3) on the ellipsoid."""
        return draws / np.linalg.norm(draws, axis=1, keepdims=True) * self.axes

    def radial(self, directions: np.ndarray) -> np.ndarray:
        """Unit ``directions`` (V, 3) moved along themselves onto the ellipsoid: a reference
        sphere's vertices laid on it, the same triangles."""
        return directions / np.sqrt(((directions / self.axes) ** 2).sum(axis=1))[:, None]


@pytest.fixture(scope="session")
def ellipsoid() -> Ellipsoid:
    """The ellipsoid of semi-axes 0.9, 0.6, 0.45."""
    return Ellipsoid(np.array([0.9, 0.6, 0.45]))
