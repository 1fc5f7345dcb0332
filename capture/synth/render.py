"""Render a turntable scan of any mesh in memory with Open3D's ``RaycastingScene``.

Frames (all right-handed, metres):

* **object frame** (= the *turntable* frame, rotating with the disc): z up along the turntable
  axis, origin at the centre of the disc's top face. The ground-truth mesh lives here and every
  frame's ``pose`` maps camera coordinates into it, so fusing with the poses rebuilds the truth.
* **stand frame**: the same axes at turntable angle 0, fixed to the room; the tripod camera and
  the optional room parts (occluder, wall, table, clutter, hand: :mod:`capture.synth.room`)
  live here.
* **camera frame**: OpenCV convention (x right, y down, z forward); pixel ``(u, v)`` at depth
  ``z`` back-projects to ``((u - cx) z / fx, (v - cy) z / fy, z)``.

The turntable turns counter-clockwise seen from above: at angle ``a`` a point ``p`` of the
object is at ``Rz(a) p`` in the stand frame, so ``pose = Rz(-a) @ camera_to_stand``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from capture.errors import CaptureError
from capture.frames import DepthFrame, Intrinsics
from capture.synth.room import RoomPart, cylinder, room_parts
from capture.synth.sensor import SensorModel, apply_sensor, check_sensor

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class TurntableScene:
    """The simulated rig: camera on a tripod, object on a rotating disc, optional room parts."""

    views: int = 36
    """Frames per revolution, evenly spaced (set to ``len(angles)`` when ``angles`` is given)."""
    angles: tuple[float, ...] | None = None
    """Turntable angle of each view (degrees), for sparse or irregular sets; None: ``views``
    angles evenly spaced from ``start_deg``."""
    width: int = 640
    """Image width (pixels)."""
    height: int = 480
    """Image height (pixels)."""
    hfov_deg: float = 60.0
    """Horizontal field of view, used when ``fx`` is None."""
    fx: float | None = None
    """Focal length in pixels (None: from ``hfov_deg``)."""
    fy: float | None = None
    """Vertical focal length (None: same as fx)."""
    cx: float | None = None
    """Principal point x (None: image centre)."""
    cy: float | None = None
    """Principal point y (None: image centre)."""
    camera_distance: float = 0.5
    """Distance from the camera to the point it looks at (m)."""
    elevation_deg: float = 25.0
    """How far the camera looks down (degrees above the disc plane)."""
    look_at_height: float = 0.06
    """Height above the disc of the point the camera looks at (m)."""
    disc_radius: float = 0.15
    """Radius of the turntable disc (m); it is rendered, so fusion has to remove it."""
    disc_thickness: float = 0.02
    """Thickness of the disc (m); its top face is at z = 0."""
    disc: bool = True
    """Render the disc; False: the object alone in view (a range scan seen without support)."""
    object_size: float | None = 0.15
    """Scale the mesh so its largest extent is this (m); None keeps the mesh's own units (m)."""
    start_deg: float = 0.0
    """Turntable angle of the first frame."""
    seconds_per_view: float = 0.5
    """Time between frames, for timestamps."""
    color: bool = True
    """Also render a shaded colour image registered to the depth."""
    occluder: bool = False
    """Add a thin vertical pole between the camera and the object (fixed to the room)."""
    occluder_radius: float = 0.008
    """Radius of the pole (m)."""
    occluder_height: float = 0.08
    """Height of the pole's top above the disc (m)."""
    occluder_fraction: float = 0.4
    """Where the pole stands on the way from the turntable axis to the camera (0..1)."""
    occluder_offset: float = 0.03
    """Sideways offset of the pole along the camera's x axis (m)."""
    wall_distance: float | None = None
    """A wall behind the turntable, square to the camera's horizontal view, this far behind the
    turntable axis (m); None: no wall. Mind ``sensor.max_range``: a wall beyond it reads empty."""
    table_size: tuple[float, float] | None = None
    """Width (across the view) and depth (along it) of a table top under the turntable, centred
    on the axis (m); None: no table. Its top is parallel to the disc and larger than it."""
    table_drop: float = 0.0
    """How far the table top lies below the disc's bottom face (m); > 0 adds a turntable base
    (a narrower cylinder) between them."""
    clutter: int = 0
    """Boxes and cylinders standing beside the disc (on the table, if any), fixed to the room."""
    hand: bool = False
    """A hand (palm and forearm) reaching in from the camera's right, short of the object."""
    sensor: SensorModel = field(default_factory=SensorModel)
    """Noise model of the depth camera."""
    seed: int = 0
    """Seed of the sensor noise when no generator is passed."""

    def __post_init__(self) -> None:
        if self.angles is not None:
            angles = tuple(float(a) for a in self.angles)
            object.__setattr__(self, "angles", angles)
            object.__setattr__(self, "views", len(angles))


