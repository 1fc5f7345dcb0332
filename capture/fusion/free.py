"""Registration that assumes no turntable model: global feature matching, ICP, pose graph.

Two cases need it. With no support plane in view (a range scan of the object alone) there is
no axis to search turns about: neighbouring views are matched by FPFH features and RANSAC
(Open3D's global registration), refined by point-to-plane ICP and closed into a pose graph;
the axis is then read off the motions. And where the object was moved on the disc between
views (real scans: a view re-seated by hand), a pure turn cannot lay that view onto the
others: :func:`release_views` frees such a view to any rigid motion.
"""

from __future__ import annotations

import logging

import numpy as np

from capture.fusion.config import FusionConfig
from capture.fusion.register import PairResult, Registration, ViewCloud, icp_pair
from capture.fusion.turntable import (
    Plane,
    axis_direction,
    axis_from_motions,
    tilted,
)

log = logging.getLogger(__name__)

_FEATURE_RADIUS = 5.0
"""FPFH radius in registration voxels."""
_RANSAC_ITERATIONS = 100000
"""Most RANSAC trials of one global match (it stops early at 0.999 confidence)."""
_NEIGHBOURS = 12
"""Neighbours examined per point when looking for another view's point nearby."""
_POOR_SHARE = 0.6
"""A view whose overlap with the others is below this share of the median view's is poor."""


def _features(cloud, voxel: float):
    import open3d as o3d

    # Open3D's stub lacks the default of ``indices`` (all points), which its binding has.
    return o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=_FEATURE_RADIUS * voxel, max_nn=100)
    )


def global_pair(source, target, config: FusionConfig) -> PairResult:
    """Any rigid motion laying ``source`` onto ``target`` (Open3D clouds with normals).

    FPFH features and RANSAC give a first guess from anywhere, ICP refines it.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = config.register_voxel
    reach = 1.5 * voxel
    found = reg.registration_ransac_based_on_feature_matching(
        source, target, _features(source, voxel), _features(target, voxel), True, reach,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(reach)],
        reg.RANSACConvergenceCriteria(_RANSAC_ITERATIONS, 0.999),
    )  # fmt: skip
    return icp_pair(source, target, np.asarray(found.transformation), config)


def _merged(views: list[ViewCloud], transforms: list[np.ndarray], skip: int):
    """The other views' registration copies placed by ``transforms``, as one Open3D cloud."""
    import open3d as o3d

    pts = [v.reg_points @ t[:3, :3].T + t[:3, 3] for k, (v, t) in
           enumerate(zip(views, transforms)) if k != skip]  # fmt: skip
    nrm = [v.reg_normals @ t[:3, :3].T for k, (v, t) in enumerate(zip(views, transforms))
           if k != skip]  # fmt: skip
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    cloud.normals = o3d.utility.Vector3dVector(np.concatenate(nrm))
    return cloud


def overlaps(views: list[ViewCloud], transforms: list[np.ndarray], distance: float) -> np.ndarray:
    """(N,) share of each view's points within ``distance`` of another view's, as placed.

    One KD-tree over all views; a point overlaps when any of its nearest neighbours within
    ``distance`` belongs to another view.
    """
    from scipy.spatial import cKDTree

    placed = [v.reg_points @ t[:3, :3].T + t[:3, 3] for v, t in zip(views, transforms)]
    labels = np.concatenate([np.full(len(p), k) for k, p in enumerate(placed)])
    pts = np.concatenate(placed)
    k = min(_NEIGHBOURS, len(pts))
    _, nb = cKDTree(pts).query(pts, k=k, distance_upper_bound=distance)
    nb = nb.reshape(len(pts), k)
    found = nb < len(pts)
    other = found & (labels[np.where(found, nb, 0)] != labels[:, None])
    hit = other.any(axis=1)
    return np.array([float(np.mean(hit[labels == j])) if np.any(labels == j) else 0.0
                     for j in range(len(views))])  # fmt: skip


