"""Training inputs: Fibonacci samples on a sphere and Lloyd-relaxed samples on a triangle mesh."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def fibonacci_sphere(n: int, radius: float = 1.0) -> np.ndarray:
    """(n, 3) near-uniform points on the sphere of ``radius`` (golden-angle spiral)."""
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = np.pi * (3.0 - 5.0**0.5) * k
    return radius * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def surface_samples(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """(n, 3) points drawn uniformly by area on the triangles ``faces`` (F, 3) of ``vertices``."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    p = area / total if total > 0 else np.full(len(area), 1.0 / len(area))
    pick = rng.choice(len(faces), size=n, p=p)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def lloyd_samples(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng: np.random.Generator,
    iterations: int = 10,
    oversample: int = 20,
) -> np.ndarray:
    """(n, 3) evenly spread points on a mesh by Lloyd relaxation of a dense area sample.

    The dense sample (``oversample`` * n points) stands in for the surface: each iteration moves
    every seed to the centroid of its Voronoi cell in the dense sample, then snaps it back to the
    nearest dense point so that the seeds stay on the surface.
    """
    if n <= 0:
        return np.zeros((0, 3))
    dense = surface_samples(vertices, faces, max(n * oversample, 64), rng)
    seeds = dense[rng.choice(len(dense), size=n, replace=False)]
    tree_dense = cKDTree(dense)
    for _ in range(iterations):
        _, owner = cKDTree(seeds).query(dense)
        counts = np.bincount(owner, minlength=n)
        sums = np.zeros((n, 3))
        np.add.at(sums, owner, dense)
        moved = counts > 0
        seeds[moved] = sums[moved] / counts[moved, None]
        _, near = tree_dense.query(seeds)
        seeds = dense[near]
    return seeds
