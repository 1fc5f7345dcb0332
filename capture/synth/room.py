"""The parts of a simulated turntable rig that stay put while the disc turns.

Everything here is a closed triangle mesh in the **stand frame** (see :mod:`capture.synth.render`:
z up along the turntable axis, origin at the centre of the disc's top face, the tripod camera on
the -y side looking towards +y). The parts are what makes a real recording harder than a disc on
an empty background: a wall behind the rig, a table top larger than the disc, clutter beside the
disc, a hand reaching in, a pole in front. None of them is the object's support plane except the
disc itself; fusion has to tell them apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from capture.synth.render import TurntableScene


@dataclass(frozen=True)
class RoomPart:
    """One fixed part: a closed mesh in the stand frame and the colour it is shaded with."""

    name: str
    vertices: np.ndarray
    """(V, 3) float64 stand-frame vertices (m)."""
    faces: np.ndarray
    """(F, 3) int64 triangles, wound outwards."""
    rgb: tuple[float, float, float]
    """Albedo in [0, 1]."""


def cylinder(radius: float, z0: float, z1: float, segments: int = 96) -> tuple:
    """Closed vertical cylinder about the z axis: (vertices (V, 3), faces (F, 3))."""
    a = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    bottom = np.column_stack([ring, np.full(segments, z0)])
    top = np.column_stack([ring, np.full(segments, z1)])
    verts = np.vstack([bottom, top, [[0, 0, z0], [0, 0, z1]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    cb, ct = 2 * segments, 2 * segments + 1
    faces = np.vstack(
        [
            np.column_stack([i, j, j + segments]),
            np.column_stack([i, j + segments, i + segments]),
            np.column_stack([np.full(segments, cb), j, i]),
            np.column_stack([np.full(segments, ct), i + segments, j + segments]),
        ]
    )
    return verts, faces


def box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned box from corner ``lo`` (3,) to ``hi`` (3,), faces wound outwards."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=float)
    verts = lo + corners * (hi - lo)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int64)
    return verts, faces


def _moved(mesh: tuple, rotation: np.ndarray, offset) -> tuple[np.ndarray, np.ndarray]:
    v, f = mesh
    return v @ np.asarray(rotation).T + np.asarray(offset, dtype=np.float64), f


def _yaw(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _tilt_to(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +z onto the unit vector ``direction``."""
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s, c = np.linalg.norm(axis), d[2]
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


_WALL_RGB = (0.80, 0.78, 0.72)
_TABLE_RGB = (0.55, 0.42, 0.30)
_BASE_RGB = (0.15, 0.15, 0.15)
_POLE_RGB = (0.2, 0.35, 0.8)
_CLUTTER_RGB = ((0.8, 0.2, 0.2), (0.2, 0.6, 0.3), (0.9, 0.8, 0.2), (0.5, 0.3, 0.7))
_HAND_RGB = (0.87, 0.66, 0.55)

# Clutter layout: (stand-frame bearing from the axis in degrees, 0 = the camera's right, 90 =
# straight behind; gap from the disc edge (m); kind; footprint (m); height (m)). The camera's
# side (bearings 200..340) stays free so that the clutter never hides the object.
_CLUTTER = (
    (15.0, 0.04, "box", 0.07, 0.10),
    (165.0, 0.05, "cylinder", 0.035, 0.14),
    (60.0, 0.08, "cylinder", 0.03, 0.08),
    (125.0, 0.07, "box", 0.09, 0.06),
    (-10.0, 0.12, "cylinder", 0.025, 0.12),
    (190.0, 0.10, "box", 0.06, 0.09),
    (90.0, 0.20, "box", 0.12, 0.18),
    (35.0, 0.18, "cylinder", 0.04, 0.05),
)


def support_height(scene: TurntableScene) -> float:
    """Height (stand frame) of what the turntable stands on: the table top, else the disc base."""
    return -scene.disc_thickness - (scene.table_drop if scene.table_size is not None else 0.0)


