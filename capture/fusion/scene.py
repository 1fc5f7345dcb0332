"""Read the scene of the first view: which plane is the turntable, which blob is the object.

A real scene holds more planes than the disc: a wall or backdrop behind, a table top larger
than the disc, the floor. The largest plane is often one of those, so the turntable is found
as the *support* of the object instead: the object is the compact blob seen nearest the
image centre (or the region of interest), and the turntable is the plane it stands on —
the nearest plane beneath it that it touches and that shows around its foot. Of the planes
a tall stack offers (floor, table, disc), the one just under the object wins.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from capture.errors import FusionError
from capture.fusion.turntable import Plane, fit_plane_lsq, footprint_labels

log = logging.getLogger(__name__)

_MAX_PLANES = 8
"""Planes peeled off the first view by sequential RANSAC before the support is chosen."""
_MIN_PLANE_SHARE = 0.01
"""A peeled plane must hold at least this share of the view's (voxelised) points."""
_MIN_PLANE_POINTS = 40
"""... and at least this many."""
_RANSAC_CHUNK = 100
"""Candidate planes scored at once (a (N, 100) distance matrix)."""
_RING_CELLS = 2
"""Width (footprint cells) of the ring around the object's foot searched for the plane."""
_MIN_RING_SHARE = 0.2
"""Share of that ring the plane must cover: the object stands on it, not in front of it."""

_PARALLEL_DEG = 10.0
"""Planes within this angle of each other are one family (a disc on a table on the floor)."""
_MOSTLY_PLANE = 0.4
"""A view whose largest plane holds this share of its points is a scene, not an object alone."""
_DOMINANT = 0.25
"""A plane that is not upright must hold this share of the view to be the support."""
_UPRIGHT_DEG = 70.0
"""A plane whose normal is within this angle of the first camera's up (-y) faces up."""
_MIN_OBJECT_HEIGHT = 0.01
"""An object must rise at least this far above its support (m): less is a bump or noise."""


@dataclass(frozen=True)
class Support:
    """The turntable plane under the object and the object's first footprint.

    ``plane``: the support plane, normal towards the camera; ``inliers``: (M, 3) its points
    around the object (for the disc rim); ``footprint``: (K, 2) in-plane coordinates of the
    object's points; ``candidates``: how many planes were compared.
    """

    plane: Plane
    inliers: np.ndarray
    footprint: np.ndarray
    candidates: int


def voxel_keep(points: np.ndarray, size: float) -> np.ndarray:
    """(M,) indices of one point per occupied voxel of ``size`` (the first in each)."""
    ijk = np.floor(points / size).astype(np.int64)
    _, first = np.unique(ijk, axis=0, return_index=True)
    return np.sort(first)


def ransac_plane(
    points: np.ndarray, distance: float, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, float, int] | None:
    """The plane through three of ``points`` (N, 3) that most points lie within ``distance`` of.

    Vectorised over the candidates, in chunks. Returns (unit normal (3,), offset, inlier count)
    or None when every sampled triple is degenerate.
    """
    n = len(points)
    if n < 3:
        return None
    best: tuple[np.ndarray, float, int] | None = None
    for start in range(0, iterations, _RANSAC_CHUNK):
        k = min(_RANSAC_CHUNK, iterations - start)
        tri = points[rng.integers(0, n, size=(k, 3))]  # (k, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normal, axis=1)
        ok = length > 1e-12
        if not ok.any():
            continue
        normal = normal[ok] / length[ok, None]
        offset = -np.einsum("ki,ki->k", normal, tri[ok, 0])
        counts = (np.abs(points @ normal.T + offset) < distance).sum(axis=0)
        i = int(np.argmax(counts))
        if best is None or counts[i] > best[2]:
            best = (normal[i], float(offset[i]), int(counts[i]))
    return best


