"""Merge registered views: multi-view support, outlier removal, farthest-point sampling."""

from __future__ import annotations

import logging

import numpy as np

from capture.fusion.config import FusionConfig
from capture.fusion.visibility import DepthView, agreement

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


_VOTERS = 12
"""Views, evenly spread over the scan, that vote on every merged point's free space."""

_SPAN = 6.0
"""Neighbourhood radius wanted, in RMS residuals of the local plane fits."""


def _local_planes(tree, cloud: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
    """Least-squares planes of each query's k nearest cloud points.

    Returns centroids (Q, 3), unit normals (Q, 3), RMS residuals (Q,) and the distance to the
    k-th neighbour (Q,).
    """
    dist, idx = tree.query(queries, k=k)
    nb = cloud[idx]  # (Q, k, 3)
    centre = nb.mean(axis=1)
    rel = nb - centre[:, None, :]
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", rel, rel))
    rms = np.sqrt(np.maximum(vals[:, 0], 0.0) / k)
    return centre, vecs[:, :, 0], rms, dist[:, -1]


def project_to_surface(
    queries: np.ndarray,
    cloud: np.ndarray,
    sights: np.ndarray,
    neighbours: int,
    max_neighbours: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """Move each query point onto the plane fitted to its neighbourhood in ``cloud``.

    queries: (Q, 3) float64, the points to place (e.g. a sample of ``cloud``); cloud: (N, 3)
    float64 the dense noisy surface; sights: (Q, 3) directions that orient the fitted
    normals (towards a camera that saw the point). Each query goes onto the least-squares
    plane of its ``neighbours`` nearest cloud points. When those fits show noise thicker than
    a sixth of the neighbourhood's radius, a plane cannot average it away, so the
    neighbourhood grows (up to ``max_neighbours``) to span six RMS residuals (which
    understate the noise). Returns the moved queries and unit normals, both (Q, 3).
    """
    from scipy.spatial import cKDTree

    k = min(neighbours, len(cloud))
    if k < 4 or len(queries) == 0:
        return queries, sights
    tree = cKDTree(cloud)
    centre, fitted, rms, reach = _local_planes(tree, cloud, queries, k)
    noise, radius = float(np.median(rms)), float(np.median(reach))
    if noise > 0 and _SPAN * noise > radius:
        grown = min(max_neighbours, len(cloud), int(np.ceil(k * (_SPAN * noise / radius) ** 2)))
        if grown > k:
            centre, fitted, _, _ = _local_planes(tree, cloud, queries, grown)
    fitted = fitted * np.where(np.einsum("ni,ni->n", fitted, sights) < 0, -1.0, 1.0)[:, None]
    offset = np.einsum("ni,ni->n", queries - centre, fitted)
    return queries - offset[:, None] * fitted, fitted


def adaptive_support(support: np.ndarray, wanted: int, min_share: float = 0.5) -> int:
    """The support to demand of merged points: ``wanted``, or less where views overlap little.

    support: (N,) other views near each point. A sparse scan (six views a quarter turn apart)
    sees much of its surface from one view only; demanding ``wanted`` there would empty the
    cloud. The demand drops until at least ``min_share`` of the points stay (down to 0).
    """
    need = int(wanted)
    while need > 0 and np.mean(support >= need) < min_share:
        need -= 1
    return need


def free_space_votes(
    points: np.ndarray, labels: np.ndarray, views: list[DepthView], surface: float, free: float
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) counts of the *other* views that confirm / contradict each merged point.

    points: (N, 3) in the frame the ``views`` (placed by their registration) look into;
    labels: (N,) the view each point came from. At most 12 views, spread over the scan, vote
    (enough evidence, and bounded time on long scans). A point in front of what another camera
    measured there is in its free space: a stray pixel, clutter that did not turn with the
    object, or a mis-registered view.
    """
    confirmed = np.zeros(len(points), dtype=np.int64)
    contradicted = np.zeros(len(points), dtype=np.int64)
    pts32 = np.asarray(points, dtype=np.float32)
    voters = np.unique(np.linspace(0, len(views) - 1, min(len(views), _VOTERS)).round())
    for k in voters.astype(np.int64):
        view = views[k]
        others = labels != k
        yes, no = agreement(view, pts32[others], surface, free)
        confirmed[others] += yes
        contradicted[others] += no
    return confirmed, contradicted


def merge_views(
    points: list[np.ndarray],
    sights: list[np.ndarray],
    config: FusionConfig,
    views: list[DepthView] | None = None,
) -> tuple[np.ndarray, np.ndarray | None, dict[str, int]]:
    """One cloud from registered views.

    Args:
        points: per view (N_k, 3) float64 points, already in the output frame.
        sights: per view (N_k, 3) float unit directions from each point to its camera; they
            only orient the normals fitted to the merged surface.
        config: support, voxel, outlier and sampling settings.
        views: what each camera saw, placed in the output frame; points that more other
            views contradict (see :func:`free_space_votes`) than confirm are dropped.

    Returns:
        points (M, 3) float64 with M <= ``config.points_target``, normals (M, 3) float64 or
        None, and counts of the points left after each step.
    """
    import open3d as o3d

    labels = np.concatenate([np.full(len(p), k, dtype=np.int64) for k, p in enumerate(points)])
    pts = np.concatenate(points)
    nrm = np.concatenate(sights).astype(np.float64)
    counts = {"merged": len(pts)}
    if views is not None and len(views) > 1:
        surface = max(2.0 * config.view_voxel, config.icp_distance / 2.0)
        yes, no = free_space_votes(pts, labels, views, surface, config.icp_distance)
        keep = (no == 0) | (yes >= no)
        pts, nrm, labels = pts[keep], nrm[keep], labels[keep]
    counts["carved"] = len(pts)
    if config.min_support_views > 0 and len(points) > config.min_support_views:
        support = view_support(pts, labels, 2.0 * config.view_voxel)
        need = adaptive_support(support, config.min_support_views)
        keep = support >= need
        pts, nrm = pts[keep], nrm[keep]
        counts["support_views"] = need
    counts["supported"] = len(pts)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    pcd = pcd.voxel_down_sample(config.merge_voxel)
    counts["voxelised"] = len(pcd.points)
    if len(pcd.points) > config.outlier_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(config.outlier_neighbors, config.outlier_std)
    counts["inliers"] = len(pcd.points)
    dense = np.asarray(pcd.points).copy()
    if len(pcd.points) > config.points_target:
        # Sample first, then fit: only the kept points need a (possibly large) neighbourhood.
        pcd = pcd.farthest_point_down_sample(config.points_target)
    else:
        log.warning(
            "only %d points after merging, fewer than points_target=%d",
            len(pcd.points),
            config.points_target,
        )
    smooth, fitted = project_to_surface(
        np.asarray(pcd.points), dense, np.asarray(pcd.normals), config.surface_neighbors
    )
    if config.smooth_surface:
        pcd.points = o3d.utility.Vector3dVector(smooth)
    pcd.normals = o3d.utility.Vector3dVector(fitted)
    out_pts = np.asarray(pcd.points, dtype=np.float64).copy()
    out_nrm = None
    if config.normals and pcd.has_normals():
        out_nrm = np.asarray(pcd.normals, dtype=np.float64).copy()
        length = np.linalg.norm(out_nrm, axis=1, keepdims=True)
        out_nrm = np.divide(out_nrm, length, out=np.zeros_like(out_nrm), where=length > 0)
    counts["sampled"] = len(out_pts)
    return out_pts, out_nrm, counts
