"""The one frame type every source yields: depth in metres plus what is known about the view."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics for an image of ``width`` x ``height`` pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    """Distortion model name (ROS names: "plumb_bob", "brown_conrady", ...); "none" if none."""
    distortion: tuple[float, ...] = ()
    """Distortion coefficients in the model's order; empty when the image is undistorted."""

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera for an image resampled to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )


@dataclass(frozen=True)
class DepthFrame:
    """One depth image with its camera model.

    ``depth``: (H, W) float32 metres; NaN or 0 marks an invalid pixel.
    ``color``: optional (H, W, 3) uint8 RGB, registered to the depth image.
    ``turntable_deg``: the turntable angle when the rig knows it.
    ``pose``: optional (4, 4) camera-to-world transform (e.g. from a phone's odometry).
    """

    depth: np.ndarray
    intrinsics: Intrinsics
    timestamp: float
    """Seconds since the start of the recording (or since the epoch; only differences matter)."""
    index: int = 0
    color: np.ndarray | None = None
    turntable_deg: float | None = None
    pose: np.ndarray | None = None
    meta: dict[str, object] = field(default_factory=dict)
    """Source-specific extras (topic names, raw depth unit, ...); never needed by fusion."""

    @property
    def valid_mask(self) -> np.ndarray:
        """(H, W) bool: pixels with a finite, positive depth."""
        d = self.depth
        return np.isfinite(d) & (d > 0)
