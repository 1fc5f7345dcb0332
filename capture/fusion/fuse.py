"""Fuse the views of a turntable recording into one upright, turntable-centred point cloud."""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence, Sized
from dataclasses import dataclass, field, replace

import numpy as np

from capture.errors import FusionError
from capture.frames import DepthFrame
from capture.fusion.backproject import (
    _check_depth,
    backproject,
    depth_noise,
    pixel_rays,
    valid_depth_mask,
)
from capture.fusion.confidence import assess, contradictions
from capture.fusion.config import FusionConfig
from capture.fusion.free import free_registration, release_views
from capture.fusion.glimpse import ViewGlimpse, spread, subsample, thumbnail
from capture.fusion.merge import merge_views
from capture.fusion.posegraph import pose_graph_registration
from capture.fusion.refine import refine_rigid
from capture.fusion.register import (
    Registration,
    ViewCloud,
    evaluate_pair,
    sample_rows,
    turntable_registration,
)
from capture.fusion.scene import Support, find_support
from capture.fusion.turntable import (
    Plane,
    axis_direction,
    axis_from_motions,
    disc_circle,
    fit_plane,
    fit_plane_lsq,
    footprint_component,
    output_transform,
    rotation_angle_deg,
    rotation_between,
    signed_turn_deg,
    tilted,
)
from capture.fusion.visibility import reduced_view

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]

_MIN_NOISE = 0.0005
"""Floor (m) of the depth noise assumed when picking disc pixels (quantised ideal cameras)."""
_VIRTUAL_MARGIN = 0.05
"""With no support seen, the stand-in plane lies this far (m) below the object's lowest point."""
_DISC_SAMPLES = 4000
"""Disc pixels kept per view for levelling the plane."""

MIN_POINTS = 100
"""A fused cloud with fewer points than this is not worth handing on."""


@dataclass(frozen=True)
class ViewRegistration:
    """How well one view fits its neighbour after registration.

    ``fitness``: share of its points within ``icp_distance`` of the previous view (view 0: of
    the next one); ``rmse``: RMS distance of those points (m); ``rotation_error_deg``: angle
    between its estimated and true rotation relative to the first view, when truth is known.
    """

    index: int
    fitness: float
    rmse: float
    rotation_error_deg: float | None = None


@dataclass(frozen=True)
class FusedCloud:
    """The fused object.

    ``points``: (N, 3) float64 metres in the output frame: origin where the turntable axis meets
    the disc, +z up the axis, +x the first camera's x axis laid on the disc (turned back to the
    turntable's angle 0 when angles are known). ``normals``: (N, 3) float64 unit or None.
    ``transform``: (4, 4) camera coordinates of the first used frame (``reference``, its
    position among the frames read; 0 unless leading frames were unusable) -> output frame.
    """

    points: np.ndarray
    normals: np.ndarray | None
    transform: np.ndarray
    views: list[ViewRegistration]
    frames_read: int
    frames_used: int
    figures: dict[str, object] = field(default_factory=dict)
    reference: int = 0
    glimpses: tuple[ViewGlimpse, ...] = ()
    """Each used view's pose and points, a few with depth and object mask (previews only)."""


