"""Fusion end to end on rendered turntable recordings (noise, flying pixels, an occluder)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import open3d as o3d
import pytest

from capture.errors import FusionError
from capture.frames import DepthFrame, Intrinsics
from capture.fusion import FusionConfig, fuse
from capture.synth import TurntableScene, place_on_disc, render_turntable, true_poses
from capture.synth.shapes import blob

SCENE = TurntableScene(views=12, width=320, height=240, occluder=True, color=False, seed=3)
"""Twelve views 30 degrees apart, the default D435-like sensor (about 1.2 mm depth noise at the
object's 0.5 m, flying pixels, dropouts) and a pole between the camera and the object."""


@pytest.fixture(scope="module")
def recording() -> tuple[list[DepthFrame], np.ndarray, np.ndarray, np.ndarray]:
    """(frames, true poses, mesh vertices in the object frame, faces)."""
    v, f = blob(subdivisions=4)
    frames = [dataclasses.replace(fr, meta={}) for fr in render_turntable(v, f, SCENE)]
    return frames, true_poses(SCENE), place_on_disc(v, SCENE.object_size), f


def _strip(frames: list[DepthFrame], angles: bool, poses: bool) -> list[DepthFrame]:
    return [
        dataclasses.replace(
            fr,
            turntable_deg=fr.turntable_deg if angles else None,
            pose=fr.pose if poses else None,
        )
        for fr in frames
    ]


def _distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _in_object_frame(fused, first_pose: np.ndarray) -> np.ndarray:
    to_obj = first_pose @ np.linalg.inv(fused.transform)
    return fused.points @ to_obj[:3, :3].T + to_obj[:3, 3]


def _rotation_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def _check_cloud(fused, vertices, faces, poses, max_rotation_deg: float) -> None:
    assert fused.points.shape == (2500, 3)
    assert fused.normals is not None and fused.normals.shape == (2500, 3)
    assert np.allclose(np.linalg.norm(fused.normals, axis=1), 1.0, atol=1e-6)
    # The disc and the pole are gone: nothing at or below the disc, nothing beyond the object.
    assert fused.points[:, 2].min() > 0.0
    dist = _distances(_in_object_frame(fused, poses[0]), vertices, faces)
    assert dist.mean() < 1.5e-3
    assert np.percentile(dist, 99) < 6e-3
    errors = [v.rotation_error_deg for v in fused.views]
    assert all(e is not None for e in errors)
    assert max(errors) < max_rotation_deg
    assert fused.frames_read == fused.frames_used == SCENE.views
    assert all(0.5 < v.fitness <= 1.0 and 0 <= v.rmse < 6e-3 for v in fused.views)


def test_turntable_angles_give_the_turntable_frame(recording) -> None:
    frames, poses, vertices, faces = recording
    fused = fuse(iter(_strip(frames, angles=True, poses=False)), true_poses=poses)
    assert fused.figures["mode"] == "turntable"
    assert fused.figures["turn_sign"] == 1  # the renderer's disc turns counter-clockwise
    _check_cloud(fused, vertices, faces, poses, max_rotation_deg=0.5)
    # With angles known the output frame is the turntable's own: the truth needs no mapping.
    assert _distances(fused.points, vertices, faces).mean() < 1.5e-3
    err = fused.transform @ np.linalg.inv(poses[0])  # first camera -> output vs -> object
    assert _rotation_deg(err[:3, :3]) < 0.5
    assert np.linalg.norm(err[:3, 3]) < 2e-3


def test_clockwise_angles_are_detected(recording) -> None:
    frames, poses, vertices, faces = recording
    cw = [dataclasses.replace(f, turntable_deg=-f.turntable_deg) for f in frames]
    fused = fuse(_strip(cw, angles=True, poses=False), true_poses=poses)
    assert fused.figures["turn_sign"] == -1
    _check_cloud(fused, vertices, faces, poses, max_rotation_deg=0.5)


def test_icp_and_pose_graph_without_angles(recording) -> None:
    frames, poses, vertices, faces = recording
    calls: list[tuple[str, int, int]] = []
    fused = fuse(
        _strip(frames, angles=False, poses=False),
        progress=lambda task, done, total: calls.append((task, done, total)),
        true_poses=poses,
    )
    assert fused.figures["mode"] == "icp"
    assert fused.figures["loop_closures"] >= 1
    _check_cloud(fused, vertices, faces, poses, max_rotation_deg=2.0)
    assert ("fuse views", SCENE.views, SCENE.views) in calls
    assert any(task == "register" for task, _, _ in calls)
    json.dumps(fused.figures)  # the report embeds them as they are


def test_noisy_recorded_poses_are_corrected(recording) -> None:
    frames, poses, vertices, faces = recording
    rng = np.random.default_rng(7)
    noisy = []
    for f in frames:
        shake = np.eye(4)
        shake[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz(rng.normal(0, 0.01, 3))
        shake[:3, 3] = rng.normal(0, 0.002, 3)
        noisy.append(dataclasses.replace(f, turntable_deg=None, pose=f.pose @ shake))
    before = [
        _rotation_deg((np.linalg.inv(noisy[0].pose) @ n.pose)[:3, :3].T
                      @ (np.linalg.inv(poses[0]) @ p)[:3, :3])
        for n, p in zip(noisy, poses)
    ]  # fmt: skip
    fused = fuse(noisy, true_poses=poses)
    assert fused.figures["mode"] == "poses"
    _check_cloud(fused, vertices, faces, poses, max_rotation_deg=1.5)
    after = [v.rotation_error_deg for v in fused.views]
    assert np.mean(after) < 0.8 * np.mean(before)


def test_points_target_and_depth_limits(recording) -> None:
    frames = recording[0]
    fused = fuse(
        _strip(frames, angles=True, poses=False),
        FusionConfig(points_target=800, max_depth=0.7, normals=False),
    )
    assert fused.points.shape == (800, 3) and fused.normals is None


def _frame(depth: np.ndarray, index: int = 0) -> DepthFrame:
    h, w = depth.shape
    return DepthFrame(
        depth=depth.astype(np.float32),
        intrinsics=Intrinsics(w, h, 100.0, 100.0, (w - 1) / 2, (h - 1) / 2),
        timestamp=float(index),
        index=index,
    )


def test_no_frames() -> None:
    with pytest.raises(FusionError, match="no frames"):
        fuse(iter([]))


def test_all_invalid_depth() -> None:
    frames = [_frame(np.zeros((40, 60))), _frame(np.full((40, 60), np.nan), 1)]
    with pytest.raises(FusionError, match="all 2 frames have no valid depth"):
        fuse(frames)


def test_only_the_disc_leaves_too_few_points() -> None:
    flat = TurntableScene(views=3, width=160, height=120, color=False, object_size=0.001)
    v, f = blob(subdivisions=2)
    with pytest.raises(FusionError, match=r"too few object points|no object standing"):
        fuse(render_turntable(v, f, flat))


def test_bad_inputs(recording) -> None:
    frames, poses, _, _ = recording
    with pytest.raises(FusionError, match="not a DepthFrame"):
        fuse([np.zeros((4, 4))])
    with pytest.raises(FusionError, match="true_poses must hold one 4x4 pose per frame"):
        fuse(_strip(frames, angles=True, poses=False), true_poses=poses[:3])
    wrong = dataclasses.replace(frames[0], depth=frames[0].depth[:, :100])
    with pytest.raises(FusionError, match="depth image is 100x240"):
        fuse([wrong])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("points_target", 0, "points_target must be an integer >= 1"),
        ("view_voxel", -1.0, "view_voxel must be > 0"),
        ("turntable_direction", "up", "turntable_direction must be"),
        ("min_depth", 2.0, "min_depth 2.0 must be below max_depth 1.0"),
    ],
)
def test_config_is_checked(field: str, value: object, message: str) -> None:
    extra = {"max_depth": 1.0} if field == "min_depth" else {}
    with pytest.raises(FusionError, match=message):
        FusionConfig(**{field: value}, **extra)
