"""Scene options of the renderer: wall, table, clutter and hand fixed to the room; angle lists."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from capture.errors import CaptureError
from capture.sources import open_source
from capture.synth import SensorModel, TurntableScene, camera_to_stand, render_turntable
from capture.synth.__main__ import main
from capture.synth.render import rot_z, true_poses
from capture.synth.room import room_parts, support_height
from capture.synth.shapes import blob
from capture.synth.truth import load_truth

# The rig: a 100 mm object on a 120 mm disc, the camera 0.45 m away, 20 degrees up.
RIG = {
    "width": 160,
    "height": 120,
    "camera_distance": 0.45,
    "elevation_deg": 20.0,
    "object_size": 0.1,
    "disc_radius": 0.06,
    "color": False,
    "sensor": SensorModel.ideal(depth_unit=0.0001),
}


@pytest.fixture(scope="module")
def mesh():
    return blob(subdivisions=3)


def _stand_points(frame, scene) -> np.ndarray:
    """(H, W, 3) each pixel back-projected into the stand (room) frame; NaN where invalid."""
    k = frame.intrinsics
    v, u = np.mgrid[: k.height, : k.width]
    z = np.where(frame.valid_mask, frame.depth.astype(np.float64), np.nan)
    cam = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=-1)
    c2s = camera_to_stand(scene)
    return cam @ c2s[:3, :3].T + c2s[:3, 3]


def _render(mesh, **kwargs):
    scene = TurntableScene(**{**RIG, **kwargs})
    return scene, list(render_turntable(*mesh, scene))


def test_defaults_add_nothing_to_the_room():
    assert room_parts(TurntableScene(), 0.1) == []
    assert [p.name for p in room_parts(TurntableScene(occluder=True), 0.1)] == ["pole"]


def test_wall_fills_the_background_behind_the_turntable(mesh):
    wide = replace(RIG["sensor"], max_range=4.0)
    scene, (frame,) = _render(mesh, views=1, wall_distance=1.6, sensor=wide)
    pts = _stand_points(frame, scene)
    on_wall = np.abs(pts[..., 1] - 1.6) < 1e-3
    # Above the disc's horizon every pixel sees the wall, 1.6 m behind the axis.
    assert on_wall[:20].mean() > 0.99
    assert on_wall.mean() > 0.4
    _, (bare,) = _render(mesh, views=1)
    assert not (_stand_points(bare, scene)[..., 1] > 0.5).any()


def test_a_wall_beyond_the_sensor_range_reads_empty(mesh):
    scene, (frame,) = _render(mesh, views=1, wall_distance=1.6)  # max_range 1.5 m
    assert not (_stand_points(frame, scene)[..., 1] > 1.5).any()


@pytest.mark.parametrize("drop", [0.0, 0.04])
def test_table_top_is_a_plane_under_the_disc_larger_than_it(mesh, drop):
    scene, frames = _render(mesh, views=2, table_size=(1.0, 0.7), table_drop=drop)
    pts = _stand_points(frames[0], scene).reshape(-1, 3)
    pts = pts[np.isfinite(pts[:, 2])]
    top = support_height(scene)
    assert top == pytest.approx(-scene.disc_thickness - drop)
    on_table = np.abs(pts[:, 2] - top) < 1e-3
    r = np.hypot(pts[:, 0], pts[:, 1])
    # The table is seen all round the disc and far beyond it, and it is parallel to the disc.
    assert on_table.sum() > 5 * ((np.abs(pts[:, 2]) < 1e-3) & (r < scene.disc_radius)).sum()
    assert r[on_table].max() > 4 * scene.disc_radius
    assert np.all(np.abs(pts[on_table, :2]) <= np.array([0.5, 0.35]) + 1e-3)
    # A dropped table leaves a turntable base between the two planes in view.
    between = (pts[:, 2] < -scene.disc_thickness - 1e-3) & (pts[:, 2] > top + 1e-3)
    assert between.any() == (drop > 0)


def test_clutter_stands_on_the_table_beside_the_disc_and_does_not_turn(mesh):
    scene, frames = _render(mesh, views=4, table_size=(1.0, 0.7), clutter=4)
    top = support_height(scene)
    first = _stand_points(frames[0], scene)
    r = np.hypot(first[..., 0], first[..., 1])
    clutter = (first[..., 2] > top + 0.005) & (r > scene.disc_radius + 0.02)
    assert clutter.sum() > 300
    assert np.nanmax(first[clutter][:, 2]) > top + 0.05  # boxes and cylinders, not a plane
    # Fixed to the room: where the object hides none of it, the clutter reads the same in
    # every view.
    steady = clutter & (r > scene.disc_radius + 0.06)
    for frame in frames[1:]:
        pts = _stand_points(frame, scene)
        seen = steady & (np.hypot(pts[..., 0], pts[..., 1]) > scene.disc_radius + 0.06)
        assert seen.sum() > 0.8 * steady.sum()
        np.testing.assert_array_equal(frame.depth[seen], frames[0].depth[seen])
    # The object (inside the disc radius, above it) turns: its pixels change.
    obj = (first[..., 2] > 0.005) & (r < scene.disc_radius)
    assert obj.sum() > 100 and not np.array_equal(frames[1].depth[obj], frames[0].depth[obj])


def test_hand_reaches_in_beside_the_object_without_touching_it(mesh):
    scene, (frame,) = _render(mesh, views=1, hand=True)
    _, (bare,) = _render(mesh, views=1)
    pts = _stand_points(frame, scene)
    added = frame.valid_mask & ~bare.valid_mask
    assert added.sum() > 200
    hand = pts[added]
    assert hand[:, 0].min() > 0.03 and np.median(hand[:, 2]) > 0.0  # to the right, raised
    # The object's own pixels are untouched.
    both = frame.valid_mask & bare.valid_mask
    assert np.mean(frame.depth[both] == bare.depth[both]) > 0.95


def test_angle_list_gives_sparse_irregular_views(mesh):
    angles = (0.0, 34.0, 90.0, 180.0, 270.0, 315.0)
    scene = TurntableScene(**{**RIG, "width": 64, "height": 48}, angles=angles)
    assert scene.views == 6
    frames = list(render_turntable(*mesh, scene))
    np.testing.assert_allclose([f.turntable_deg for f in frames], angles)
    cam = camera_to_stand(scene)
    for f, a, pose in zip(frames, angles, true_poses(scene)):
        np.testing.assert_allclose(f.pose, rot_z(-a) @ cam)
        np.testing.assert_allclose(pose, f.pose)
    wrapped = TurntableScene(**{**RIG, "width": 32, "height": 24}, angles=(-45.0, 400.0))
    np.testing.assert_allclose([f.turntable_deg for f in render_turntable(*mesh, wrapped)],
                               [315.0, 40.0])  # fmt: skip


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"wall_distance": 0.05}, "wall_distance must be beyond the disc"),
        ({"table_size": (0.2, 1.0)}, "table_size must be larger than the disc"),
        ({"clutter": -1}, "clutter must be >= 0"),
        ({"angles": (0.0, float("nan"))}, "angles must be finite"),
    ],
)
def test_bad_scene_options_are_rejected(mesh, kwargs, match):
    with pytest.raises(CaptureError, match=match):
        render_turntable(*mesh, TurntableScene(**kwargs))


def test_cli_scene_flags_and_a_recording_without_angles(tmp_path, capsys):
    out = tmp_path / "room.bag"
    args = ["blob", "-o", str(out), "--size", "80x60", "--angles", "0,45,90",
            "--wall", "1.6", "--table", "--clutter", "3", "--hand", "--no-angles",
            "--depth-unit", "0.0001", "--disc-radius", "0.06", "--noise", "none"]  # fmt: skip
    assert main(args) == 0
    assert "3 views" in capsys.readouterr().out
    with open_source(out) as src:
        frames = list(src.frames())
    assert [f.turntable_deg for f in frames] == [None, None, None]
    # The wall (about 2 m away: within the 4 m range --wall picks) is in the recording.
    assert max(float(np.nanmax(f.depth)) for f in frames) > 1.9
    np.testing.assert_allclose(load_truth(out).turntable_deg, [0, 45, 90])
    assert main(["blob", "-o", str(tmp_path / "x.bag"), "--angles", "0,a"]) == 1
    assert "error: --angles" in capsys.readouterr().err