def _transform(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    return points @ t[:3, :3].T + t[:3, 3]


def _voxel(points: np.ndarray, size: float) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    return np.asarray(pcd.voxel_down_sample(size).points)


def _registration_copy(
    points: np.ndarray, camera: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """A sparser copy of a view's points with normals facing the camera: (M, 3) each."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    pcd.orient_normals_towards_camera_location(camera)
    return np.asarray(pcd.points).copy(), np.asarray(pcd.normals).copy()


def adapted(config: FusionConfig, noise: float) -> FusionConfig:
    """``config`` with voxel sizes and ICP distance no finer than the depth noise allows.

    noise: (m) 1 sigma of single pixels' depth. A voxel much smaller than the noise slices
    the noisy shell of a surface instead of averaging across it, and ICP needs to reach past
    the noise of two views.
    """
    view = max(config.view_voxel, 2.0 * noise)
    return replace(
        config,
        view_voxel=view,
        register_voxel=max(config.register_voxel, view),
        merge_voxel=max(config.merge_voxel, 2.0 * noise),
        icp_distance=max(config.icp_distance, 3.0 * noise),
    )


def _mode(frame: DepthFrame, config: FusionConfig) -> str:
    if config.use_poses and frame.pose is not None:
        return "poses"
    if config.use_turntable and config.trust_angles and frame.turntable_deg is not None:
        return "turntable"
    return "icp"


def _check_frame(frame: object, position: int) -> DepthFrame:
    if not isinstance(frame, DepthFrame):
        raise FusionError(f"frame {position} is a {type(frame).__name__}, not a DepthFrame")
    if frame.pose is not None and np.asarray(frame.pose).shape != (4, 4):
        raise FusionError(f"frame {position} pose must be 4x4, got {np.shape(frame.pose)}")
    return frame


def _robust_sigma(heights: np.ndarray, rounds: int = 4) -> float:
    """1 sigma (m) of heights (N,) about a plane, by 1.4826 MAD within 3 sigma, iterated.

    The band first holds the disc's rim and side and whatever stands a few millimetres off
    it; narrowing it to three of its own sigmas leaves the disc's noise.
    """
    h = np.asarray(heights, dtype=np.float64)
    sigma = 0.0
    for _ in range(rounds):
        if len(h) == 0:
            break
        sigma = 1.4826 * float(np.median(np.abs(h)))
        h = h[np.abs(h) < 3.0 * sigma + 1e-6]
    return sigma


def _roi_mask(shape: tuple[int, ...], roi: tuple[int, int, int, int]) -> np.ndarray:
    """(H, W) bool: the pixels inside the region of interest (x0, y0, x1, y1)."""
    h, w = shape
    x0, y0, x1, y1 = roi
    if x0 >= w or y0 >= h:
        raise FusionError(f"region of interest {roi} lies outside the {w}x{h} image")
    mask = np.zeros((h, w), dtype=bool)
    mask[y0:y1, x0:x1] = True
    return mask


def _centre_pixel(intrinsics, roi: tuple[int, int, int, int] | None) -> np.ndarray:
    """(2,) the pixel the object is looked for nearest: the image's or the region's middle."""
    if roi is None:
        return np.array([(intrinsics.width - 1) / 2.0, (intrinsics.height - 1) / 2.0])
    x0, y0, x1, y1 = roi
    return np.array([(x0 + min(x1, intrinsics.width) - 1) / 2.0,
                     (y0 + min(y1, intrinsics.height) - 1) / 2.0])  # fmt: skip


class _Views:
    """Accumulates the object points of each view; holds no depth image."""

    def __init__(self, config: FusionConfig) -> None:
        self.config = config
        self.views: list[ViewCloud] = []
        self.mode: str | None = None
        self.plane: Plane | None = None
        self.clearance = 0.0
        self.centre2d: np.ndarray | None = None
        self.disc: tuple[np.ndarray, float, float] | None = None
        self.first_pose_inv: np.ndarray | None = None
        self.no_depth = 0
        self._ray_cache: tuple[object, np.ndarray] | None = None
        self.pixel_noise = 0.0
        self.first_hint: np.ndarray | None = None
        self.planes_seen = 0
        self.disc_points: list[np.ndarray] = []
        self.virtual = False
        self.disc_reach = 0.0
        self.thumbs: list[tuple[np.ndarray, np.ndarray]] = []

    def _rays(self, frame: DepthFrame) -> np.ndarray:
        if self._ray_cache is None or self._ray_cache[0] != frame.intrinsics:
            self._ray_cache = (frame.intrinsics, pixel_rays(frame.intrinsics))
        return self._ray_cache[1]

    def add(self, frame: DepthFrame, position: int) -> None:
        cfg = self.config
        depth = _check_depth(frame.depth, frame.intrinsics)
        valid = valid_depth_mask(depth, cfg.min_depth, cfg.max_depth, cfg.edge_jump)
        seen = valid
        if cfg.roi is not None:
            valid = valid & _roi_mask(depth.shape, cfg.roi)
        n_valid = int(np.count_nonzero(valid))
        if n_valid == 0:
            self.no_depth += 1
            log.info("frame %d has no valid depth: skipped", position)
            return
        if n_valid < cfg.min_view_points:
            log.info("frame %d has only %d valid pixels: skipped", position, n_valid)
            return
        if self.mode is None:
            self.mode = _mode(frame, cfg)
        initial = np.eye(4)
        if self.mode == "poses":
            if frame.pose is None:
                log.warning("frame %d has no pose unlike the first: skipped", position)
                return
            pose = np.asarray(frame.pose, dtype=np.float64)
            if self.first_pose_inv is None:
                self.first_pose_inv = np.linalg.inv(pose)
            initial = self.first_pose_inv @ pose
        if self.mode == "turntable" and frame.turntable_deg is None:
            log.warning("frame %d has no turntable angle unlike the first: skipped", position)
            return
        rays = self._rays(frame)
        camera = initial[:3, 3]
        if self.plane is None:
            pixels = np.argwhere(valid)[:, ::-1].astype(np.float64)  # (u, v), row-major order
            raw = backproject(depth, frame.intrinsics, rays=rays, mask=valid)
            self._find_plane(raw, pixels, _centre_pixel(frame.intrinsics, cfg.roi), initial,
                             depth, valid)  # fmt: skip
        elif self.mode == "poses":
            initial = self._level(backproject(depth, frame.intrinsics, rays=rays, mask=valid),
                                  initial)  # fmt: skip
            camera = initial[:3, 3]
        # Crop in the image first (heights are z times a per-pixel factor), loosely, so that
        # only object pixels are back-projected; the exact cut is made on averaged points.
        n_cam = initial[:3, :3].T @ self.turntable_plane.normal
        d_cam = float(self.turntable_plane.normal @ camera) + self.turntable_plane.offset
        h_img = depth * (rays @ n_cam.astype(np.float32)) + np.float32(d_cam)
        with np.errstate(invalid="ignore"):
            keep = valid & (h_img > 0.5 * self.clearance) & (h_img < cfg.max_height)
            disc_band = valid & (np.abs(h_img) < self._disc_band())
        if self.mode != "poses" and self.centre2d is not None:
            self._sample_disc(depth, frame, rays, disc_band)
        pts = _transform(backproject(depth, frame.intrinsics, rays=rays, mask=keep), initial)
        pts = _voxel(pts, cfg.view_voxel)
        h = self.turntable_plane.heights(pts)
        pts = pts[(h > self.clearance) & (h < cfg.max_height)]
        coords = self.turntable_plane.to_2d(pts)
        if self.centre2d is not None:
            near = np.linalg.norm(coords - self.centre2d, axis=1) < cfg.max_radius
            pts, coords = pts[near], coords[near]
        hint = self.centre2d if self.centre2d is not None else self.first_hint
        blob = footprint_component(coords, cfg.component_cell, cfg.component_min_points, hint)
        pts = pts[blob]
        if len(pts) < cfg.min_view_points:
            log.info("frame %d: %d object points left after the crops: skipped", position, len(pts))
            return
        if self.centre2d is None:
            self.centre2d = self._first_centre(coords[blob])
            if self.mode != "poses":
                self._sample_disc(depth, frame, rays, disc_band)
        reg_pts, reg_nrm = _registration_copy(pts, camera, cfg.register_voxel)
        sights = camera - pts
        sights /= np.linalg.norm(sights, axis=1, keepdims=True)
        angle = None if frame.turntable_deg is None else float(frame.turntable_deg)
        sight = reduced_view(depth, seen, frame.intrinsics, initial)
        self.views.append(
            ViewCloud(position, frame.index, pts, sights.astype(np.float32), reg_pts, reg_nrm,
                      initial, angle, sight)
        )  # fmt: skip
        self.thumbs.append(thumbnail(depth, frame.intrinsics, pts, np.linalg.inv(initial)))

    @property
    def turntable_plane(self) -> Plane:
        """The support plane: known from the first usable view on (see :meth:`add`)."""
        if self.plane is None:
            raise FusionError("no turntable plane was found in the views read")
        return self.plane

    @property
    def disc_centre(self) -> np.ndarray:
        """The object's footprint centre on the plane (2-D), known once a view held it."""
        if self.centre2d is None:
            raise FusionError("no object was found on the turntable in the views read")
        return self.centre2d

    def _disc_band(self) -> float:
        """Half-width (m) of the band about the plane whose pixels are taken as the disc's."""
        return 2.5 * max(self.pixel_noise, _MIN_NOISE)

    def _sample_disc(self, depth, frame: DepthFrame, rays, band: np.ndarray) -> None:
        """Keep a sample of this view's disc pixels (a fixed camera sees the same disc plane)."""
        pts = backproject(depth, frame.intrinsics, rays=rays, mask=band).astype(np.float64)
        reach = np.linalg.norm(self.turntable_plane.to_2d(pts) - self.disc_centre, axis=1)
        pts = pts[reach < self.disc_reach]
        self.disc_points.append(sample_rows(pts, _DISC_SAMPLES))

    def level_disc(self) -> Plane:
        """The disc plane refitted to the disc pixels of every view (fixed-camera modes).

        One view's disc is a thin ring beside the object, and its fit tilts by tenths of a
        degree; the same plane seen in every view averages that away. Returns the plane (the
        old one when too few disc pixels were kept) and moves ``centre2d`` onto it.
        """
        pts = np.concatenate(self.disc_points) if self.disc_points else np.zeros((0, 3))
        if len(pts) < 100:
            return self.turntable_plane
        old = self.turntable_plane
        for _ in range(2):
            normal, offset = fit_plane_lsq(pts)
            if normal @ old.normal < 0:
                normal, offset = -normal, -offset
            resid = pts @ normal + offset
            pts = pts[np.abs(resid) < 2.5 * 1.4826 * float(np.median(np.abs(resid))) + 1e-5]
        rms = float(np.sqrt(np.mean((pts @ normal + offset) ** 2)))
        plane = Plane(normal=normal, offset=offset, noise=rms)
        centre = old.from_2d(self.disc_centre)
        centre = centre - plane.heights(centre[None])[0] * plane.normal
        self.centre2d = plane.to_2d(centre[None])[0]
        self.plane = plane
        log.info("disc levelled over %d views: tilted %.3f deg", len(self.disc_points),
                 math.degrees(math.acos(min(1.0, float(normal @ old.normal)))))  # fmt: skip
        return plane

    def _level(self, raw: np.ndarray, initial: np.ndarray) -> np.ndarray:
        """Correct a recorded pose so that this view's own disc plane lies on the common one.

        raw: (N, 3) camera-frame points. The disc seen by this view is found again (RANSAC)
        within ``level_window`` of where the pose puts the common plane; the correction tilts
        it about its point below the first guess of the axis and lifts it along the normal,
        fixing tilt and height of the pose.
        Returns the corrected (4, 4) initial transform (unchanged when no disc is found).
        """
        cfg = self.config
        pts = _voxel(_transform(raw, initial), cfg.plane_voxel)
        band = pts[np.abs(self.turntable_plane.heights(pts)) < cfg.level_window]
        if len(band) < 50:
            return initial
        plane, inliers = fit_plane(band, cfg.plane_distance, cfg.plane_iterations, initial[:3, 3])
        normal, offset = plane.normal, plane.offset
        tilt_deg = math.degrees(math.acos(min(1.0, float(normal @ self.turntable_plane.normal))))
        if inliers.sum() < 50 or tilt_deg > cfg.level_max_deg:
            log.info("view's disc not found near the recorded pose (tilt %.1f deg)", tilt_deg)
            return initial
        near = band[inliers]
        plane = self.turntable_plane
        pivot = plane.from_2d(self.centre2d) if self.centre2d is not None else near.mean(0)
        pivot = pivot - (pivot @ normal + offset) * normal
        tilt = rotation_between(normal, self.turntable_plane.normal)
        fix = np.eye(4)
        fix[:3, :3] = tilt
        fix[:3, 3] = pivot - tilt @ pivot
        fix[:3, 3] -= (self.turntable_plane.heights(pivot[None])[0]) * self.turntable_plane.normal
        return fix @ initial

    def _find_plane(
        self, raw: np.ndarray, pixels: np.ndarray, centre_px: np.ndarray, initial: np.ndarray,
        depth: np.ndarray, valid: np.ndarray,
    ) -> None:
        """The disc plane (and rim) from the first view's points ``raw`` (N, 3), camera frame.

        pixels: (N, 2) their pixel coordinates; centre_px: (2,) where the object is expected.
        """
        cfg = self.config
        pts = _transform(raw, initial)
        support = find_support(pts, pixels, centre_px, initial[:3, 3], cfg)
        if support is None:
            support = self._no_support(pts, pixels, centre_px, initial)
        self.plane = support.plane
        self.planes_seen = support.candidates
        self.first_hint = np.median(support.footprint, axis=0)
        self.clearance = max(cfg.plane_clearance, 3.0 * self.turntable_plane.noise)
        self.disc = disc_circle(self.turntable_plane.to_2d(support.inliers))
        # Single pixels' noise on the disc: 1.4826 MAD of their heights near the plane, around
        # the object only (a wall or the floor crossing the plane far away is no disc).
        # Single pixels' noise where the object stands, two ways, each erring high in its own
        # way: the spread of the disc's heights (the disc's side and rim, a base below it,
        # inflate it) and the image's second differences in inverse depth (slopes and edges
        # do). The smaller is kept.
        sample = pts[:: max(1, len(pts) // 50000)]
        h = self.turntable_plane.heights(sample)
        reach = np.linalg.norm(self.turntable_plane.to_2d(sample) - self.first_hint, axis=1)
        radius = float(np.max(np.linalg.norm(support.footprint - self.first_hint, axis=1)))
        near = h[(np.abs(h) < 3.0 * cfg.plane_distance) & (reach < max(2.0 * radius, 0.05))]
        stand = self.turntable_plane.from_2d(self.first_hint) - initial[:3, 3]
        from_image = depth_noise(depth, valid, float(np.linalg.norm(stand)))
        from_disc = _robust_sigma(near)
        self.pixel_noise = min(from_disc, from_image) if from_image > 0 else from_disc
        if cfg.adapt_to_noise:
            self.config = adapted(cfg, self.pixel_noise)

    def _no_support(
        self, pts: np.ndarray, pixels: np.ndarray, centre_px: np.ndarray, initial: np.ndarray
    ) -> Support:
        """A stand-in support when the view shows the object alone (no disc, no table).

        Up is guessed as the first camera's -y (an upright camera); the plane goes a margin
        below the object's lowest point, so that all of it stands above, whatever way the true
        axis leans. Registration then finds the axis from the motions and replaces the plane.
        """
        self.virtual = True
        up = initial[:3, :3] @ np.array([0.0, -1.0, 0.0])
        low = float(np.min(pts @ up))
        plane = Plane(normal=up, offset=-(low - _VIRTUAL_MARGIN), noise=0.0)
        near = np.argmin(np.linalg.norm(pixels - centre_px, axis=1))
        log.info("no support plane in the first view: taking it as the object alone")
        return Support(plane, np.zeros((0, 3)), plane.to_2d(pts[[near]]), 0)

    def _first_centre(self, footprint: np.ndarray) -> np.ndarray:
        """First guess of the axis: the disc's centre, else the middle of the object's footprint.

        footprint: (M, 2) in-plane coordinates of the first view's object points. The disc
        circle counts when the footprint lies mostly on it and it is not much bigger than
        ``max_radius`` (a table in the plane would make a huge, wrong circle).
        """
        middle = np.median(footprint, axis=0)
        self.disc_reach = float(np.max(np.linalg.norm(footprint - middle, axis=1))) + 0.02
        if self.disc is not None:
            centre, radius, rms = self.disc
            on_disc = np.mean(np.linalg.norm(footprint - centre, axis=1) < radius)
            if radius <= self.config.max_radius and rms < 0.1 * radius and on_disc > 0.9:
                # Off the rim by two voxels: its edge and side would tilt the fit.
                self.disc_reach = max(radius - 2.0 * self.config.plane_voxel, 0.5 * radius)
                return centre
            log.info("disc rim fit rejected (radius %.3f m, rms %.4f m): using the footprint",
                     radius, rms)  # fmt: skip
        return middle


def _register(acc: _Views, centre: np.ndarray, config: FusionConfig, progress) -> Registration:
    views, plane = acc.views, acc.turntable_plane
    if len(views) < 2:
        return Registration([np.eye(4)], None, 0, {})
    if acc.mode == "turntable":
        return turntable_registration(views, plane, centre, config)
    if acc.virtual:
        return _register_alone(views, plane, centre, config, progress)
    if acc.mode == "poses":
        transforms = [np.eye(4) for _ in views]
        figures: dict[str, object] = {}
        if config.refine_poses and config.refine_iterations > 0:
            middle = np.mean(views[0].reg_points, axis=0)
            transforms, refined = refine_rigid(views, transforms, middle, config)
            figures.update(refined)
        axis = axis_from_motions([t @ v.initial for t, v in zip(transforms, views)], plane)
        return Registration(transforms, axis, 0, figures)
    return pose_graph_registration(views, plane, centre, config, progress=progress)


def _register_alone(views, plane: Plane, centre: np.ndarray, config, progress) -> Registration:
    """Views of the object alone: the better of two registrations that need no disc.

    Global feature matching (:func:`free_registration`) needs a surface with features; a
    smooth object gives it none, but turns searched about a guessed axis (the camera's up)
    and freed by ICP reveal the true axis in their motions, and a second, turn-constrained
    pass about that axis places the views. The one whose views overlap more wins.
    """
    free = free_registration(views, plane, config, progress)
    loose = pose_graph_registration(views, plane, centre, replace(config, constrain_to_axis=False),
                                    progress=progress)  # fmt: skip
    motions = [t @ v.initial for t, v in zip(loose.transforms, views)]
    direction = axis_direction(motions, plane.normal, max_tilt_deg=60.0)
    candidates = [free]
    if direction is not None:
        low = np.concatenate([_transform(v.reg_points, t) for v, t in zip(views, loose.transforms)])
        upright = tilted(plane, direction, low[np.argmin(low @ direction)])
        point = axis_from_motions(motions, upright)
        pivot = point if point is not None else centre
        turned = pose_graph_registration(views, upright, pivot, config, progress=progress)
        candidates.append(replace(turned, plane=upright,
                                  figures={**turned.figures, "registration": "turns"}))  # fmt: skip
    # Seen-through shares, not overlaps, judge: a smooth object slid along itself overlaps well.
    # A smooth object can also slide into itself unseen; a turntable turns one way in steps,
    # so a sequence that stands still or turns back is not a turntable's.
    scores = [float(np.mean(contradictions(views, c.transforms, 2.5 * config.icp_distance)))
              if _turns_like_a_turntable(c) else np.inf for c in candidates]  # fmt: skip
    if not np.isfinite(min(scores)):
        raise FusionError(
            f"could not register the {len(views)} views: no turntable or support plane is in "
            "view, and neither feature matching nor a turn search gives one-way turns (a "
            "smooth object alone in view is ambiguous; keep the turntable in view)"
        )
    best = candidates[int(np.argmin(scores))]
    if not _agree(candidates):
        note = ("no turntable in view: the views were registered by one method only (feature "
                "matching and turns about the motions' axis disagree); check the cloud")
        best = replace(best, figures={**best.figures, "alone_warning": note})
    log.info("object alone: seen through, free %.3f, turns %s", scores[0],
             f"{scores[1]:.3f}" if len(scores) > 1 else "-")  # fmt: skip
    return best


def _agree(candidates: list[Registration], tolerance_deg: float = 3.0) -> bool:
    """Whether two registrations turn the views alike (median rotation difference)."""
    if len(candidates) < 2:
        return False
    a, b = candidates[0].transforms, candidates[1].transforms
    diff = [rotation_angle_deg(x[:3, :3].T @ y[:3, :3]) for x, y in zip(a, b)]
    return float(np.median(diff)) <= tolerance_deg


def _turns_like_a_turntable(registration: Registration) -> bool:
    """Whether consecutive views turn one way, none by under a quarter of the typical step."""
    axis = registration.plane.normal if registration.plane is not None else None
    if axis is None or len(registration.transforms) < 3:
        return True
    az = [signed_turn_deg(t, axis) for t in registration.transforms]
    steps = np.array([(b - a + 180.0) % 360.0 - 180.0 for a, b in itertools.pairwise(az)])
    typical = float(np.median(np.abs(steps)))
    return bool(np.all(np.sign(steps) == np.sign(np.median(steps)))
                and np.all(np.abs(steps) >= 0.25 * typical))


def _release(
    views: list[ViewCloud], registration: Registration, config
) -> tuple[Registration, np.ndarray | None]:
    """Free views that a turn cannot lay onto the rest (the object was moved on the disc).

    Returns the registration and the views' overlap shares under it (None when not measured).
    """
    if len(views) < 3:
        return registration, None
    transforms, moved, share = release_views(views, registration.transforms, config)
    if not moved:
        return registration, share
    figures = {**registration.figures, "released_views": [views[k].index for k in moved]}
    return replace(registration, transforms=transforms, figures=figures), share


def _quality(views: list[ViewCloud], transforms: list[np.ndarray], distance: float) -> list:
    clouds = [v.cloud() for v in views]
    out = []
    for k in range(len(views)):
        j = k - 1 if k > 0 else 1
        if j >= len(views):
            out.append((1.0, 0.0))
            continue
        rel = np.linalg.inv(transforms[j]) @ transforms[k]
        out.append(evaluate_pair(clouds[k], clouds[j], rel, distance))
    return out


def _rotation_errors(
    views: list[ViewCloud], finals: list[np.ndarray], truth: Sequence[np.ndarray] | None, read: int
) -> list[float | None]:
    if truth is None:
        return [None] * len(views)
    truth = [np.asarray(t, dtype=np.float64) for t in truth]
    if len(truth) < read or any(t.shape != (4, 4) for t in truth):
        raise FusionError(
            f"true_poses must hold one 4x4 pose per frame read ({read}), got {len(truth)}"
        )
    first = np.linalg.inv(truth[views[0].position])
    first_est = np.linalg.inv(finals[0])
    errors: list[float | None] = []
    for v, f in zip(views, finals):
        rel = first @ truth[v.position]
        est = first_est @ f
        errors.append(rotation_angle_deg(est[:3, :3].T @ rel[:3, :3]))
    return errors


def fuse(
    frames: Iterable[DepthFrame],
    config: FusionConfig | None = None,
    progress: Progress | None = None,
    true_poses: Sequence[np.ndarray] | None = None,
) -> FusedCloud:
    """Fuse turntable views into one cloud of about ``config.points_target`` points.

    Args:
        frames: the recording's frames, consumed once, lazily (only each view's reduced cloud
            is kept).
        config: fusion settings (default :class:`FusionConfig`).
        progress: called as ``progress(task, done, total)``; total is 0 when unknown.
        true_poses: optional (4, 4) camera-to-world pose of each frame read, in reading
            order, to report each view's rotation error.

    Registration uses, in order of preference, the frames' poses (refined by a joint
    multi-view ICP), their turntable angles (ICP only locates the axis), or ICP between
    neighbouring views with loop closure over the revolution and a pose graph, then a joint
    refinement of the turns.

    Raises:
        FusionError: no frames, no valid depth, too few object points, bad ``true_poses``.
    """
    config = config or FusionConfig()
    total = len(frames) if isinstance(frames, Sized) else 0
    acc = _Views(config)
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    read = 0
    for position, frame in enumerate(frames):
        read = position + 1
        acc.add(_check_frame(frame, position), position)
        if progress is not None:
            progress("fuse views", read, total)
    seconds["views"] = time.perf_counter() - start
    if read == 0:
        raise FusionError("no frames to fuse")
    if acc.no_depth == read:
        raise FusionError(f"all {read} frames have no valid depth")
    if not acc.views:
        raise FusionError(
            f"too few object points in every one of {read} frames after removing the turntable "
            f"plane and clutter (< {config.min_view_points} per view)"
        )
    plane = acc.turntable_plane if acc.mode == "poses" else acc.level_disc()
    views = acc.views
    config = acc.config  # adapted to the noise seen on the disc
    centre = plane.from_2d(acc.disc_centre)

    t0 = time.perf_counter()
    registration = _register(acc, centre, config, progress)
    share = None
    if acc.mode != "poses" and not acc.virtual:
        registration, share = _release(views, registration, config)
    if registration.plane is not None:
        plane = registration.plane
    confidence = assess(views, registration.transforms, config.icp_distance, share)
    warnings = [w for w in (confidence.warning, registration.figures.get("alone_warning")) if w]
    for line in warnings:
        log.info("%s", line)
    seconds["register"] = time.perf_counter() - t0
    axis_point = registration.axis_point if registration.axis_point is not None else centre
    turn = 0.0
    if acc.mode == "turntable":
        turn = registration.turn_sign * float(views[0].turntable_deg or 0.0)
    out = output_transform(plane, axis_point, np.array([1.0, 0.0, 0.0]), turn)

    t0 = time.perf_counter()
    moved = [out @ t for t in registration.transforms]
    sights = [v.sight.moved(m) for v, m in zip(views, moved) if v.sight is not None]
    points, normals, counts = merge_views(
        [_transform(v.points, m) for v, m in zip(views, moved)],
        [v.sights @ m[:3, :3].T.astype(np.float32) for v, m in zip(views, moved)],
        config,
        sights if len(sights) == len(views) else None,
    )
    seconds["merge"] = time.perf_counter() - t0
    if len(points) < MIN_POINTS:
        raise FusionError(
            f"only {len(points)} points left after merging {len(views)} views (< {MIN_POINTS})"
        )

    finals = [t @ v.initial for t, v in zip(registration.transforms, views)]
    quality = _quality(views, registration.transforms, config.icp_distance)
    errors = _rotation_errors(views, finals, true_poses, read)
    reports = [
        ViewRegistration(v.index, fit, rmse, err)
        for v, (fit, rmse), err in zip(views, quality, errors)
    ]
    depth_views = spread(len(views))
    glimpses = tuple(
        ViewGlimpse(v.position, v.index, out @ f, subsample(_transform(v.points, m)),
                    *(acc.thumbs[k] if k in depth_views else (None, None)))
        for k, (v, m, f) in enumerate(zip(views, moved, finals))
    )
    seconds["total"] = time.perf_counter() - start
    known = [e for e in errors if e is not None]
    figures: dict[str, object] = {
        "mode": acc.mode,
        "unit": "m",
        "plane_normal": plane.normal.tolist(),
        "planes_in_first_view": acc.planes_seen,
        "plane_noise_m": plane.noise,
        "plane_clearance_m": acc.clearance,
        "depth_noise_m": acc.pixel_noise,
        "view_voxel_m": config.view_voxel,
        "icp_distance_m": config.icp_distance,
        "axis_point": np.asarray(axis_point).tolist(),
        "axis_from_motion": registration.axis_point is not None,
        "turn_sign": registration.turn_sign,
        "points": counts,
        "fitness_mean": float(np.mean([r.fitness for r in reports])),
        "rmse_mean_m": float(np.mean([r.rmse for r in reports])),
        "rotation_error_mean_deg": float(np.mean(known)) if known else None,
        "rotation_error_max_deg": float(np.max(known)) if known else None,
        "seconds": seconds,
        **registration.figures,
        "confidence": confidence.figures(),
        "warnings": warnings,
    }
    log.info("fused %d of %d frames (%s) into %d points", len(views), read, acc.mode, len(points))
    return FusedCloud(
        points=points,
        normals=normals,
        transform=out @ finals[0],
        views=reports,
        frames_read=read,
        frames_used=len(views),
        figures=figures,
        reference=views[0].position,
        glimpses=glimpses,
    )
