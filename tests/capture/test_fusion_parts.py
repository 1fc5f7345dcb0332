"""The pieces of fusion against naive references and closed-form cases."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import FusionError
from capture.frames import Intrinsics
from capture.fusion.backproject import backproject, undistort_normalised, valid_depth_mask
from capture.fusion.merge import project_to_surface, view_support
from capture.fusion.turntable import (
    Plane,
    axis_from_motions,
    disc_circle,
    fit_plane,
    footprint_component,
    output_transform,
    rotation_about_axis,
    rotation_between,
    signed_turn_deg,
)

K = Intrinsics(width=7, height=5, fx=50.0, fy=60.0, cx=3.2, cy=1.9)


def test_backproject_matches_a_pixel_loop() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.0, (5, 7)).astype(np.float32)
    depth[1, 2], depth[3, 4] = 0.0, np.nan
    expected = [
        ((u - K.cx) * depth[v, u] / K.fx, (v - K.cy) * depth[v, u] / K.fy, depth[v, u])
        for v in range(5)
        for u in range(7)
        if np.isfinite(depth[v, u]) and depth[v, u] > 0
    ]
    assert np.allclose(backproject(depth, K), np.array(expected), atol=1e-6)


def test_depth_limits_and_flying_pixels() -> None:
    depth = np.full((5, 7), 0.5, dtype=np.float32)
    depth[2, 3] = 0.56  # a pixel floating between foreground and background
    depth[0, 0] = 2.0
    mask = valid_depth_mask(depth, min_depth=0.2, max_depth=1.0, edge_jump=0.02)
    assert not mask[0, 0]  # beyond max_depth
    assert not mask[2, 3]  # jumps from all its neighbours
    assert not mask[1, 3] and not mask[2, 2]  # and its neighbours lose it to the jump
    assert mask[4, 6] and mask.sum() == 35 - 1 - 5
    assert backproject(depth, K, max_depth=0.4).shape == (0, 3)


def test_undistortion_inverts_the_forward_model() -> None:
    k1, k2, p1, p2, k3 = -0.2, 0.05, 0.001, -0.002, 0.01
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 9), np.linspace(-0.4, 0.4, 7))
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    xu, yu = undistort_normalised(xd, yd, "plumb_bob", (k1, k2, p1, p2, k3), iterations=20)
    assert np.allclose(xu, x, atol=1e-6) and np.allclose(yu, y, atol=1e-6)


def test_depth_shape_is_checked() -> None:
    with pytest.raises(FusionError, match="depth image is 6x5 but the intrinsics are for 7x5"):
        backproject(np.ones((5, 6)), K)


def _disc_points(rng, centre, radius, n, notch=True):
    r = radius * np.sqrt(rng.random(n))
    a = rng.uniform(0, 2 * np.pi, n)
    pts = np.column_stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)])
    if notch:  # the object's shadow takes a bite out of the far rim
        pts = pts[~((np.abs(a - 1.5) < 0.5) & (r > 0.3 * radius))]
    return pts


def test_plane_fit_and_its_orientation() -> None:
    rng = np.random.default_rng(1)
    disc = _disc_points(rng, (0, 0), 0.15, 3000)
    flat = np.column_stack([disc, rng.normal(0, 5e-4, len(disc))])
    clutter = rng.uniform([-0.05, -0.05, 0.01], [0.05, 0.05, 0.15], (800, 3))
    tilt = rotation_about_axis(np.zeros(3), np.array([1.0, 0.0, 0.0]), 30.0)
    pts = np.vstack([flat, clutter]) @ tilt[:3, :3].T + [0.0, 0.0, 0.5]
    plane, inliers = fit_plane(pts, 0.003, 300, viewpoint=np.array([0.0, 0.0, 0.0]))
    normal = tilt[:3, :3] @ [0.0, 0.0, 1.0]
    normal = normal if normal @ (-pts.mean(0)) > 0 else -normal  # towards the viewpoint
    assert np.degrees(np.arccos(min(1.0, plane.normal @ normal))) < 0.5
    assert inliers[: len(flat)].mean() > 0.95 and inliers[len(flat) :].mean() < 0.05
    assert plane.heights(np.zeros((1, 3)))[0] > 0
    assert 3e-4 < plane.noise < 8e-4


def test_disc_centre_despite_the_shadow() -> None:
    rng = np.random.default_rng(2)
    centre, radius, _ = disc_circle(_disc_points(rng, (0.03, -0.02), 0.15, 4000))
    assert np.linalg.norm(centre - [0.03, -0.02]) < 2e-3
    assert abs(radius - 0.15) < 3e-3


def test_footprint_picks_the_blob_near_the_hint() -> None:
    rng = np.random.default_rng(3)
    obj = rng.normal([0.0, 0.0], 0.03, (2000, 2))
    pole = rng.normal([0.2, 0.05], 0.005, (300, 2))
    stray = rng.uniform(-0.3, 0.3, (40, 2))
    coords = np.vstack([obj, pole, stray])
    near_pole = footprint_component(coords, 0.01, 3, hint=np.array([0.19, 0.05]))
    assert near_pole[2000:2300].mean() > 0.97 and not near_pole[:2000].any()
    largest = footprint_component(coords, 0.01, 3)
    assert largest[:2000].mean() > 0.9 and not largest[2000:2300].any()
    assert largest[2300:].mean() < 0.5  # isolated strays are no cells of the object


def test_rotation_helpers_agree() -> None:
    axis = np.array([0.1, -0.9, -0.4])
    axis /= np.linalg.norm(axis)
    t = rotation_about_axis(np.array([0.0, 0.05, 0.5]), axis, 37.0)
    assert signed_turn_deg(t, axis) == pytest.approx(37.0)
    assert signed_turn_deg(t, -axis) == pytest.approx(-37.0)
    assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3))
    a, b = np.array([0.0, 0.0, 1.0]), axis
    assert np.allclose(rotation_between(a, b) @ a, b)
    assert np.allclose(rotation_between(a, -a) @ a, -a)


def test_axis_from_turns_about_it() -> None:
    plane = Plane(normal=np.array([0.0, -0.9, -0.43]) / np.hypot(0.9, 0.43), offset=0.3, noise=0)
    centre = plane.from_2d(np.array([0.02, -0.01]))
    motions = [rotation_about_axis(centre, plane.normal, a) for a in (10.0, -20.0, 30.0, 0.5)]
    found = axis_from_motions(motions, plane)
    assert np.linalg.norm(found - centre) < 1e-9
    assert axis_from_motions([np.eye(4)], plane) is None


def test_output_frame_is_upright_and_centred() -> None:
    plane = Plane(normal=np.array([0.0, -0.906, -0.423]) / np.hypot(0.906, 0.423), offset=0.2,
                  noise=0.0)  # fmt: skip
    centre = plane.from_2d(np.array([0.01, 0.03]))
    out = output_transform(plane, centre, np.array([1.0, 0.0, 0.0]), turn_deg=25.0)
    assert np.allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3))
    assert np.allclose(out[:3, :3] @ centre + out[:3, 3], 0.0, atol=1e-12)
    assert np.allclose(out[:3, :3] @ plane.normal, [0.0, 0.0, 1.0])
    # The camera's x axis lies flat on the disc, turned back by the turntable angle.
    x_out = out[:3, :3] @ [1.0, 0.0, 0.0]
    assert np.degrees(np.arctan2(x_out[1], x_out[0])) == pytest.approx(-25.0)


def test_view_support_rejects_what_only_one_view_saw() -> None:
    rng = np.random.default_rng(4)
    surface = rng.uniform(0, 0.05, (3, 2000, 2))
    views = [np.column_stack([s, rng.normal(0, 3e-4, len(s))]) for s in surface]
    clutter = rng.uniform(0.1, 0.2, (100, 3))
    points = np.vstack([*views, clutter])
    labels = np.concatenate([np.full(2000, 0), np.full(2000, 1), np.full(2000, 2), np.full(100, 0)])
    support = view_support(points, labels, 0.004)
    assert (support[:6000] == 2).mean() > 0.95
    assert (support[6000:] == 0).all()


def test_surface_projection_flattens_a_noisy_plane() -> None:
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(0, 0.05, (3000, 2)), rng.normal(0, 1e-3, 3000)])
    up = np.tile([0.0, 0.0, 1.0], (3000, 1))
    flat, normals = project_to_surface(pts, pts, up, 16)
    assert np.abs(flat[:, 2]).mean() < 0.4 * np.abs(pts[:, 2]).mean()
    assert (normals[:, 2] > 0.9).mean() > 0.98 and (normals[:, 2] > 0).all()
