"""Settings of the fusion stage: one frozen dataclass, every field documented with a default."""

from __future__ import annotations

from dataclasses import dataclass

from capture.errors import FusionError


@dataclass(frozen=True)
class FusionConfig:
    """How :func:`capture.fusion.fuse` turns turntable views into one point cloud (metres)."""

    points_target: int = 2500
    """Number of points in the fused cloud (farthest-point sampled)."""
    min_depth: float | None = None
    """Ignore pixels nearer than this (m); None: no limit."""
    max_depth: float | None = None
    """Ignore pixels farther than this (m); None: no limit."""
    roi: tuple[int, int, int, int] | None = None
    """Pixel region of interest (x0, y0, x1, y1), end-exclusive; None: the whole image. Pixels
    outside are ignored, and the object is looked for nearest the region's middle."""
    edge_jump: float = 0.012
    """Drop pixels whose depth differs from a 4-neighbour's by more than this (m): flying pixels."""
    view_voxel: float = 0.002
    """Voxel size each view is averaged to before registration (m)."""
    register_voxel: float = 0.004
    """Voxel size of the sparser copy of each view that registration works on (m)."""
    adapt_to_noise: bool = True
    """Coarsen voxels and widen ICP when the disc shows more depth noise (2 sigma, 3 sigma)."""
    plane_voxel: float = 0.005
    """Voxel size of the first view when fitting the turntable plane (m)."""
    plane_distance: float = 0.004
    """RANSAC inlier distance of the turntable plane (m)."""
    plane_iterations: int = 500
    """RANSAC iterations for the turntable plane."""
    plane_clearance: float = 0.004
    """Keep points at least this far above the plane (m); raised to 3 sigma of the plane's noise."""
    max_height: float = 0.6
    """Drop points higher than this above the plane (m)."""
    max_radius: float = 0.4
    """Drop points farther than this from the first guess of the axis, per view (m)."""
    component_cell: float = 0.01
    """Cell size of the footprint grid that separates the object from clutter (m)."""
    component_min_points: int = 3
    """Footprint cells holding fewer points than this count as empty (stray pixels)."""
    min_view_points: int = 100
    """A view with fewer object points than this after the crops is skipped."""
    use_poses: bool = True
    """Use ``frame.pose`` (camera-to-world) as the initial registration when every frame has one."""
    refine_poses: bool = True
    """Refine pose-initialised registrations by a joint multi-view ICP."""
    level_window: float = 0.04
    """Poses: look for each view's own disc within this distance of the common plane (m)."""
    level_max_deg: float = 10.0
    """Poses: a view's disc tilted more than this from the common plane is not trusted."""
    pose_prior_deg: float = 1.0
    """How far (1 sigma, degrees) recorded poses may rotate while refined."""
    pose_prior_m: float = 0.005
    """How far (1 sigma, m) recorded poses may shift while refined."""
    use_turntable: bool = True
    """Use ``frame.turntable_deg`` when every frame has one (and no poses are used)."""
    turntable_direction: str = "auto"
    """Sense of positive turntable angles seen from above: "ccw", "cw" or "auto" (from ICP)."""
    axis_pair_deg: float = 30.0
    """Turntable mode: the axis is also located from ICP of views about this far apart."""
    icp_distance: float = 0.006
    """Final correspondence distance of point-to-plane ICP (m); a coarse pass uses 2.5x this."""
    icp_iterations: int = 30
    """Iterations of each ICP pass."""
    max_step_deg: float = 180.0
    """ICP mode: largest turn between neighbouring views searched for the initial guess (180:
    the whole circle, for sparse scans whose views may be up to a quarter turn apart or more)."""
    trust_angles: bool = True
    """Recorded turntable angles are exact (a stepper rig): registration only locates the axis.
    False (angles given by hand, a timed rig): they are a first guess that ICP refines."""
    angle_window_deg: float = 20.0
    """Angles taken as a first guess: how far each turn is searched around the one they give."""
    scan_step_deg: float = 3.0
    """ICP mode: angular step of that search."""
    loop_closure_deg: float = 20.0
    """ICP mode: views this close in angle (at least 1.5 steps) but not neighbours get an edge."""
    loop_search_deg: float = 30.0
    """ICP mode: how far the neighbour chain may have drifted when looking for loop closures."""
    loop_min_fitness: float = 0.3
    """ICP mode: a loop closure whose ICP fitness (overlap share) is below this is dropped."""
    constrain_to_axis: bool = True
    """ICP mode (fixed camera): keep only each view's turn about the fitted turntable axis."""
    refine_iterations: int = 6
    """ICP mode: rounds of the joint multi-view refinement of the turns and axis (0: none)."""
    min_support_views: int = 2
    """Keep merged points seen (within 2 voxels) by at least this many views besides their own."""
    merge_voxel: float = 0.002
    """Voxel size of the merged cloud before outlier removal and sampling (m)."""
    outlier_neighbors: int = 20
    """Neighbours of the statistical outlier removal."""
    outlier_std: float = 2.0
    """Standard-deviation ratio of the statistical outlier removal."""
    surface_neighbors: int = 16
    """Neighbours of the local plane fitted at each merged point (its normal; smoothing)."""
    smooth_surface: bool = True
    """Move each merged point onto its local plane, taking the sensor noise off the surface."""
    normals: bool = True
    """Return per-point normals (oriented towards the cameras that saw the points)."""

    def __post_init__(self) -> None:
        _check_config(self)