def check_scene(scene: TurntableScene) -> None:
    """Raise :class:`CaptureError` naming the first impossible setting of ``scene``."""
    if scene.views < 1:
        raise CaptureError(f"scene views must be >= 1, got {scene.views}")
    if scene.width < 8 or scene.height < 8:
        raise CaptureError(f"scene image must be at least 8x8, got {scene.width}x{scene.height}")
    if not 1.0 < scene.hfov_deg < 170.0:
        raise CaptureError(f"scene hfov_deg must be in (1, 170), got {scene.hfov_deg}")
    if scene.camera_distance <= 0 or scene.disc_radius <= 0 or scene.disc_thickness <= 0:
        raise CaptureError("scene camera_distance, disc_radius and disc_thickness must be > 0")
    if not -89.0 <= scene.elevation_deg <= 89.0:
        raise CaptureError(f"scene elevation_deg must be in [-89, 89], got {scene.elevation_deg}")
    if scene.object_size is not None and scene.object_size <= 0:
        raise CaptureError(f"scene object_size must be > 0 or None, got {scene.object_size}")
    if scene.angles is not None and not all(math.isfinite(a) for a in scene.angles):
        raise CaptureError("scene angles must be finite numbers (degrees)")
    if scene.wall_distance is not None and scene.wall_distance <= scene.disc_radius:
        raise CaptureError(
            f"scene wall_distance must be beyond the disc ({scene.disc_radius} m), got "
            f"{scene.wall_distance}"
        )
    if scene.table_size is not None and min(scene.table_size) <= 2 * scene.disc_radius:
        raise CaptureError(
            f"scene table_size must be larger than the disc (> {2 * scene.disc_radius} m each "
            f"way), got {scene.table_size}"
        )
    if scene.table_drop < 0 or scene.clutter < 0:
        raise CaptureError("scene table_drop and clutter must be >= 0")
    check_sensor(scene.sensor)


def scene_intrinsics(scene: TurntableScene) -> Intrinsics:
    """The pinhole camera of ``scene`` (no distortion)."""
    fx = scene.fx or scene.width / (2.0 * math.tan(math.radians(scene.hfov_deg) / 2.0))
    return Intrinsics(
        width=scene.width,
        height=scene.height,
        fx=float(fx),
        fy=float(scene.fy or fx),
        cx=float(scene.cx if scene.cx is not None else (scene.width - 1) / 2.0),
        cy=float(scene.cy if scene.cy is not None else (scene.height - 1) / 2.0),
    )


