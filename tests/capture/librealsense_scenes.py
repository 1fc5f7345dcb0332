"""Frames the librealsense recorder tests write, and the ROS1 files librealsense wrote of them.

pyrealsense2 2.58 and later record ROS2 ``.db3`` only, so librealsense's ROS1 ``.bag`` is covered
by small files written by its 2.56.5 recorder (``data/librealsense-2.56.5-*.bag``). Regenerate
them with that version first on the path (it is not the test dependency):

    pip install --target /tmp/rs2565 pyrealsense2==2.56.5.9235
    PYTHONPATH=/tmp/rs2565:. python tests/capture/librealsense_scenes.py tests/capture/data
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

from capture.frames import DepthFrame, Intrinsics
from capture.fusion import FusedCloud, fuse
from capture.synth import SensorModel, TurntableScene, place_on_disc, render_turntable, true_poses
from capture.synth.shapes import blob

DATA = Path(__file__).parent / "data"
ROS1_PATTERN = DATA / "librealsense-2.56.5-pattern.bag"
"""3 frames of :func:`pattern_frames` (1 mm unit, distorted camera, colour), lz4 chunks."""
ROS1_SCENE = DATA / "librealsense-2.56.5-blob.bag"
"""The 12 views of :data:`SCENE` (0.1 mm unit, no colour), lz4 chunks."""

SCENE = TurntableScene(
    views=12, width=160, height=120, color=False, seed=3, sensor=SensorModel(depth_unit=0.0001)
)
"""The blob on the turntable, 30 degrees a view, the default D435-like noise, small images."""

PATTERN_K = Intrinsics(
    64, 48, 60.5, 61.25, 31.75, 23.5, "inverse_brown_conrady", (0.11, -0.05, 0.001, 0.002, 0.01)
)


def pattern_counts(index: int) -> np.ndarray:
    """(48, 64) uint16 depth counts of pattern frame ``index``: a ramp with a hole (0)."""
    v, u = np.mgrid[0 : PATTERN_K.height, 0 : PATTERN_K.width]
    counts = (400 + 3 * u + 5 * v + 50 * index).astype(np.uint16)
    counts[:6, :8] = 0
    return counts


def pattern_color(index: int) -> np.ndarray:
    v, u = np.mgrid[0 : PATTERN_K.height, 0 : PATTERN_K.width]
    return np.stack([4 * u, 5 * v, np.full_like(u, 60 * index)], axis=-1).astype(np.uint8)


def pattern_frames(unit: float, n: int = 3) -> list[DepthFrame]:
    """``n`` frames 1/15 s apart whose depth is exactly :func:`pattern_counts` times ``unit``."""
    return [
        DepthFrame(
            depth=pattern_counts(i).astype(np.float32) * np.float32(unit),
            intrinsics=PATTERN_K,
            timestamp=i / 15,
            index=i,
            color=pattern_color(i),
        )
        for i in range(n)
    ]


def scene_frames() -> list[DepthFrame]:
    v, f = blob(subdivisions=4)
    return list(render_turntable(v, f, SCENE))


def fuse_without_angles(frames: list[DepthFrame]) -> FusedCloud:
    """Fuse as a recording without turntable angles is fused (ICP): librealsense stores none."""
    frames = [dataclasses.replace(fr, turntable_deg=None, pose=None) for fr in frames]
    return fuse(frames, true_poses=true_poses(SCENE))


def truth_distances(fused: FusedCloud) -> np.ndarray:
    """(N,) distance (m) of each fused point of :data:`SCENE` to the true mesh."""
    v, f = blob(subdivisions=4)
    vertices = place_on_disc(v, SCENE.object_size)
    to_obj = true_poses(SCENE)[0] @ np.linalg.inv(fused.transform)
    pts = fused.points @ to_obj[:3, :3].T + to_obj[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def main(out: str) -> None:
    """Write the ROS1 fixtures with the installed pyrealsense2 (must be older than 2.58)."""
    from capture.synth.librealsense import write_with_librealsense

    folder = Path(out)
    pattern = write_with_librealsense(
        pattern_frames(0.001), folder / ROS1_PATTERN.name, depth_unit=0.001
    )
    scene = write_with_librealsense(scene_frames(), folder / ROS1_SCENE.name, depth_unit=0.0001)
    for path in (pattern, scene):
        with path.open("rb") as f:
            if not f.read(13).startswith(b"#ROSBAG"):
                raise SystemExit(f"{path} is not ROS1: run this with pyrealsense2 < 2.58")


if __name__ == "__main__":
    main(sys.argv[1])
