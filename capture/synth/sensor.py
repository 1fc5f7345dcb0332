"""A depth-sensor model: turns ideal ray-cast depth into what a stereo/ToF camera records.

Effects, in the order applied: range limits, grazing-angle dropouts, flying pixels at
silhouettes, depth-dependent Gaussian noise (sigma = sigma0 + k z^2), random dropouts and
quantisation to the depth unit. All randomness comes from the ``rng`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture.errors import CaptureError


@dataclass(frozen=True)
class SensorModel:
    """Noise and failure modes of the simulated depth camera (defaults: a D435-like camera)."""

    depth_unit: float = 0.001
    """Metres per raw depth count (RealSense: 0.001, or 0.0001 in high-accuracy mode)."""
    min_range: float = 0.1
    """Nearer surfaces read as invalid (m)."""
    max_range: float = 1.5
    """Farther surfaces read as invalid (m)."""
    noise_sigma0: float = 0.0002
    """Depth noise at zero range (m)."""
    noise_k: float = 0.004
    """Growth of the noise with depth: sigma = sigma0 + k * z^2 (1/m); 0.004 gives 1 mm at 0.5 m."""
    max_incidence_deg: float = 80.0
    """Pixels whose surface is seen more obliquely than this (angle to the normal) are invalid."""
    flying_prob: float = 0.3
    """Chance that a pixel just outside a silhouette gets a depth between fore- and background."""
    flying_edge: float = 0.02
    """Depth jump between neighbours that makes a silhouette (m)."""
    flying_spread: float = 0.05
    """How far behind the foreground a flying pixel may float when the background is empty (m)."""
    dropout_prob: float = 0.01
    """Probability that any valid pixel is lost at random."""

    @classmethod
    def ideal(cls, depth_unit: float = 0.0001) -> SensorModel:
        """No noise, no flying pixels, no dropouts: only range, grazing cut-off and quantisation."""
        return cls(
            depth_unit=depth_unit,
            noise_sigma0=0.0,
            noise_k=0.0,
            max_incidence_deg=89.9,
            flying_prob=0.0,
            dropout_prob=0.0,
        )


def check_sensor(model: SensorModel) -> None:
    """Raise :class:`CaptureError` when a sensor setting cannot make sense."""
    if not 0 < model.depth_unit <= 0.01:
        raise CaptureError(f"sensor depth_unit must be in (0, 0.01] m, got {model.depth_unit}")
    if not 0 <= model.min_range < model.max_range:
        raise CaptureError(
            f"sensor range must satisfy 0 <= min_range < max_range, got "
            f"{model.min_range}..{model.max_range}"
        )
    if model.max_range / model.depth_unit > 65535:
        raise CaptureError(
            f"sensor max_range {model.max_range} m does not fit 16 bits at depth_unit "
            f"{model.depth_unit} m"
        )
    for name in ("flying_prob", "dropout_prob"):
        p = getattr(model, name)
        if not 0 <= p <= 1:
            raise CaptureError(f"sensor {name} must be in [0, 1], got {p}")
    if model.noise_sigma0 < 0 or model.noise_k < 0:
        raise CaptureError("sensor noise_sigma0 and noise_k must be >= 0")


def _flying_pixels(depth: np.ndarray, model: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Give some background-side silhouette pixels a depth between the two surfaces.

    depth: (H, W) float64 metres, inf where nothing was hit. Returns a new array.
    """
    if model.flying_prob <= 0:
        return depth
    h, w = depth.shape
    padded = np.pad(depth, 1, constant_values=np.inf)
    # Nearest neighbour depth over the 8-neighbourhood: the foreground a pixel might bleed from.
    near = np.full_like(depth, np.inf)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy == 1 and dx == 1:
                continue
            near = np.minimum(near, padded[dy : dy + h, dx : dx + w])
    with np.errstate(invalid="ignore"):  # inf - inf where both are empty: not an edge
        edge = np.isfinite(near) & (depth - near > model.flying_edge)
    pick = edge & (rng.random(depth.shape) < model.flying_prob)
    far = np.where(np.isfinite(depth), depth, near + model.flying_spread)
    t = rng.random(depth.shape)
    out = depth.copy()
    out[pick] = near[pick] + t[pick] * (far[pick] - near[pick])
    return out


def apply_sensor(
    depth: np.ndarray,
    cos_incidence: np.ndarray,
    model: SensorModel,
    rng: np.random.Generator,
) -> np.ndarray:
    """Simulate the sensor on an ideal depth image.

    Args:
        depth: (H, W) float metres along the optical axis, inf where no surface was hit.
        cos_incidence: (H, W) float |cos| of the angle between the ray and the surface normal.
        model: the sensor's settings.
        rng: the only source of randomness.

    Returns:
        (H, W) uint16 raw counts (depth / depth_unit), 0 for invalid pixels.
    """
    z = np.asarray(depth, dtype=np.float64)
    grazing = np.asarray(cos_incidence) < np.cos(np.deg2rad(model.max_incidence_deg))
    z = np.where(grazing, np.inf, z)
    z = _flying_pixels(z, model, rng)
    valid = np.isfinite(z)
    sigma = model.noise_sigma0 + model.noise_k * np.where(valid, z, 0.0) ** 2
    if model.noise_sigma0 > 0 or model.noise_k > 0:
        z = z + rng.standard_normal(z.shape) * sigma
    valid &= (z >= model.min_range) & (z <= model.max_range)
    if model.dropout_prob > 0:
        valid &= rng.random(z.shape) >= model.dropout_prob
    counts = np.rint(np.where(valid, z, 0.0) / model.depth_unit)
    return np.clip(counts, 0, 65535).astype(np.uint16)
