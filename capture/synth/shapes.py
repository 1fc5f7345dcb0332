"""Procedural test objects (genus 0, watertight), so recordings need no copied mesh data."""

from __future__ import annotations

import numpy as np


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices, dtype=np.float64), np.asarray(sphere.faces, dtype=np.int64)


def superquadric(
    exponent: float = 4.0, axes: tuple[float, float, float] = (1.0, 0.8, 0.6), subdivisions: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """A rounded box: the unit sphere pushed out to ``|x/a|^p + |y/b|^p + |z/c|^p = 1``.

    Returns vertices (V, 3) float64 and faces (F, 3) int64 (arbitrary units, z up).
    """
    v, f = _icosphere(subdivisions)
    a = np.asarray(axes, dtype=np.float64)
    # Scale each unit direction so it lands on the superquadric surface (star-shaped: genus 0).
    r = np.sum(np.abs(v / a) ** exponent, axis=1) ** (-1.0 / exponent)
    return v * r[:, None], f


def blob(subdivisions: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """A bunny-like blob: a squat body, a head, two ears and a tail, as radial bumps on a sphere.

    Star-shaped about its centre, hence watertight and genus 0. Returns vertices (V, 3) float64
    and faces (F, 3) int64 (arbitrary units, z up).
    """
    v, f = _icosphere(subdivisions)
    # (direction, height, angular width) of each bump.
    bumps = [
        ((0.75, 0.0, 0.66), 0.45, 0.35),  # head
        ((0.45, 0.28, 0.85), 0.75, 0.12),  # ear
        ((0.40, -0.28, 0.87), 0.70, 0.12),  # ear
        ((-1.0, 0.0, 0.1), 0.18, 0.25),  # tail
        ((0.1, 0.0, -1.0), -0.25, 0.9),  # flat-ish base
    ]
    r = np.ones(len(v))
    for direction, height, width in bumps:
        d = np.asarray(direction) / np.linalg.norm(direction)
        angle = np.arccos(np.clip(v @ d, -1.0, 1.0))
        r += height * np.exp(-((angle / width) ** 2))
    out = v * r[:, None]
    out[:, 0] *= 1.25  # a longer body than it is tall
    return out, f