def peel_planes(
    points: np.ndarray, distance: float, iterations: int, viewpoint: np.ndarray
) -> list[tuple[Plane, np.ndarray]]:
    """Planes of a view, largest first: RANSAC, remove the inliers, repeat.

    points: (N, 3) voxelised points. Each plane is refitted by least squares to its inliers
    and turned to face ``viewpoint`` (3,). Returns (plane, (N,) bool inlier mask) pairs.
    """
    rng = np.random.default_rng(0)  # the same view gives the same planes
    pts = np.asarray(points, dtype=np.float64)
    left = np.arange(len(pts))
    min_points = max(_MIN_PLANE_POINTS, int(_MIN_PLANE_SHARE * len(pts)))
    planes: list[tuple[Plane, np.ndarray]] = []
    for _ in range(_MAX_PLANES):
        if len(left) < max(min_points, 3):
            break
        found = ransac_plane(pts[left], distance, iterations, rng)
        if found is None or found[2] < min_points:
            break
        normal, offset, _ = found
        sub = pts[left]
        for _ in range(2):
            near = np.abs(sub @ normal + offset) < distance
            if near.sum() < 3:
                break
            normal, offset = fit_plane_lsq(sub[near])
        if float(np.asarray(viewpoint) @ normal) + offset < 0:
            normal, offset = -normal, -offset
        near = np.abs(sub @ normal + offset) < distance
        mask = np.zeros(len(pts), dtype=bool)
        mask[left[near]] = True
        resid = pts[mask] @ normal + offset
        noise = float(np.sqrt(np.mean(resid**2))) if mask.any() else 0.0
        planes.append((Plane(normal=normal, offset=offset, noise=noise), mask))
        # Peel a little wider than the inlier band, so that the plane's noisy fringe is not
        # found again as a second, slightly tilted plane.
        left = left[np.abs(sub @ normal + offset) >= 1.5 * distance]
    return planes


def _ring_share(footprint: np.ndarray, plane_2d: np.ndarray, cell: float) -> float:
    """Share of the cells in a ring around a footprint (K, 2) that hold plane points (M, 2)."""
    from scipy import ndimage

    pad = _RING_CELLS + 1
    lo = footprint.min(axis=0) - pad * cell
    ij = np.floor((footprint - lo) / cell).astype(np.int64)
    shape = tuple(int(s) for s in ij.max(axis=0) + pad + 1)
    foot = np.zeros(shape, dtype=bool)
    foot[ij[:, 0], ij[:, 1]] = True
    foot = ndimage.binary_closing(foot, iterations=1) | foot
    ring = ndimage.binary_dilation(foot, iterations=_RING_CELLS) & ~foot
    pq = np.floor((plane_2d - lo) / cell).astype(np.int64)
    inside = (pq >= 0).all(axis=1) & (pq[:, 0] < shape[0]) & (pq[:, 1] < shape[1])
    hit = np.zeros(shape, dtype=bool)
    hit[pq[inside, 0], pq[inside, 1]] = True
    n_ring = int(ring.sum())
    return float((hit & ring).sum()) / n_ring if n_ring else 0.0


@dataclass(frozen=True)
class _Candidate:
    plane: Plane
    inliers: np.ndarray
    members: np.ndarray
    centre_px: float
    seed_height: float
    ring: float


def _assess(
    plane: Plane,
    inliers: np.ndarray,
    points: np.ndarray,
    pixel_offset: np.ndarray,
    clearance: float,
    config,
) -> _Candidate | None:
    """The object this plane would hold up, or None when nothing stands on it near the centre.

    points: (N, 3) the view; pixel_offset: (N,) each point's pixel distance to the image
    centre. The object is the footprint blob above the plane reaching nearest that centre; it
    must touch the plane and the plane must show around its foot.
    """
    h = plane.heights(points)
    above = np.flatnonzero((h > clearance) & (h < config.max_height))
    if len(above) < config.component_min_points:
        return None
    coords = plane.to_2d(points[above])
    labels, _, _ = footprint_labels(coords, config.component_cell, config.component_min_points)
    if not labels.any():
        return None
    labelled = labels > 0
    nearest = int(np.argmin(np.where(labelled, pixel_offset[above], np.inf)))
    members = above[labels == labels[nearest]]
    foot = coords[labels == labels[nearest]]
    extent = float(np.max(np.ptp(foot, axis=0)))
    if extent > 2.0 * config.max_radius:
        return None  # a wall or a table edge, not an object on a turntable
    heights = h[members]
    if float(np.percentile(heights, 98)) < _MIN_OBJECT_HEIGHT:
        return None
    if float(np.percentile(heights, 2)) > clearance + max(0.02, 0.25 * float(np.ptp(heights))):
        return None  # floating above the plane: the plane is not its support
    share = _ring_share(foot, plane.to_2d(points[inliers]), config.component_cell)
    if share < _MIN_RING_SHARE:
        return None
    return _Candidate(plane, inliers, members, float(pixel_offset[above[nearest]]),
                      float(h[above[nearest]]), share)  # fmt: skip