def room_parts(scene: TurntableScene, object_radius: float) -> list[RoomPart]:
    """The fixed parts ``scene`` asks for, in the stand frame, the occluder pole first.

    ``object_radius``: the object's largest horizontal distance from the axis (m), so that the
    hand stops short of it.
    """
    parts: list[RoomPart] = []
    floor = support_height(scene)
    if scene.occluder:
        parts.append(_pole(scene))
    if scene.wall_distance is not None:
        # A wall square to the camera's horizontal view, far wider and taller than the view.
        y = scene.wall_distance
        v, f = box(np.array([-6.0, y, -3.0]), np.array([6.0, y + 0.1, 4.0]))
        parts.append(RoomPart("wall", v, f, _WALL_RGB))
    if scene.table_size is not None:
        w, d = scene.table_size
        v, f = box(np.array([-w / 2, -d / 2, floor - 0.03]), np.array([w / 2, d / 2, floor]))
        parts.append(RoomPart("table", v, f, _TABLE_RGB))
        if scene.table_drop > 0:
            v, f = cylinder(0.8 * scene.disc_radius, floor, -scene.disc_thickness, 64)
            parts.append(RoomPart("turntable base", v, f, _BASE_RGB))
    for i in range(scene.clutter):
        parts.append(_clutter_item(scene, i, floor))
    if scene.hand:
        parts.extend(_hand(scene, object_radius))
    return parts


def _pole(scene: TurntableScene) -> RoomPart:
    from capture.synth.render import camera_to_stand

    cam = camera_to_stand(scene)
    d = cam[:2, 3] * scene.occluder_fraction + cam[:2, 0] * scene.occluder_offset
    v, f = cylinder(scene.occluder_radius, -scene.disc_thickness, scene.occluder_height, 24)
    return RoomPart("pole", v + np.array([d[0], d[1], 0.0]), f, _POLE_RGB)


def _clutter_item(scene: TurntableScene, i: int, floor: float) -> RoomPart:
    bearing, gap, kind, size, height = _CLUTTER[i % len(_CLUTTER)]
    gap += 0.25 * (i // len(_CLUTTER))  # further rings when asked for more than the layout holds
    reach = scene.disc_radius + gap + size / (2 if kind == "box" else 1)
    a = math.radians(bearing)
    at = np.array([reach * math.cos(a), reach * math.sin(a), floor])
    if kind == "box":
        half = np.array([size / 2, 0.4 * size, 0.0])
        mesh = box(-half, half + np.array([0.0, 0.0, height]))
        v, f = _moved(mesh, _yaw(bearing + 20.0), at)
    else:
        v, f = cylinder(size, 0.0, height, 48)
        v = v + at
    return RoomPart(f"clutter {i}", v, f, _CLUTTER_RGB[i % len(_CLUTTER_RGB)])


def _hand(scene: TurntableScene, object_radius: float) -> list[RoomPart]:
    """A forearm (tilted cylinder) and a palm (flat box) coming in from the camera's right."""
    reach = max(object_radius, scene.disc_radius) + 0.03
    height = scene.look_at_height + 0.02
    palm_v, palm_f = box(np.array([0.0, -0.045, -0.04]), np.array([0.02, 0.045, 0.05]))
    palm = RoomPart("palm", palm_v + np.array([reach, -0.02, height]), palm_f, _HAND_RGB)
    # The forearm leaves the palm outwards and down, towards the camera's right edge.
    direction = np.array([1.0, -0.25, -0.35])
    length = 0.35
    arm_v, arm_f = cylinder(0.03, 0.0, length, 32)
    start = np.array([reach + 0.02, -0.02, height])
    arm_v, arm_f = _moved((arm_v, arm_f), _tilt_to(direction), start)
    return [palm, RoomPart("forearm", arm_v, arm_f, _HAND_RGB)]
