"""Synthetic turntable recordings: an in-memory renderer, a sensor model and bag writers."""

from __future__ import annotations

from capture.synth.render import (
    TurntableScene,
    camera_to_stand,
    place_on_disc,
    render_turntable,
    render_views,
    scene_intrinsics,
    true_poses,
    turntable_angles,
)
from capture.synth.sensor import SensorModel, apply_sensor

__all__ = [
    "SensorModel",
    "TurntableScene",
    "apply_sensor",
    "camera_to_stand",
    "place_on_disc",
    "render_turntable",
    "render_views",
    "scene_intrinsics",
    "true_poses",
    "turntable_angles",
]