def _standing(family: list[_Candidate]) -> list[_Candidate]:
    """The planes of a parallel family that the object could stand on.

    A flat top of the object itself (or of a box beside it) is parallel to the disc too, and
    "holds" only a bump of it with little plane around: such planes, holding under a quarter
    of what the family's largest holds or showing around it under 60 % of the best ring, drop.
    """
    most = max(len(c.members) for c in family)
    ring = max(c.ring for c in family)
    kept = [c for c in family if len(c.members) >= 0.25 * most and c.ring >= 0.6 * ring]
    return kept or family


def _choose(found: list[_Candidate], slack_px: float, total: int) -> _Candidate | None:
    """The support among planes that hold an object near the centre.

    Parallel planes (floor, table, disc) hold the same object: of each such family the plane
    just beneath it counts. Planes of other tilts hold a bump of the object (one of its own
    faces) or what stands in front of clutter. A turntable rig films the disc from the side
    or above with the camera upright, so families whose normal points up the image come
    first (all compete when none does: a camera on its side or looking straight down); of
    those, the one holding most of the object wins.
    """
    best_px = min(c.centre_px for c in found)
    near = [c for c in found if c.centre_px <= best_px + slack_px]
    families: list[list[_Candidate]] = []
    for c in near:
        for fam in families:
            if abs(float(fam[0].plane.normal @ c.plane.normal)) > np.cos(np.radians(_PARALLEL_DEG)):
                fam.append(c)
                break
        else:
            families.append([c])
    heads = [min(_standing(fam), key=lambda c: c.seed_height) for fam in families]
    upright = [c for c in heads if -float(c.plane.normal[1]) > np.cos(np.radians(_UPRIGHT_DEG))]
    if not upright:
        # Only a dominant surface (a disc filmed from straight above) may then hold the object;
        # small tilted patches holding bumps are faces of an object alone in view.
        upright = [c for c in heads if c.inliers.sum() >= _DOMINANT * total]
        if not upright:
            return None
    return max(upright, key=lambda c: len(c.members))


def find_support(
    points: np.ndarray,
    pixels: np.ndarray,
    centre_px: np.ndarray,
    viewpoint: np.ndarray,
    config,
) -> Support | None:
    """The turntable plane and the object in the first view, or None when only an object is.

    Args:
        points: (N, 3) float the view's valid points in the common frame.
        pixels: (N, 2) float their pixel coordinates (u, v).
        centre_px: (2,) where in the image the object is expected (the centre, or the middle
            of the region of interest).
        viewpoint: (3,) the camera centre in the common frame.
        config: the :class:`~capture.fusion.config.FusionConfig`.

    Among the planes of the view, the object's support is the one with an object standing on
    it nearest ``centre_px``; between planes holding the same object (disc, table, floor) the
    one just under it (the object's nearest point to the centre lowest above it) wins.

    A view with no plane in it, or whose planes are all small patches with nothing standing
    on them (a range scan of the object alone), gives None: the caller then takes the whole
    view as the object and finds the axis from the motions.

    Raises:
        FusionError: a view that is mostly one plane with nothing standing on it.
    """
    full = np.asarray(points, dtype=np.float64)
    if len(full) < 3:
        raise FusionError(f"only {len(full)} valid points in the first view: cannot find the disc")
    keep = voxel_keep(full, config.plane_voxel)
    pts, px = full[keep], np.asarray(pixels, dtype=np.float64)[keep]
    planes = peel_planes(pts, config.plane_distance, config.plane_iterations, viewpoint)
    if not planes:
        return None
    offset = np.linalg.norm(px - np.asarray(centre_px, dtype=np.float64), axis=1)
    found = []
    for plane, mask in planes:
        clearance = max(config.plane_clearance, 3.0 * plane.noise)
        cand = _assess(plane, mask, pts, offset, clearance, config)
        if cand is not None:
            found.append(cand)
    if not found and max(int(m.sum()) for _, m in planes) < _MOSTLY_PLANE * len(pts):
        return None  # no plane to stand on and no plane dominates: the object alone in view
    if not found:
        raise FusionError(
            f"no object standing on any of the {len(planes)} planes in the first view near the "
            "image centre: is the object on the turntable and in view? (--roi, "
            "--min-depth and --max-depth narrow the search)"
        )
    chosen = _choose(found, 0.03 * float(np.hypot(*np.ptp(px, axis=0))), len(pts))
    if chosen is None:
        return None
    log.info(
        "support plane: %d of %d planes hold an object near the centre; chose one %.3f m "
        "below it with %d inliers", len(found), len(planes), chosen.seed_height,
        int(chosen.inliers.sum()),
    )  # fmt: skip
    foot = chosen.plane.to_2d(pts[chosen.members])
    plane = _refit_near(chosen.plane, pts, pts[chosen.members], config)
    foot = plane.to_2d(pts[chosen.members])
    near = np.abs(plane.heights(pts)) < config.plane_distance
    near &= np.linalg.norm(plane.to_2d(pts) - np.median(foot, axis=0), axis=1) < config.max_radius
    disc = pts[near][_touching(plane.to_2d(pts[near]), foot, config.component_cell)]
    return Support(plane, disc, foot, len(planes))


