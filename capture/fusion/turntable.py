"""Turntable geometry: the disc plane, the object's footprint above it, the rotation axis.

Everything here works in one common frame (the first camera's coordinates). The plane's
normal points up, to the side of the camera, so heights above the disc are positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from capture.errors import FusionError


@dataclass(frozen=True)
class Plane:
    """The disc plane ``normal . p + offset = 0``; ``normal``: (3,) unit, pointing up."""

    normal: np.ndarray
    offset: float
    noise: float
    """RMS distance of the plane's inliers to it (m): the sensor noise at the disc."""

    def heights(self, points: np.ndarray) -> np.ndarray:
        """points: (N, 3) -> (N,) float64 signed heights above the plane."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        """Two orthonormal (3,) directions spanning the plane."""
        n = self.normal
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(n, helper)
        u /= np.linalg.norm(u)
        return u, np.cross(n, u)

    def origin(self) -> np.ndarray:
        """(3,) the point of the plane nearest to the common frame's origin."""
        return -self.offset * self.normal

    def to_2d(self, points: np.ndarray) -> np.ndarray:
        """points: (N, 3) -> (N, 2) float64 coordinates along :meth:`basis` from :meth:`origin`."""
        u, v = self.basis()
        rel = np.asarray(points, dtype=np.float64) - self.origin()
        return np.stack([rel @ u, rel @ v], axis=1)

    def from_2d(self, coords: np.ndarray) -> np.ndarray:
        """coords: (2,) in-plane coordinates -> (3,) point on the plane."""
        u, v = self.basis()
        return self.origin() + coords[0] * u + coords[1] * v


def fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (unit normal (3,), offset) through (N >= 3, 3) points."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre, full_matrices=False)
    normal = vt[2]
    return normal, -float(normal @ centre)


