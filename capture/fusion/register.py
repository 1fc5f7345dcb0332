"""Pairwise registration of turntable views: the turn search, point-to-plane ICP, quality.

Views live in one common frame (the first camera's), each already moved by its initial guess
(identity for a fixed camera, the recorded pose otherwise); registration finds the remaining
motion of each view. Transforms map a view's points to where they belong in the common frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from capture.fusion.config import FusionConfig
from capture.fusion.turntable import Plane, rotation_about_axis, signed_turn_deg
from capture.fusion.visibility import DepthView


@dataclass(frozen=True)
class ViewCloud:
    """One view, reduced to what registration and merging need; all in the common frame.

    ``points``: (N, 3) float64 object points at ``view_voxel`` spacing, for the merge;
    ``sights``: (N, 3) float32 unit directions from each point towards the camera.
    ``reg_points``, ``reg_normals``: (M, 3) float64 a sparser copy (``register_voxel``) with
    normals facing the camera, for registration. ``initial``: (4, 4) the view's camera ->
    common frame initial guess, already applied to all of these.
    """

    position: int
    """Order of the frame among those read (0-based)."""
    index: int
    """The frame's own ``index``."""
    points: np.ndarray
    sights: np.ndarray
    reg_points: np.ndarray
    reg_normals: np.ndarray
    initial: np.ndarray
    turntable_deg: float | None = None
    sight: DepthView | None = None
    """What the camera saw in this view (all of it, not only the object), for visibility tests."""

    def cloud(self):
        """The registration copy as an Open3D legacy point cloud with normals."""
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.reg_points))
        pcd.normals = o3d.utility.Vector3dVector(self.reg_normals)
        return pcd


@dataclass(frozen=True)
class PairResult:
    """ICP of one view pair: ``transform`` (4, 4) maps source points onto the target."""

    transform: np.ndarray
    fitness: float
    rmse: float
    information: np.ndarray
    """(6, 6) information matrix of the alignment, for pose graph edges."""


@dataclass(frozen=True)
class Registration:
    """Where each view goes: ``transforms[k]`` (4, 4) moves view k's points (as stored)."""

    transforms: list[np.ndarray]
    axis_point: np.ndarray | None
    """(3,) where the turntable axis meets the plane, when the motions reveal it."""
    turn_sign: int
    """+1 when positive turntable angles turn counter-clockwise seen from above, -1 if not."""
    figures: dict[str, object] = field(default_factory=dict)
    plane: Plane | None = None
    """The disc plane as registration found it, when it moved it (no disc seen: from motions)."""


def icp_pair(source, target, init: np.ndarray, config: FusionConfig) -> PairResult:
    """Coarse-to-fine point-to-plane ICP (Tukey-robust) of two Open3D clouds with normals."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(max_iteration=config.icp_iterations)
    transform = np.asarray(init, dtype=np.float64)
    for dist in (2.5 * config.icp_distance, config.icp_distance):
        method = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist))
        result = reg.registration_icp(source, target, dist, transform, method, criteria)
        transform = np.asarray(result.transformation)
    info = reg.get_information_matrix_from_point_clouds(
        source, target, config.icp_distance, transform
    )
    return PairResult(transform, float(result.fitness), float(result.inlier_rmse), np.asarray(info))


def pair_at(source, target, transform: np.ndarray, config: FusionConfig) -> PairResult:
    """A :class:`PairResult` for a given ``transform`` (4, 4): its fitness and information."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    res = reg.evaluate_registration(source, target, config.icp_distance, transform)
    info = reg.get_information_matrix_from_point_clouds(
        source, target, config.icp_distance, transform
    )
    return PairResult(np.asarray(transform, dtype=np.float64), float(res.fitness),
                      float(res.inlier_rmse), np.asarray(info))  # fmt: skip


def evaluate_pair(source, target, transform: np.ndarray, distance: float) -> tuple[float, float]:
    """(fitness, inlier RMSE) of ``source`` moved by ``transform`` against ``target``."""
    import open3d as o3d

    res = o3d.pipelines.registration.evaluate_registration(source, target, distance, transform)
    return float(res.fitness), float(res.inlier_rmse)