def rot_z(deg: float) -> np.ndarray:
    """(4, 4) rotation about +z by ``deg`` degrees."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def camera_to_stand(scene: TurntableScene) -> np.ndarray:
    """(4, 4) camera-to-stand transform of the tripod camera (it looks along +y, down)."""
    e = math.radians(scene.elevation_deg)
    target = np.array([0.0, 0.0, scene.look_at_height])
    centre = target + scene.camera_distance * np.array([0.0, -math.cos(e), math.sin(e)])
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = right, down, forward, centre
    return out


def turntable_angles(scene: TurntableScene) -> np.ndarray:
    """(N,) float64 turntable angle of each view in degrees, in [0, 360)."""
    if scene.angles is not None:
        return np.asarray(scene.angles, dtype=np.float64) % 360.0
    return (scene.start_deg + 360.0 * np.arange(scene.views) / scene.views) % 360.0


def true_poses(scene: TurntableScene) -> np.ndarray:
    """(N, 4, 4) float64 camera-to-object transform of each view."""
    cam = camera_to_stand(scene)
    return np.stack([rot_z(-a) @ cam for a in turntable_angles(scene)])


def place_on_disc(vertices: np.ndarray, object_size: float | None) -> np.ndarray:
    """Scale and move a mesh so it stands centred on the disc, bottom at z = 0.

    vertices: (V, 3) float, z up. Returns (V, 3) float64 in the object frame (m).
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    scale = 1.0 if object_size is None else object_size / float(np.max(hi - lo))
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return (v - centre) * scale


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> None:
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
        raise CaptureError(f"mesh vertices must be (V>=3, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 1:
        raise CaptureError(f"mesh faces must be (F>=1, 3), got {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise CaptureError("mesh faces index vertices that do not exist")
    if not np.all(np.isfinite(vertices)) or np.ptp(vertices, axis=0).max() <= 0:
        raise CaptureError("mesh vertices must be finite and not all equal")


def _tensor(array: np.ndarray):
    """``o3d.core.Tensor(array)``, its dtype and device by default (Open3D's stub wrongly
    makes them required)."""
    import open3d as o3d

    return o3d.core.Tensor(array)  # type: ignore[call-overload]


def _raycasting_scene(parts: list[tuple[np.ndarray, np.ndarray]]):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    ids = [
        scene.add_triangles(
            _tensor(np.ascontiguousarray(v, dtype=np.float32)),
            _tensor(np.ascontiguousarray(f, dtype=np.uint32)),
        )
        for v, f in parts
    ]
    return scene, ids


def _cast(scene, origin: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=-1)
    hit = scene.cast_rays(_tensor(rays.astype(np.float32)))
    return {k: hit[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_normals")}


def _pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions with z = 1, so that hit distance = depth."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    return np.stack(
        [(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=np.float64)],
        axis=-1,
    )


_OBJECT_RGB = np.array([0.85, 0.72, 0.55])
_DISC_RGB = (np.array([0.25, 0.25, 0.28]), np.array([0.75, 0.75, 0.78]))
_BACKGROUND = 30
_ROOM = -2
"""Geometry id of room part ``k`` in the rendered id image: ``_ROOM - k``."""

Mesh = tuple[np.ndarray, np.ndarray]


def render_turntable(
    vertices: np.ndarray,
    faces: np.ndarray,
    scene: TurntableScene | None = None,
    rng: np.random.Generator | None = None,
    progress: Progress | None = None,
) -> Iterator[DepthFrame]:
    """Yield one simulated :class:`DepthFrame` per turntable view, lazily.

    Args:
        vertices: (V, 3) float mesh vertices, z up; placed on the disc by :func:`place_on_disc`.
        faces: (F, 3) int triangle indices.
        scene: the rig (default :class:`TurntableScene`).
        rng: source of the sensor noise (default ``np.random.default_rng(scene.seed)``).
        progress: called as ``progress("render", done, total)`` after each frame.

    Frames carry depth in metres quantised to ``scene.sensor.depth_unit`` (0 = invalid), the
    intrinsics, ``timestamp = index * seconds_per_view``, ``turntable_deg``, the true
    camera-to-object ``pose`` and, when ``scene.color``, an RGB image. ``meta`` holds
    ``depth_unit`` and ``depth_raw`` ((H, W) uint16 counts).
    """
    scene = scene or TurntableScene()
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    check_scene(scene)
    _check_mesh(vertices, faces)
    obj = place_on_disc(vertices, scene.object_size)
    return render_views(scene, [(obj, faces)], rng, progress)


def render_views(
    scene: TurntableScene,
    objects: Sequence[Mesh],
    rng: np.random.Generator | None = None,
    progress: Progress | None = None,
    open_surfaces: bool = False,
    poses: np.ndarray | None = None,
    disc_poses: np.ndarray | None = None,
) -> Iterator[DepthFrame]:
    """Like :func:`render_turntable`, for meshes already in the object frame.

    Args:
        objects: one (vertices (V, 3), faces (F, 3)) mesh seen in every view, or one per view
            (e.g. a range scan per view, each registered into the object frame).
        open_surfaces: the meshes are open sheets (range scans) wound towards their scanner:
            a ray that meets a sheet from behind reads invalid, as the surface that would have
            hidden that side is missing.
        poses: (N, 4, 4) camera-to-object pose of each view when the object did not simply turn
            with the disc (it was moved between views); None: :func:`true_poses`. The camera
            and the room stay at ``camera_to_stand``; the frames' ``pose`` is this.
        disc_poses: (N, 4, 4) where the disc lies in the object frame in each view (it turned
            about its axis while the object moved on it); None: the disc frame is the object's.
    """
    check_scene(scene)
    if len(objects) not in (1, scene.views):
        raise CaptureError(f"need 1 or {scene.views} object meshes, got {len(objects)}")
    for name, given in (("poses", poses), ("disc_poses", disc_poses)):
        if given is not None and np.shape(given) != (scene.views, 4, 4):
            raise CaptureError(f"{name} must be ({scene.views}, 4, 4), got {np.shape(given)}")
    meshes = []
    for v, f in objects:
        meshes.append((np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)))
        _check_mesh(*meshes[-1])
    rng = rng if rng is not None else np.random.default_rng(scene.seed)
    reach = max(float(np.hypot(v[:, 0], v[:, 1]).max()) for v, _ in meshes)
    parts = room_parts(scene, reach)
    return _frames(scene, rng, progress, meshes, parts, open_surfaces, poses, disc_poses)


def _frames(scene, rng, progress, meshes, parts: list[RoomPart], open_surfaces: bool,
            poses: np.ndarray | None, disc_poses: np.ndarray | None):  # fmt: skip
    intr = scene_intrinsics(scene)
    rays_cam = _pixel_rays(intr)
    cam_stand = camera_to_stand(scene)
    unit = scene.sensor.depth_unit
    disc = cylinder(scene.disc_radius, -scene.disc_thickness, 0.0)
    moved = poses is not None
    poses = true_poses(scene) if poses is None else np.asarray(poses, dtype=np.float64)
    room, room_rgb = None, np.array([p.rgb for p in parts]).reshape(-1, 3)
    if parts:
        # The room does not move: one cast from the tripod serves every view.
        fixed, _ = _raycasting_scene([(p.vertices, p.faces) for p in parts])
        room = _cast(fixed, cam_stand[:3, 3], rays_cam @ cam_stand[:3, :3].T)
    rotating, disc_from_object = None, None
    for index, (deg, pose) in enumerate(zip(turntable_angles(scene), poses)):
        if rotating is None or len(meshes) > 1 or disc_poses is not None:
            view_disc = [disc] if scene.disc else []
            if disc_poses is not None and scene.disc:
                place = np.asarray(disc_poses[index], dtype=np.float64)
                view_disc = [(disc[0] @ place[:3, :3].T + place[:3, 3], disc[1])]
                disc_from_object = np.linalg.inv(place)
            rotating, ids = _raycasting_scene([meshes[index % len(meshes)], *view_disc])
            obj_id, disc_id = ids[0], (ids[1] if scene.disc else len(ids))  # no disc: no id
        dirs = rays_cam @ pose[:3, :3].T
        hit = _cast(rotating, pose[:3, 3], dirs)
        t, normal = hit["t_hit"], hit["primitive_normals"]
        gid = hit["geometry_ids"].astype(np.int64)
        if open_surfaces:
            behind = (gid == obj_id) & (np.einsum("hwc,hwc->hw", normal, dirs) > 0)
            t, gid = np.where(behind, np.inf, t), np.where(behind, -1, gid)
        if room is not None:
            nearer = room["t_hit"] < t
            t = np.where(nearer, room["t_hit"], t)
            gid = np.where(nearer, _ROOM - room["geometry_ids"].astype(np.int64), gid)
            # Room normals are in the stand frame: bring them to the object frame like the rays.
            to_obj = pose @ np.linalg.inv(cam_stand) if moved else rot_z(-deg)
            n_obj = room["primitive_normals"] @ to_obj[:3, :3].T
            normal = np.where(nearer[..., None], n_obj, normal)
        cos_inc = np.abs(np.einsum("hwc,hwc->hw", normal, dirs)) / np.linalg.norm(dirs, axis=-1)
        raw = apply_sensor(t, cos_inc, scene.sensor, rng)
        color = None
        if scene.color:
            color = _shade(pose, dirs, t, gid, cos_inc, (obj_id, disc_id), room_rgb,
                           disc_from_object)  # fmt: skip
        yield DepthFrame(
            depth=raw.astype(np.float32) * np.float32(unit),
            intrinsics=intr,
            timestamp=index * scene.seconds_per_view,
            index=index,
            color=color,
            turntable_deg=float(deg),
            pose=pose,
            meta={"depth_unit": unit, "depth_raw": raw},
        )
        if progress is not None:
            progress("render", index + 1, scene.views)


def _shade(pose, dirs, t, gid, cos_inc, ids, room_rgb, disc_from_object=None) -> np.ndarray:
    """(H, W, 3) uint8 colour: headlight Lambert shading, a sector pattern on the disc.

    ids: the (object, disc) geometry ids; disc_from_object: (4, 4) when the disc frame is not
    the object's (the pattern turns with the disc).
    """
    obj_id, disc_id = ids
    shade = (0.25 + 0.75 * cos_inc)[..., None]
    out = np.full((*t.shape, 3), _BACKGROUND / 255.0)
    is_obj, is_disc, is_room = gid == obj_id, gid == disc_id, (gid <= _ROOM) & np.isfinite(t)
    out[is_obj] = (_OBJECT_RGB * shade)[is_obj]
    pts = pose[:3, 3] + dirs * np.where(np.isfinite(t), t, 0.0)[..., None]
    if disc_from_object is not None:
        pts = pts @ disc_from_object[:3, :3].T + disc_from_object[:3, 3]
    sector = (np.floor(np.arctan2(pts[..., 1], pts[..., 0]) / (np.pi / 6)) % 2).astype(bool)
    disc_rgb = np.where(sector[..., None], _DISC_RGB[1], _DISC_RGB[0])
    out[is_disc] = (disc_rgb * shade)[is_disc]
    if is_room.any():
        part = np.clip(_ROOM - gid, 0, len(room_rgb) - 1)
        out[is_room] = (room_rgb[part] * shade)[is_room]
    return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)
