"""What each camera saw: a small depth image per view, and tests of points against it.

A depth camera sees along rays: where it measured a surface at depth d, the space in front of
d along that ray is empty. A point placed by a candidate registration is *confirmed* by a view
when it lands on that view's measured surface, *contradicted* when it lands in front of it
(the camera would have seen it), and says nothing when it lands behind (hidden) or where the
view measured nothing. Scores built on this cannot be fooled by a small overlap, as a
nearest-neighbour score can: a wrong turn puts points in free space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_TARGET_WIDTH = 160
"""Views are kept at about this width (pixels): enough to tell free space from surface."""


@dataclass(frozen=True)
class DepthView:
    """One view's depth at reduced resolution, with the camera that took it.

    ``depth``: (h, w) float32 metres, 0 where nothing was measured; ``fx, fy, cx, cy``: its
    pinhole model (of the reduced image); ``camera_from_common``: (4, 4) common frame ->
    this view's camera coordinates (OpenCV axes).
    """

    depth: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    camera_from_common: np.ndarray

    def moved(self, transform: np.ndarray) -> DepthView:
        """The same view after its camera moved by ``transform`` (4, 4) in the common frame."""
        return DepthView(self.depth, self.fx, self.fy, self.cx, self.cy,
                         self.camera_from_common @ np.linalg.inv(transform))  # fmt: skip


def reduced_view(depth: np.ndarray, valid: np.ndarray, intrinsics, common_from_camera) -> DepthView:
    """A :class:`DepthView` of a full depth image (H, W) and its (H, W) bool valid mask.

    Every s-th pixel is kept (s so that the width is about 160), its depth the minimum of the
    valid depths of its s x s block: free space is only claimed where the whole block is empty
    in front of the nearest surface seen in it.
    """
    step = max(1, round(intrinsics.width / _TARGET_WIDTH))
    h, w = depth.shape[0] // step, depth.shape[1] // step
    d = np.where(valid, depth, np.inf).astype(np.float32)[: h * step, : w * step]
    d = d.reshape(h, step, w, step).min(axis=(1, 3))
    d[~np.isfinite(d)] = 0.0
    # Pixel (i, j) of the reduced image covers full pixels [j*s, j*s + s): its centre.
    return DepthView(
        depth=d,
        fx=intrinsics.fx / step,
        fy=intrinsics.fy / step,
        cx=(intrinsics.cx - (step - 1) / 2.0) / step,
        cy=(intrinsics.cy - (step - 1) / 2.0) / step,
        camera_from_common=np.linalg.inv(np.asarray(common_from_camera, dtype=np.float64)),
    )


def _observed(view: DepthView, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth of points (..., 3) in the view's camera, and the depth it measured there (0: none)."""
    t = view.camera_from_common.astype(np.float32)
    cam = np.asarray(points, dtype=np.float32) @ t[:3, :3].T + t[:3, 3]
    z = cam[..., 2]
    h, w = view.depth.shape
    ahead = z > 1e-6
    safe = np.where(ahead, z, np.float32(1.0))
    u = np.floor(np.float32(view.fx) * cam[..., 0] / safe + np.float32(view.cx + 0.5))
    v = np.floor(np.float32(view.fy) * cam[..., 1] / safe + np.float32(view.cy + 0.5))
    inside = ahead & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = np.where(inside, v * w + u, 0).astype(np.int64)
    seen = np.where(inside, view.depth.reshape(-1)[flat], np.float32(0.0))
    return z, seen


def agreement(
    view: DepthView, points: np.ndarray, surface: float, free: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which points (..., 3) a view confirms and which it contradicts.

    surface: (m) a point within this of the measured depth is confirmed; free: (m) a point
    more than this in front of it is contradicted. Returns two bool arrays of shape (...).
    """
    z, seen = _observed(view, points)
    measured = seen > 0
    confirmed = measured & (np.abs(z - seen) < surface)
    contradicted = measured & (z < seen - free)
    return confirmed, contradicted


def turn_scores(
    source: np.ndarray,
    target: DepthView,
    centre: np.ndarray,
    axis: np.ndarray,
    angles_deg: np.ndarray,
    surface: float,
    free: float,
) -> np.ndarray:
    """(A,) score of each turn about the axis line laying ``source`` (N, 3) into ``target``.

    The score is the share of points the target confirms minus twice the share it
    contradicts: a turn that puts the object where the target camera saw empty space loses
    however much surface it happens to overlap.
    """
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    rel = np.asarray(source, dtype=np.float64) - centre
    along = rel @ k
    # Rodrigues for every angle at once: (A, N, 3).
    cross = np.cross(k, rel)
    cos, sin = np.cos(a)[:, None, None], np.sin(a)[:, None, None]
    turned = rel * cos + cross * sin + np.outer(along, k)[None] * (1.0 - cos) + centre
    confirmed, contradicted = agreement(target, turned, surface, free)
    return confirmed.mean(axis=1) - 2.0 * contradicted.mean(axis=1)