def scan_turn(
    source: np.ndarray,
    target_tree,
    centre: np.ndarray,
    axis: np.ndarray,
    angles_deg: np.ndarray,
    cap: float,
) -> tuple[float, float]:
    """Best turn about the axis line (centre, axis) that lays ``source`` onto the target.

    source: (M, 3) float64 sample of the source view; target_tree: a scipy cKDTree of the target.
    Each candidate is scored by the mean nearest-neighbour distance, capped at ``cap`` (m).
    Returns (best angle in degrees, its score).
    """
    best, best_score = 0.0, math.inf
    for a in angles_deg:
        t = rotation_about_axis(centre, axis, float(a))
        moved = source @ t[:3, :3].T + t[:3, 3]
        d, _ = target_tree.query(moved, k=1, distance_upper_bound=cap)
        score = float(np.mean(np.minimum(d, cap)))
        if score < best_score:
            best, best_score = float(a), score
    return best, best_score


def sample_rows(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` rows of ``points`` (N, 3), evenly spread over the array (deterministic)."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def turntable_registration(
    views: list[ViewCloud], plane: Plane, centre: np.ndarray, config: FusionConfig
) -> Registration:
    """Register views by their turntable angles; ICP between neighbours only locates the axis.

    The view at angle a is turned by ``sign * (a0 - a)`` about the axis (normal through the
    axis point) to match the first view. ``sign`` comes from the config or, for "auto", from
    which sense ICP agrees with on the first few neighbour pairs.
    """
    from capture.fusion.turntable import axis_from_motions

    n = plane.normal
    clouds = [v.cloud() for v in views]
    angles = [float(v.turntable_deg or 0.0) for v in views]
    pairs = [
        (k - 1, k) for k in range(1, len(views)) if abs(_wrap(angles[k] - angles[k - 1])) > 0.5
    ]
    # Small turns leave the axis poorly determined by their motion (x -> R x + (I - R) c, with
    # I - R small): pairs about ``axis_pair_deg`` apart pin it down better.
    steps = [abs(_wrap(angles[k] - angles[k - 1])) for k in range(1, len(views))]
    gap = round(config.axis_pair_deg / max(float(np.median(steps)), 1e-6)) if steps else 1
    if gap > 1:
        pairs += [
            (k - gap, k)
            for k in range(gap, len(views))
            if 0.5 < abs(_wrap(angles[k] - angles[k - gap])) <= 2 * config.axis_pair_deg
        ]

    def pair_icp(sign: int, target: int, source: int) -> PairResult:
        init = rotation_about_axis(centre, n, sign * _wrap(angles[target] - angles[source]))
        return icp_pair(clouds[source], clouds[target], init, config)

    signs = {"ccw": [1], "cw": [-1], "auto": [1, -1]}[config.turntable_direction]
    results: dict[int, dict[tuple[int, int], PairResult]] = {}
    if len(signs) > 1 and pairs:
        # ICP from either guess may converge to the true turn: the sense whose prediction
        # the converged turns agree with is the turntable's.
        disagreement = {}
        for s in signs:
            results[s] = {p: pair_icp(s, *p) for p in pairs[:3]}
            disagreement[s] = sum(
                abs(_wrap(signed_turn_deg(r.transform, n) - s * _wrap(angles[t] - angles[u])))
                for (t, u), r in results[s].items()
            )
        sign = min(disagreement, key=disagreement.__getitem__)
    else:
        sign = signs[0]
    done = results.get(sign, {})
    motions, weights = [], []
    for p in pairs:
        r = done.get(p) or pair_icp(sign, *p)
        motions.append(r.transform)
        weights.append(r.fitness)
    axis_point = axis_from_motions(motions, plane, weights) if motions else None
    c = centre if axis_point is None else axis_point
    transforms = [rotation_about_axis(c, n, sign * _wrap(angles[0] - a)) for a in angles]
    figures: dict[str, object] = {
        "turntable_pairs": len(pairs),
        "axis_from_icp": axis_point is not None,
    }
    return Registration(transforms, axis_point, sign, figures)


def _wrap(deg: float) -> float:
    """An angle difference in degrees wrapped to (-180, 180]."""
    return -((-deg + 180.0) % 360.0 - 180.0)


def azimuths(transforms: list[np.ndarray], axis: np.ndarray) -> np.ndarray:
    """(N,) float64 turn of each (4, 4) transform about ``axis``, in degrees (-180, 180]."""
    return np.array([signed_turn_deg(t, axis) for t in transforms])
