"""Small looks at the views fusion used, for the preview sheet and the Rerun log.

Nothing here feeds back into fusion: a glimpse is taken from what a view already computed (its
depth image, the object points it kept) and handed out beside the fused cloud.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture.frames import Intrinsics

THUMB_WIDTH = 160
"""Width (pixels) of a glimpse's depth image, at most; the height follows the aspect."""
MAX_POINTS = 4000
"""Registered points kept per view (a regular subsample): enough to see each view's place."""
DEPTH_VIEWS = 4
"""Views whose depth image and object mask are kept, evenly spread over the used views."""


@dataclass(frozen=True)
class ViewGlimpse:
    """One used view, in the fused cloud's output frame.

    ``camera_to_output``: (4, 4) the camera pose registration found. ``points``: (M, 3) float32
    its object points placed by that pose, M <= :data:`MAX_POINTS`. ``depth``: (h, w) float32
    metres (0: invalid), downsampled; ``mask``: (h, w) bool, the pixels whose points fusion kept
    as the object. Both None except for :data:`DEPTH_VIEWS` views.
    """

    position: int
    """Order of the frame among those read (0-based)."""
    index: int
    """The frame's own ``index``."""
    camera_to_output: np.ndarray
    points: np.ndarray
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None


def thumbnail(depth: np.ndarray, intrinsics: Intrinsics, kept: np.ndarray,
              camera_from_common: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A view's depth image downsampled to at most :data:`THUMB_WIDTH` wide, and its object mask.

    depth: (H, W) metres; kept: (N, 3) the object points the view kept, in the common frame;
    camera_from_common: (4, 4) their way back into the camera. Returns ((h, w) float32 depth,
    nearest-sampled, 0 where invalid; (h, w) bool cells hit by a kept point).
    """
    step = max(1, int(np.ceil(depth.shape[1] / THUMB_WIDTH)))
    small = np.nan_to_num(np.asarray(depth[::step, ::step], dtype=np.float32), nan=0.0)
    mask = np.zeros(small.shape, dtype=bool)
    cam = kept @ camera_from_common[:3, :3].T + camera_from_common[:3, 3]
    cam = cam[cam[:, 2] > 1e-6]
    u = (intrinsics.fx * cam[:, 0] / cam[:, 2] + intrinsics.cx) / step
    v = (intrinsics.fy * cam[:, 1] / cam[:, 2] + intrinsics.cy) / step
    col, row = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (col >= 0) & (col < small.shape[1]) & (row >= 0) & (row < small.shape[0])
    mask[row[inside], col[inside]] = True
    # Voxelised points leave gaps between hit cells: close them with one 3x3 dilation, then
    # keep only cells that have depth.
    grown = mask.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            grown |= np.roll(np.roll(mask, dr, axis=0), dc, axis=1)
    return small, grown & (small > 0)


def spread(count: int, keep: int = DEPTH_VIEWS) -> set[int]:
    """Up to ``keep`` positions evenly spread over ``count`` views (first and last included)."""
    if count <= keep:
        return set(range(count))
    return {round(k * (count - 1) / (keep - 1)) for k in range(keep)}


def subsample(points: np.ndarray, limit: int = MAX_POINTS) -> np.ndarray:
    """(M, 3) float32: every k-th row of ``points`` (N, 3) so that M <= ``limit``."""
    step = max(1, int(np.ceil(len(points) / limit)))
    return np.asarray(points[::step], dtype=np.float32)