def release_views(
    views: list[ViewCloud], transforms: list[np.ndarray], config: FusionConfig
) -> tuple[list[np.ndarray], list[int], np.ndarray]:
    """Free the views that fit the others poorly to any rigid motion onto the rest.

    A view whose overlap share (:func:`overlaps`) is under 60 % of the median view's is
    matched globally against all other views as placed; the new placement is kept when it
    overlaps clearly better. Returns the transforms, the views moved and every view's
    overlap share under the returned transforms (for :func:`capture.fusion.confidence.assess`).
    """
    transforms = [np.asarray(t, dtype=np.float64).copy() for t in transforms]
    share = overlaps(views, transforms, config.icp_distance)
    typical = float(np.median(share))
    moved: list[int] = []
    for poor in np.flatnonzero(share < _POOR_SHARE * typical):
        k = int(poor)
        target = _merged(views, transforms, k)
        source = views[k].cloud().transform(transforms[k])
        fit = global_pair(source, target, config)
        if fit.fitness > share[k] + 0.1:
            transforms[k] = fit.transform @ transforms[k]
            moved.append(k)
            log.info("view %d re-seated: overlap %.2f -> %.2f", k, share[k], fit.fitness)
    if moved:
        share = overlaps(views, transforms, config.icp_distance)
    return transforms, moved, share


def free_registration(
    views: list[ViewCloud], plane: Plane, config: FusionConfig, progress=None
) -> Registration:
    """Register views with no turntable model, then find the axis from their motions.

    plane: a first guess of the up direction only (no disc was seen). Neighbours are matched
    globally and by ICP, the last view also to the first, and a pose graph spreads the error.
    The turntable axis is the mean rotation axis of the motions (within 60 degrees of the
    guess); the returned ``plane`` is perpendicular to it, under the object's lowest point.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    clouds = [v.cloud() for v in views]
    n_views = len(views)
    odometry = []
    for k in range(1, n_views):
        odometry.append(global_pair(clouds[k], clouds[k - 1], config))
        if progress is not None:
            progress("register", k, n_views - 1)
    graph = reg.PoseGraph()
    pose = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(pose))
    for k, r in enumerate(odometry, start=1):
        pose = pose @ r.transform
        graph.nodes.append(reg.PoseGraphNode(pose))
        graph.edges.append(reg.PoseGraphEdge(k, k - 1, r.transform, r.information, uncertain=False))
    loops = 0
    if n_views > 2:
        close = global_pair(clouds[-1], clouds[0], config)
        if close.fitness >= config.loop_min_fitness:
            graph.edges.append(reg.PoseGraphEdge(n_views - 1, 0, close.transform,
                                                 close.information, uncertain=True))  # fmt: skip
            loops = 1
    if loops:
        option = reg.GlobalOptimizationOption(
            max_correspondence_distance=config.icp_distance, edge_prune_threshold=0.25,
            preference_loop_closure=1.0, reference_node=0,
        )  # fmt: skip
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)  # fmt: skip
    poses = [np.asarray(node.pose) for node in graph.nodes]
    first = np.linalg.inv(poses[0])
    transforms = [first @ p for p in poses]
    motions = [t @ v.initial for t, v in zip(transforms, views)]
    direction = axis_direction(motions, plane.normal, max_tilt_deg=60.0)
    if direction is not None:
        placed = np.concatenate([v.reg_points @ t[:3, :3].T + t[:3, 3]
                                 for v, t in zip(views, transforms)])  # fmt: skip
        low = placed[np.argmin(placed @ direction)]
        plane = tilted(plane, direction, low)
    axis_point = axis_from_motions(motions, plane) if direction is not None else None
    figures = {
        "registration": "free",
        "loop_closures": loops,
        "odometry_fitness_mean": float(np.mean([r.fitness for r in odometry])) if odometry else 0.0,
        "axis_from_motion": direction is not None,
    }
    return Registration(transforms, axis_point, 0, figures, plane)