def _check_config(config: FusionConfig) -> None:
    """Raise :class:`FusionError` naming the first field that cannot work."""
    positive = (
        "view_voxel", "register_voxel", "plane_voxel", "plane_distance", "max_height",
        "max_radius", "component_cell", "icp_distance", "max_step_deg", "axis_pair_deg",
        "scan_step_deg", "angle_window_deg", "merge_voxel", "outlier_std", "edge_jump",
        "pose_prior_deg", "pose_prior_m", "level_window", "level_max_deg",
    )  # fmt: skip
    for name in positive:
        value = getattr(config, name)
        if not value > 0:
            raise FusionError(f"fusion {name} must be > 0, got {value}")
    counts = (
        "points_target", "plane_iterations", "component_min_points", "min_view_points",
        "icp_iterations", "outlier_neighbors", "surface_neighbors",
    )  # fmt: skip
    for name in counts:
        value = getattr(config, name)
        if not isinstance(value, int) or value < 1:
            raise FusionError(f"fusion {name} must be an integer >= 1, got {value!r}")
    if not isinstance(config.refine_iterations, int) or config.refine_iterations < 0:
        raise FusionError(
            f"fusion refine_iterations must be an integer >= 0, got {config.refine_iterations!r}"
        )
    if config.plane_clearance < 0 or config.loop_closure_deg < 0 or config.min_support_views < 0:
        raise FusionError(
            "fusion plane_clearance, loop_closure_deg, min_support_views must be >= 0"
        )
    for name in ("min_depth", "max_depth"):
        value = getattr(config, name)
        if value is not None and not value > 0:
            raise FusionError(f"fusion {name} must be > 0 or None, got {value}")
    if (
        config.min_depth is not None
        and config.max_depth is not None
        and config.min_depth >= config.max_depth
    ):
        raise FusionError(
            f"fusion min_depth {config.min_depth} must be below max_depth {config.max_depth}"
        )
    if config.roi is not None:
        roi = tuple(config.roi)
        if len(roi) != 4 or not all(isinstance(v, int) and v >= 0 for v in roi):
            raise FusionError(f"fusion roi must be 4 integers x0,y0,x1,y1 >= 0, got {config.roi}")
        if roi[2] <= roi[0] or roi[3] <= roi[1]:
            raise FusionError(f"fusion roi x1,y1 must exceed x0,y0, got {config.roi}")
    if config.turntable_direction not in ("auto", "ccw", "cw"):
        raise FusionError(
            f"fusion turntable_direction must be 'auto', 'ccw' or 'cw', "
            f"got {config.turntable_direction!r}"
        )
