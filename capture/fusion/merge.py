"""Merge registered views: multi-view support, outlier removal, farthest-point sampling."""

from __future__ import annotations

import logging

import numpy as np

from capture.fusion.config import FusionConfig

log = logging.getLogger(__name__)


def _views_per_cell(
    points: np.ndarray, labels: np.ndarray, cell: float, shift: float
) -> np.ndarray:
    """(N,) int: how many distinct views put a point into the same cubic cell as point i."""
    ijk = np.floor((points - points.min(axis=0)) / cell + shift).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    n_views = int(labels.max()) + 1
    pairs = np.unique(key * n_views + labels)
    cells, counts = np.unique(pairs // n_views, return_counts=True)
    return counts[np.searchsorted(cells, key)]


def view_support(points: np.ndarray, labels: np.ndarray, radius: float) -> np.ndarray:
    """(N,) int: other views with a point near each point (within about ``radius``).

    points: (N, 3); labels: (N,) int view of each point. Two grids of cell ``radius``, offset
    by half a cell, are counted and the larger count kept, so that surfaces straddling a cell
    boundary are not penalised. Static clutter and stray pixels get support 0: after the views
    are registered they land somewhere different in every view.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    a = _views_per_cell(points, labels, radius, 0.0)
    b = _views_per_cell(points, labels, radius, 0.5)
    return np.maximum(a, b) - 1


def project_to_surface(
    points: np.ndarray, normals: np.ndarray, neighbours: int
) -> tuple[np.ndarray, np.ndarray]:
    """Move each point onto the plane fitted to its neighbourhood: sensor noise off the surface.

    points: (N, 3) float64; normals: (N, 3) float64, only to orient the fitted normals.
    Each point is projected onto the least-squares plane of its ``neighbours`` nearest points
    (itself included). Returns the projected points and the fitted unit normals, both (N, 3).
    """
    from scipy.spatial import cKDTree

    k = min(neighbours, len(points))
    if k < 4:
        return points, normals
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx]  # (N, k, 3)
    centre = nb.mean(axis=1)
    rel = nb - centre[:, None, :]
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", rel, rel))
    fitted = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue
    fitted *= np.where(np.einsum("ni,ni->n", fitted, normals) < 0, -1.0, 1.0)[:, None]
    offset = np.einsum("ni,ni->n", points - centre, fitted)
    return points - offset[:, None] * fitted, fitted


def merge_views(
    points: list[np.ndarray],
    sights: list[np.ndarray],
    config: FusionConfig,
) -> tuple[np.ndarray, np.ndarray | None, dict[str, int]]:
    """One cloud from registered views.

    Args:
        points: per view (N_k, 3) float64 points, already in the output frame.
        sights: per view (N_k, 3) float unit directions from each point to its camera; they
            only orient the normals fitted to the merged surface.
        config: support, voxel, outlier and sampling settings.

    Returns:
        points (M, 3) float64 with M <= ``config.points_target``, normals (M, 3) float64 or
        None, and counts of the points left after each step.
    """
    import open3d as o3d

    labels = np.concatenate([np.full(len(p), k, dtype=np.int64) for k, p in enumerate(points)])
    pts = np.concatenate(points)
    nrm = np.concatenate(sights).astype(np.float64)
    counts = {"merged": len(pts)}
    if config.min_support_views > 0 and len(points) > config.min_support_views:
        keep = view_support(pts, labels, 2.0 * config.view_voxel) >= config.min_support_views
        pts, nrm = pts[keep], nrm[keep]
    counts["supported"] = len(pts)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    pcd = pcd.voxel_down_sample(config.merge_voxel)
    counts["voxelised"] = len(pcd.points)
    if len(pcd.points) > config.outlier_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(config.outlier_neighbors, config.outlier_std)
    counts["inliers"] = len(pcd.points)
    smooth, fitted = project_to_surface(
        np.asarray(pcd.points), np.asarray(pcd.normals), config.surface_neighbors
    )
    if config.smooth_surface:
        pcd.points = o3d.utility.Vector3dVector(smooth)
    pcd.normals = o3d.utility.Vector3dVector(fitted)
    if len(pcd.points) > config.points_target:
        pcd = pcd.farthest_point_down_sample(config.points_target)
    else:
        log.warning(
            "only %d points after merging, fewer than points_target=%d",
            len(pcd.points),
            config.points_target,
        )
    out_pts = np.asarray(pcd.points, dtype=np.float64).copy()
    out_nrm = None
    if config.normals and pcd.has_normals():
        out_nrm = np.asarray(pcd.normals, dtype=np.float64).copy()
        length = np.linalg.norm(out_nrm, axis=1, keepdims=True)
        out_nrm = np.divide(out_nrm, length, out=np.zeros_like(out_nrm), where=length > 0)
    counts["sampled"] = len(out_pts)
    return out_pts, out_nrm, counts
