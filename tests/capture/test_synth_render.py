"""The in-memory turntable renderer: geometry against the true mesh, poses, sensor effects."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from capture.errors import CaptureError
from capture.synth import (
    SensorModel,
    TurntableScene,
    apply_sensor,
    place_on_disc,
    render_turntable,
    true_poses,
)
from capture.synth.shapes import blob, superquadric

SMALL = {"views": 4, "width": 160, "height": 120}


def _object_points(frame) -> np.ndarray:
    """(N, 3) valid pixels of ``frame`` back-projected into the object frame with its pose."""
    k = frame.intrinsics
    v, u = np.nonzero(frame.valid_mask)
    z = frame.depth[v, u].astype(np.float64)
    cam = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    return cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]


def _distance_to(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_ideal_frames_lie_on_the_mesh_or_the_disc():
    v, f = blob(subdivisions=3)
    scene = TurntableScene(**SMALL, sensor=SensorModel.ideal(depth_unit=0.0001))
    frames = list(render_turntable(v, f, scene))
    obj = place_on_disc(v, scene.object_size)
    assert len(frames) == 4
    for frame in frames:
        pts = _object_points(frame)
        on_object = pts[:, 2] > 1e-3
        assert on_object.sum() > 300
        # Quantisation to 0.1 mm along the ray is the only error.
        assert np.percentile(_distance_to(obj, f, pts[on_object]), 99) < 2e-4
        disc = pts[~on_object]
        assert np.all(np.hypot(disc[:, 0], disc[:, 1]) < scene.disc_radius + 1e-3)
        assert np.all(disc[:, 2] > -scene.disc_thickness - 1e-3)


def test_frames_carry_angles_poses_timestamps_and_colour():
    v, f = superquadric(subdivisions=2)
    scene = TurntableScene(**SMALL, start_deg=10.0, seconds_per_view=0.25)
    frames = list(render_turntable(v, f, scene))
    np.testing.assert_allclose([fr.turntable_deg for fr in frames], [10, 100, 190, 280])
    np.testing.assert_allclose([fr.timestamp for fr in frames], [0, 0.25, 0.5, 0.75])
    for fr, pose in zip(frames, true_poses(scene)):
        np.testing.assert_allclose(fr.pose, pose)
        np.testing.assert_allclose(fr.pose[:3, :3] @ fr.pose[:3, :3].T, np.eye(3), atol=1e-12)
        assert fr.color is not None and fr.color.shape == (120, 160, 3)
        assert fr.depth.dtype == np.float32 and fr.depth.shape == (120, 160)
        raw = fr.meta["depth_raw"]
        np.testing.assert_allclose(fr.depth, raw * scene.sensor.depth_unit, rtol=1e-6)
    # The camera stays put while the object turns: its centre circles the axis at one height.
    centres = np.stack([fr.pose[:3, 3] for fr in frames])
    np.testing.assert_allclose(np.hypot(centres[:, 0], centres[:, 1]), np.hypot(*centres[0, :2]))
    np.testing.assert_allclose(centres[:, 2], centres[0, 2])


def test_noise_is_seeded():
    v, f = superquadric(subdivisions=3)
    a = [fr.depth for fr in render_turntable(v, f, TurntableScene(**SMALL, seed=3))]
    b = [fr.depth for fr in render_turntable(v, f, TurntableScene(**SMALL, seed=3))]
    c = [fr.depth for fr in render_turntable(v, f, TurntableScene(**SMALL, seed=4))]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("z", [0.4, 0.8])
def test_noise_sigma_grows_with_depth_squared(z):
    model = SensorModel(depth_unit=0.0001, flying_prob=0.0, dropout_prob=0.0)
    plane = np.full((200, 200), z)
    raw = apply_sensor(plane, np.ones_like(plane), model, np.random.default_rng(0))
    sigma = np.std(raw * model.depth_unit)
    expected = model.noise_sigma0 + model.noise_k * z**2
    assert abs(sigma - expected) < 0.05 * expected
    assert abs(np.mean(raw * model.depth_unit) - z) < 1e-4


def test_grazing_pixels_are_invalid():
    model = SensorModel.ideal()
    cos = np.cos(np.deg2rad(np.array([[0.0, 60.0, 89.95]])))
    raw = apply_sensor(np.full((1, 3), 0.5), cos, model, np.random.default_rng(0))
    np.testing.assert_array_equal(raw, [[5000, 5000, 0]])


def test_dropouts_flying_pixels_and_range():
    v, f = superquadric(subdivisions=3)
    ideal = next(render_turntable(v, f, TurntableScene(**SMALL, sensor=SensorModel.ideal())))
    lossy = TurntableScene(**SMALL, sensor=SensorModel(dropout_prob=0.3, flying_prob=0.0))
    noisy = next(render_turntable(v, f, lossy))
    frac = noisy.valid_mask.sum() / ideal.valid_mask.sum()
    assert 0.6 < frac < 0.8
    flying = TurntableScene(**SMALL, sensor=SensorModel(flying_prob=1.0, dropout_prob=0.0))
    fly = next(render_turntable(v, f, flying))
    assert (fly.valid_mask & ~ideal.valid_mask).sum() > 20  # pixels hanging off silhouettes
    short = TurntableScene(**SMALL, sensor=SensorModel(max_range=0.3))
    assert not next(render_turntable(v, f, short)).valid_mask.any()


def test_occluder_hides_part_of_the_object():
    v, f = superquadric(subdivisions=3)
    base = TurntableScene(**SMALL, sensor=SensorModel.ideal())
    plain = next(render_turntable(v, f, base))
    scene = TurntableScene(**SMALL, sensor=SensorModel.ideal(), occluder=True)
    occl = next(render_turntable(v, f, scene))
    nearer = occl.valid_mask & plain.valid_mask & (occl.depth < plain.depth - 0.05)
    assert nearer.sum() > 30


def test_underside_is_never_seen():
    v, f = superquadric(exponent=6.0, subdivisions=3)
    scene = TurntableScene(**{**SMALL, "views": 6}, sensor=SensorModel.ideal())
    pts = np.vstack([_object_points(fr) for fr in render_turntable(v, f, scene)])
    inside = np.hypot(pts[:, 0], pts[:, 1]) < 0.02
    assert not np.any(inside & (pts[:, 2] < 0.02))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"views": 0}, "views must be >= 1"),
        ({"width": 4}, "at least 8x8"),
        ({"sensor": SensorModel(depth_unit=0.0001, max_range=10.0)}, "does not fit 16 bits"),
        ({"sensor": SensorModel(dropout_prob=2.0)}, "dropout_prob"),
    ],
)
def test_bad_scene_is_rejected(kwargs, match):
    v, f = superquadric(subdivisions=1)
    with pytest.raises(CaptureError, match=match):
        render_turntable(v, f, TurntableScene(**kwargs))


def test_bad_mesh_is_rejected():
    v, f = superquadric(subdivisions=1)
    with pytest.raises(CaptureError, match="faces index vertices"):
        render_turntable(v, f + len(v), TurntableScene(**SMALL))