def _touching(coords: np.ndarray, foot: np.ndarray, cell: float) -> np.ndarray:
    """(M,) bool: plane points (M, 2) in the blob of plane and foot (K, 2) cells holding the foot.

    The disc is the part of the plane that meets the object (whose foot hides the rest of it);
    a table top or another surface at the disc's height elsewhere is cut off by any gap.
    """
    from scipy import ndimage

    if len(coords) == 0:
        return np.zeros(0, dtype=bool)
    both = np.concatenate([coords, foot])
    lo = both.min(axis=0)
    ij = np.floor((both - lo) / cell).astype(np.int64)
    shape = tuple(int(s) for s in ij.max(axis=0) + 1)
    grid = np.zeros(shape, dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3), dtype=int))
    foot_labels = np.unique(labels[ij[len(coords):, 0], ij[len(coords):, 1]])
    return np.isin(labels[ij[: len(coords), 0], ij[: len(coords), 1]], foot_labels)


def _refit_near(plane: Plane, points: np.ndarray, members: np.ndarray, config) -> Plane:
    """The plane refitted to all the view's points on it near the object, but not under it.

    points: (N, 3) the whole view at full resolution; members: (K, 3) the object's points.
    Only the part within ``max_radius`` of the object is the disc: a wall or the floor
    crossing the plane far away, noisier and with a long lever, would tilt it. The object's
    own foot, rising out of the plane within the inlier band, is left out for the same reason.
    """
    from scipy.spatial import cKDTree

    middle = np.median(members, axis=0)
    foot_tree = cKDTree(plane.to_2d(members))
    band = config.plane_distance
    near = np.zeros(len(points), dtype=bool)
    for _ in range(3):
        h = plane.heights(points)
        near = np.abs(h) < band
        rel = points - middle
        rel -= np.outer(rel @ plane.normal, plane.normal)
        near &= np.linalg.norm(rel, axis=1) < config.max_radius
        idx = np.flatnonzero(near)
        gap, _ = foot_tree.query(plane.to_2d(points[idx]), k=1)
        near[idx[gap < config.component_cell]] = False
        if near.sum() < 3:
            break
        normal, offset = fit_plane_lsq(points[near])
        if normal @ plane.normal < 0:
            normal, offset = -normal, -offset
        plane = Plane(normal=normal, offset=offset, noise=plane.noise)
        sigma = 1.4826 * float(np.median(np.abs(plane.heights(points[near]))))
        band = min(config.plane_distance, max(2.5 * sigma, 1e-4))
    resid = plane.heights(points[near]) if near.any() else np.zeros(1)
    return dataclasses.replace(plane, noise=float(np.sqrt(np.mean(resid**2))))