def fit_plane(
    points: np.ndarray, distance: float, iterations: int, viewpoint: np.ndarray
) -> tuple[Plane, np.ndarray]:
    """The dominant plane of a view: RANSAC (Open3D ``segment_plane``), then least squares.

    Args:
        points: (N, 3) float points of one view, ideally voxel-downsampled.
        distance: RANSAC inlier distance (m).
        iterations: RANSAC iterations.
        viewpoint: (3,) camera centre; the normal is turned to point towards it.

    Returns:
        The plane and an (N,) bool inlier mask of ``points``.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        raise FusionError(f"only {len(pts)} valid points in the first view: cannot find the disc")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    model, idx = pcd.segment_plane(
        distance_threshold=float(distance), ransac_n=3, num_iterations=int(iterations)
    )
    normal = np.asarray(model[:3], dtype=np.float64)
    scale = float(np.linalg.norm(normal))
    if len(idx) < 3 or scale == 0:
        raise FusionError("no plane found in the first view: is the turntable visible?")
    normal, offset = normal / scale, float(model[3]) / scale
    # RANSAC's plane comes from 3 points: refit to its inliers, twice, for a stable estimate.
    for _ in range(2):
        inliers = np.abs(pts @ normal + offset) < distance
        if inliers.sum() < 3:
            break
        normal, offset = fit_plane_lsq(pts[inliers])
    inliers = np.abs(pts @ normal + offset) < distance
    if float(np.asarray(viewpoint) @ normal) + offset < 0:
        normal, offset = -normal, -offset
    resid = pts[inliers] @ normal + offset
    noise = float(np.sqrt(np.mean(resid**2))) if len(resid) else 0.0
    return Plane(normal=normal, offset=offset, noise=noise), inliers


def footprint_component(
    coords: np.ndarray,
    cell: float,
    min_count: int,
    hint: np.ndarray | None = None,
) -> np.ndarray:
    """The connected blob of a view's footprint on the disc plane that is the object.

    coords: (N, 2) in-plane coordinates of the points above the plane. Cells of ``cell`` metres
    with at least ``min_count`` points are occupied; 8-connected blobs are labelled; the blob that
    comes nearest to ``hint`` (2,) wins, or the one with most points when ``hint`` is None.
    Returns an (N,) bool mask of the points in that blob (all False when nothing is occupied).
    """
    if len(coords) == 0:
        return np.zeros(0, dtype=bool)
    point_label, labels, lo = footprint_labels(coords, cell, min_count)
    n = int(labels.max())
    if n == 0:
        return np.zeros(len(coords), dtype=bool)
    if hint is None:
        sizes = np.bincount(point_label, minlength=n + 1)
        sizes[0] = 0
        best = int(np.argmax(sizes))
    else:
        ii, jj = np.nonzero(labels)
        centres = (np.stack([ii, jj], axis=1) + 0.5) * cell + lo
        d = np.linalg.norm(centres - np.asarray(hint)[None, :], axis=1)
        best = int(labels[ii[np.argmin(d)], jj[np.argmin(d)]])
    return point_label == best


def footprint_labels(
    coords: np.ndarray, cell: float, min_count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """8-connected blobs of occupied footprint cells.

    coords: (N >= 1, 2) in-plane coordinates; a cell of ``cell`` metres is occupied with
    :func:`occupied_count` points. Returns each point's blob label (N,) (0: its cell is not
    occupied), the (I, J) label grid and the grid's lower corner (2,).
    """
    from scipy import ndimage

    lo = coords.min(axis=0)
    ij = np.floor((coords - lo) / cell).astype(np.int64)
    shape = tuple(int(s) for s in ij.max(axis=0) + 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    counts = np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape)
    labels, _ = ndimage.label(counts >= occupied_count(counts, min_count),
                              structure=np.ones((3, 3), dtype=int))  # fmt: skip
    return labels.reshape(-1)[flat], labels, lo


def occupied_count(counts: np.ndarray, min_count: int) -> int:
    """Points a footprint cell needs to count as occupied: ``min_count``, or fewer when the
    view is so sparse (a small image) that a typical occupied cell holds less than twice it."""
    occupied = counts[counts > 0]
    if len(occupied) == 0:
        return min_count
    return int(min(min_count, max(1, int(np.median(occupied)) // 2)))


def fit_circle(coords: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through (N >= 3, 2) points: (centre (2,), radius, RMS residual)."""
    a = np.column_stack([coords, np.ones(len(coords))])
    b = -(coords**2).sum(axis=1)
    (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = np.array([-d / 2.0, -e / 2.0])
    radius = float(np.sqrt(max(centre @ centre - f, 0.0)))
    resid = np.linalg.norm(coords - centre, axis=1) - radius
    return centre, radius, float(np.sqrt(np.mean(resid**2)))


def disc_circle(coords: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """The disc's rim from the in-plane coordinates (N, 2) of the plane's inliers.

    The object hides part of the disc, but only inside the rim: the convex hull's corners stay
    on the rim, so a circle fitted to them (dropping corners off by more than 3 MADs, as where
    something else in the plane sticks out) finds the disc centre, which the turntable axis
    pierces. Returns (centre (2,), radius, RMS residual) or None with too few corners.
    """
    from scipy.spatial import ConvexHull, QhullError

    if len(coords) < 10:
        return None
    try:
        corners = coords[ConvexHull(coords).vertices]
    except QhullError:
        return None
    if len(corners) < 6:
        return None
    fit = fit_circle(corners)
    for _ in range(2):
        resid = np.abs(np.linalg.norm(corners - fit[0], axis=1) - fit[1])
        keep = resid <= 3.0 * float(np.median(resid)) + 1e-4
        if keep.sum() < 6:
            return None
        corners = corners[keep]
        fit = fit_circle(corners)
    return fit


def rotation_about_axis(point: np.ndarray, direction: np.ndarray, deg: float) -> np.ndarray:
    """(4, 4) rigid transform turning space by ``deg`` (right-handed) about a line.

    point: (3,) a point of the line; direction: (3,) its direction (normalised here).
    """
    k = np.asarray(direction, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = math.radians(deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * (kx @ kx)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = np.asarray(point) - rot @ np.asarray(point)
    return out


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector ``a`` (3,) to unit vector ``b`` (3,)."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, helper)
        return rotation_about_axis(np.zeros(3), axis, 180.0)[:3, :3]
    return rotation_about_axis(np.zeros(3), axis, math.degrees(math.atan2(s, c)))[:3, :3]


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle (degrees, >= 0) of a (3, 3) rotation matrix."""
    c = (float(np.trace(rotation[:3, :3])) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def signed_turn_deg(transform: np.ndarray, axis: np.ndarray) -> float:
    """Turn (degrees) of a (4, 4) transform about ``axis`` (3,), right-handed, in (-180, 180]."""
    r = transform[:3, :3]
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    s = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) @ k
    c = (float(np.trace(r)) - 1.0) / 2.0
    return math.degrees(math.atan2(s, c))


def axis_direction(
    transforms: list[np.ndarray],
    normal: np.ndarray,
    weights: list[float] | None = None,
    min_turn_deg: float = 10.0,
    max_tilt_deg: float = 5.0,
) -> np.ndarray | None:
    """The turntable axis's direction from the rotations of registered views.

    Each (4, 4) motion turning at least ``min_turn_deg`` names its own rotation axis; their
    weighted mean (weights x sin(turn): larger turns pin the axis better), turned to agree
    with ``normal`` (3,), is the axis. Returns (3,) unit, or None when no motion turns enough
    or the mean leans more than ``max_tilt_deg`` off ``normal``.
    """
    total = np.zeros(3)
    for k, t in enumerate(transforms):
        r = np.asarray(t)[:3, :3]
        w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
        length = float(np.linalg.norm(w))  # 2 sin(turn)
        if length < 1e-9 or rotation_angle_deg(r) < min_turn_deg:
            continue
        axis = w / length
        if axis @ normal < 0:
            axis = -axis
        weight = (1.0 if weights is None else float(weights[k])) * min(length / 2.0, 1.0)
        total += weight * axis
    if not np.linalg.norm(total) > 0:
        return None
    axis = total / np.linalg.norm(total)
    if math.degrees(math.acos(min(1.0, float(axis @ normal)))) > max_tilt_deg:
        return None
    return axis


def tilted(plane: Plane, normal: np.ndarray, pivot: np.ndarray) -> Plane:
    """``plane`` turned to a new unit ``normal`` (3,) through ``pivot`` (3,)."""
    n = np.asarray(normal, dtype=np.float64)
    return Plane(normal=n, offset=-float(n @ pivot), noise=plane.noise)


def axis_from_motions(
    transforms: list[np.ndarray],
    plane: Plane,
    weights: list[float] | None = None,
    min_turn_deg: float = 2.0,
) -> np.ndarray | None:
    """The point where the turntable axis pierces the plane, from rigid motions about it.

    A turn about the axis through ``c`` is ``x -> R x + (I - R) c``; with ``c`` on the plane,
    each (4, 4) motion gives three linear equations in its two in-plane coordinates, solved by
    least squares (robustly re-weighted once). Motions turning less than ``min_turn_deg`` carry
    no information and are skipped. Returns (3,) or None when no motion turns enough.
    """
    u, v = plane.basis()
    o = plane.origin()
    rows, rhs, wts = [], [], []
    for k, t in enumerate(transforms):
        if rotation_angle_deg(t) < min_turn_deg:
            continue
        a = np.eye(3) - t[:3, :3]
        rows.append(np.stack([a @ u, a @ v], axis=1))
        rhs.append(t[:3, 3] - a @ o)
        wts.append(1.0 if weights is None else float(weights[k]))
    if not rows:
        return None
    a_mat = np.stack(rows)  # (K, 3, 2)
    b_vec = np.stack(rhs)  # (K, 3)
    w = np.asarray(wts, dtype=np.float64)
    ab = None
    for _ in range(2):
        sw = np.sqrt(np.repeat(w, 3))
        ab, *_ = np.linalg.lstsq(a_mat.reshape(-1, 2) * sw[:, None], b_vec.reshape(-1) * sw, None)
        resid = np.linalg.norm(a_mat @ ab - b_vec, axis=1)
        scale = 3.0 * float(np.median(resid)) + 1e-6
        w = w * (resid < scale)
        if w.sum() == 0:
            break
    assert ab is not None  # the loop above ran
    return plane.from_2d(ab)


def output_transform(
    plane: Plane, axis_point: np.ndarray, camera_x: np.ndarray, turn_deg: float = 0.0
) -> np.ndarray:
    """(4, 4) from the common frame to the turntable frame.

    Origin where the axis meets the disc, +z the plane normal (up), +x the camera's x axis laid
    flat on the disc, then turned by ``-turn_deg`` about z, so that at turntable angle
    ``turn_deg`` the result is the frame of the turntable at angle 0.
    """
    z = plane.normal
    x = np.asarray(camera_x, dtype=np.float64)
    x = x - (x @ z) * z
    if np.linalg.norm(x) < 1e-6:  # camera looking straight down its x along the normal
        x, _ = plane.basis()
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ np.asarray(axis_point, dtype=np.float64)
    return rotation_about_axis(np.zeros(3), np.array([0.0, 0.0, 1.0]), -turn_deg) @ out
