"""Checks at iMG's entry that a cloud can be meshed at all, each with a message that says why not.

``check_points`` (img_core.geometry.normalize) makes sure of the shape, the count and finite values;
these checks add what the mapping needs beyond that: enough distinct points, a real spread in
three dimensions (a line or a single spot has no surface; a plane is allowed, the sphere is
flattened onto it), and units that the float32 training arithmetic can hold once the cloud is
centred (in float64, before anything is turned into float32).
"""

from __future__ import annotations

import numpy as np

from img_core.errors import InputError
from img_core.geometry.normalize import MIN_POINTS, check_points

MIN_THICKNESS = 1e-4
"""Second spread over the first (principal axes' RMS) below which a cloud counts as a line."""

RADIUS_RANGE = (1e-15, 1e15)
"""Largest distance from the centre that float32 arithmetic on the cloud can hold: squared
distances stay well inside float32's range (1e-38 .. 3e38)."""

MIN_RELATIVE_EXTENT = 1e-9
"""Extent over the distance of the centre from the origin below which float64 (16 digits)
keeps too few digits of the shape after centring."""


def check_spread(points: np.ndarray, min_distinct: int) -> None:
    """Refuse clouds that are a spot, a line or out of float32's reach; ``points`` (N, 3)
    float64 and finite (as :func:`img_core.geometry.normalize.check_points` returns them)."""
    p = np.asarray(points, dtype=np.float64)
    centre = p.mean(axis=0)
    q = p - centre
    radius = float(np.sqrt((q * q).sum(axis=1).max()))
    offset = float(np.abs(centre).max())
    if radius == 0.0:
        raise InputError(f"all {len(p)} points of the cloud coincide: there is no surface")
    if radius < MIN_RELATIVE_EXTENT * offset:
        raise InputError(
            f"the cloud spans {radius:.3g} but lies {offset:.3g} from the origin: too little of "
            "its shape survives in floating point; move it near the origin first")
    low, high = RADIUS_RANGE
    if not low <= radius <= high:
        raise InputError(
            f"the cloud spans {radius:.3g} units from its centre, outside {low:g} .. {high:g} "
            "that float32 arithmetic can hold; give it in other units (metres or millimetres)")
    distinct = len(np.unique(p, axis=0))
    if distinct < min_distinct:
        raise InputError(
            f"point cloud has only {distinct} distinct points (of {len(p)}); iMG needs at "
            f"least {min_distinct}")
    spread = np.sqrt(np.clip(np.linalg.eigvalsh((q / radius).T @ (q / radius) / len(q)),
                             0.0, None))[::-1]
    if spread[1] <= MIN_THICKNESS * spread[0]:
        raise InputError(
            "the cloud's points lie on a line (no spread across it): there is no surface to "
            "mesh; planar and solid clouds are accepted")


def check_cloud(points: np.ndarray, min_points: int = MIN_POINTS) -> np.ndarray:
    """Every check a cloud must pass before iMG runs on it; returns it as (N, 3) float64."""
    p = check_points(points, min_points)
    check_spread(p, min_points)
    return p
