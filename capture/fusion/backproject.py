"""Depth image -> camera-frame points (OpenCV axes: x right, y down, z forward), vectorised."""

from __future__ import annotations

import logging

import numpy as np

from capture.errors import FusionError
from capture.frames import Intrinsics

log = logging.getLogger(__name__)

_RADTAN = ("plumb_bob", "brown_conrady", "radtan", "rational_polynomial")


def _check_depth(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise FusionError(f"depth image must be (H, W), got shape {depth.shape}")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise FusionError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but the intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}"
        )
    return depth.astype(np.float32, copy=False)


def valid_depth_mask(
    depth: np.ndarray,
    min_depth: float | None = None,
    max_depth: float | None = None,
    edge_jump: float | None = None,
) -> np.ndarray:
    """(H, W) bool: finite, positive depth inside the range limits and away from depth jumps.

    depth: (H, W) float metres, NaN or 0 invalid. ``edge_jump`` (m) drops a pixel when a valid
    4-neighbour differs by more than that: the flying pixels sensors leave at silhouettes.
    """
    d = np.asarray(depth, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if min_depth is not None:
            ok &= d >= min_depth
        if max_depth is not None:
            ok &= d <= max_depth
    if edge_jump is None or not ok.any():
        return ok
    z = np.where(ok, d, np.nan)
    jump = np.zeros(d.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dy = np.abs(z[1:, :] - z[:-1, :]) > edge_jump  # NaN compares False: no jump to invalid
        dx = np.abs(z[:, 1:] - z[:, :-1]) > edge_jump
    jump[1:, :] |= dy
    jump[:-1, :] |= dy
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    return ok & ~jump


def undistort_normalised(
    x: np.ndarray, y: np.ndarray, model: str, coeffs: tuple[float, ...], iterations: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Map distorted normalised image coordinates to ideal ones (same shapes).

    Radial-tangential models (k1, k2, p1, p2, k3[, k4, k5, k6]) are inverted by fixed-point
    iteration; librealsense's "inverse_brown_conrady" maps distorted to ideal directly.
    """
    c = np.zeros(8)
    c[: min(len(coeffs), 8)] = coeffs[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = c

    def radial(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        r2 = u * u + v * v
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return num / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))

    def tangential(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r2 = u * u + v * v
        return 2 * p1 * u * v + p2 * (r2 + 2 * u * u), p1 * (r2 + 2 * v * v) + 2 * p2 * u * v

    if model == "inverse_brown_conrady":
        f = radial(x, y)
        tx, ty = tangential(x, y)
        return x * f + tx, y * f + ty
    xu, yu = x.copy(), y.copy()
    for _ in range(iterations):
        tx, ty = tangential(xu, yu)
        f = radial(xu, yu)
        xu, yu = (x - tx) / f, (y - ty) / f
    return xu, yu


def pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    """(H, W, 3) float32 ray of each pixel with z = 1: a pixel at depth z is at ``z * ray``.

    Distortion, when the intrinsics carry non-zero coefficients, is undone here.
    """
    u = np.arange(intrinsics.width, dtype=np.float32)
    v = np.arange(intrinsics.height, dtype=np.float32)
    x = np.broadcast_to((u - np.float32(intrinsics.cx)) / np.float32(intrinsics.fx),
                        (intrinsics.height, intrinsics.width))  # fmt: skip
    y = np.broadcast_to(((v - np.float32(intrinsics.cy)) / np.float32(intrinsics.fy))[:, None],
                        (intrinsics.height, intrinsics.width))  # fmt: skip
    coeffs = tuple(float(c) for c in intrinsics.distortion)
    if any(coeffs):
        model = intrinsics.distortion_model.lower()
        if model in _RADTAN or model == "inverse_brown_conrady":
            x, y = undistort_normalised(x.astype(np.float64), y.astype(np.float64), model, coeffs)
        else:
            log.warning("distortion model %r is not supported; treating the image as ideal", model)
    rays = np.empty((intrinsics.height, intrinsics.width, 3), dtype=np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2] = x, y, 1.0
    return rays


def backproject(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    min_depth: float | None = None,
    max_depth: float | None = None,
    edge_jump: float | None = None,
    rays: np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Camera-frame points of the valid pixels of one depth image.

    Args:
        depth: (H, W) float metres along the optical axis; NaN or 0 is invalid.
        intrinsics: the pinhole model of the image (distortion undone when present).
        min_depth, max_depth: range limits (m), None for none.
        edge_jump: see :func:`valid_depth_mask`; None keeps silhouette pixels.
        rays: (H, W, 3) :func:`pixel_rays` of ``intrinsics`` when the caller has them already.
        mask: (H, W) bool pixels to use instead of those :func:`valid_depth_mask` picks.

    Returns:
        (N, 3) float32 points, row-major pixel order.
    """
    d = _check_depth(depth, intrinsics)
    if mask is None:
        mask = valid_depth_mask(d, min_depth, max_depth, edge_jump)
    if rays is None:
        rays = pixel_rays(intrinsics)
    return rays[mask] * d[mask][:, None]


def depth_noise(depth: np.ndarray, valid: np.ndarray, at_depth: float) -> float:
    """1 sigma (m) of single pixels' depth at ``at_depth`` metres, from the image itself.

    Inverse depth is linear across a planar patch, so its second difference along image rows
    is zero there but for noise; a depth error dz shows as dz / z^2. The median absolute
    second difference (6 = 1 + 4 + 1 noise terms) over valid runs of three pixels, scaled
    back by ``at_depth``^2, is the noise of a surface at that depth, with a sensor whose noise
    grows with z^2, as stereo and time-of-flight cameras do. Edges and slopes barely move the
    median. Returns 0 with fewer than 100 runs.
    """
    d = np.asarray(depth, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    run = ok[:, :-2] & ok[:, 1:-1] & ok[:, 2:]
    if run.sum() < 100:
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / d, 0.0)
    second = (inv[:, :-2] - 2.0 * inv[:, 1:-1] + inv[:, 2:])[run]
    return float(1.4826 * np.median(np.abs(second)) / np.sqrt(6.0) * at_depth**2)
