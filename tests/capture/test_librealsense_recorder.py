"""Recordings written by librealsense's own recorder, read back with our sources.

ROS2 ``.db3``: written here with pyrealsense2 (>= 2.58) through ``rs.recorder`` on a
``software_device`` (:mod:`capture.synth.librealsense`). ROS1 ``.bag``: files librealsense 2.56.5's
recorder wrote (see ``librealsense_scenes.py``), since pyrealsense2 2.58 and later write no ROS1.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from librealsense_scenes import (
    PATTERN_K,
    ROS1_PATTERN,
    ROS1_SCENE,
    SCENE,
    fuse_without_angles,
    pattern_color,
    pattern_counts,
    pattern_frames,
    scene_frames,
    truth_distances,
)

from capture.errors import CaptureError
from capture.frames import DepthFrame
from capture.sources import open_source
from capture.sources.realsense_bag import RealSenseBagSource
from capture.sources.ros2_bag import Ros2BagSource
from capture.synth import scene_intrinsics
from capture.synth.writers import WriteOptions, depth_counts, write_recording


def _read(path) -> tuple[object, list[DepthFrame]]:
    with open_source(path) as src:
        return src, list(src.frames())


def _check_intrinsics(read, written) -> None:
    """librealsense keeps intrinsics as float32."""
    got = [read.fx, read.fy, read.cx, read.cy, *read.distortion]
    want = [written.fx, written.fy, written.cx, written.cy, *written.distortion]
    assert (read.width, read.height) == (written.width, written.height)
    assert read.distortion_model == written.distortion_model
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-8)


@pytest.fixture(scope="module")
def rs():
    return pytest.importorskip("pyrealsense2", reason="no pyrealsense2 wheel for this platform")


@pytest.fixture(scope="module")
def scene():
    return scene_frames()


@pytest.fixture(scope="module")
def ours_mean_m(scene, tmp_path_factory) -> float:
    """Cloud-to-truth mean of the scene written by our writer (ROS2, librealsense's layout)."""
    path = write_recording(
        tmp_path_factory.mktemp("ours") / "scan.db3", scene, WriteOptions(depth_unit=0.0001)
    )
    return float(truth_distances(fuse_without_angles(_read(path)[1])).mean())


@pytest.mark.parametrize("unit", [0.0001, 0.001])
@pytest.mark.parametrize("compress", [True, False], ids=["compressed", "raw"])
def test_librealsense_db3_reads_with_its_unit(rs, tmp_path, unit, compress):
    from capture.synth.librealsense import write_with_librealsense

    frames = pattern_frames(unit, n=4)
    path = write_with_librealsense(frames, tmp_path / "rs.db3", unit, compress=compress)
    src, read = _read(path)
    assert isinstance(src, Ros2BagSource)
    info = src.describe()
    assert info["layout"] == "realsense"
    assert info["depth_topic"].startswith("/device_0/sensor_0/Depth_0/image/data")
    assert info["depth_topic"].endswith("/compressedDepth") == compress
    assert info["camera_info_topic"] == "/device_0/sensor_0/Depth_0/camera_info"
    assert info["depth_unit_m"] == unit
    assert len(src) == len(read) == 4
    for i, (a, b) in enumerate(zip(frames, read)):
        assert b.depth.dtype == np.float32
        np.testing.assert_array_equal(b.depth, pattern_counts(i) * np.float32(unit))
        assert b.meta["depth_unit"] == unit
        _check_intrinsics(b.intrinsics, PATTERN_K)
        # The frame's own timestamp, not the arrival time librealsense stamps ROS2 messages with.
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)
        np.testing.assert_array_equal(b.color, pattern_color(i))
        assert b.turntable_deg is None


def test_librealsense_db3_of_rendered_frames(rs, tmp_path, scene):
    from capture.synth.librealsense import write_with_librealsense

    frames = scene[:3]
    path = write_with_librealsense(frames, tmp_path / "rs.db3", depth_unit=0.001, color=False)
    src, read = _read(path)
    assert src.describe()["color_topic"] is None
    assert len(read) == 3
    for a, b in zip(frames, read):
        # Quantised to whole millimetres, as librealsense stores them.
        np.testing.assert_allclose(b.depth, depth_counts(a, 0.001) * np.float32(0.001), atol=1e-7)
        assert np.abs(b.depth - a.depth).max() <= 0.0005 + 1e-6
        _check_intrinsics(b.intrinsics, scene_intrinsics(SCENE))
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)


def test_librealsense_db3_fuses_like_ours(rs, tmp_path, scene, ours_mean_m):
    from capture.synth.librealsense import write_with_librealsense

    path = write_with_librealsense(scene, tmp_path / "rs.db3", depth_unit=0.0001)
    src, read = _read(path)
    assert src.describe()["depth_unit_m"] == 0.0001 and len(read) == SCENE.views
    dist = truth_distances(fuse_without_angles(read))
    assert dist.mean() <= 1.1 * ours_mean_m
    assert dist.mean() < 1e-3


def test_librealsense_refuses_a_bag_name(rs, tmp_path, scene):
    from capture.synth.librealsense import write_with_librealsense

    if tuple(int(x) for x in getattr(rs, "__version__", "0").split(".")[:2]) < (2, 58):
        pytest.skip("pyrealsense2 before 2.58 writes ROS1")
    with pytest.raises(CaptureError, match=r"librealsense cannot record to .*\.db3"):
        write_with_librealsense(scene[:1], tmp_path / "rs.bag")
    with pytest.raises(CaptureError, match="no frames"):
        write_with_librealsense([], tmp_path / "rs.db3")


def test_librealsense_ros1_bag_reads_with_its_unit():
    src, read = _read(ROS1_PATTERN)
    assert isinstance(src, RealSenseBagSource)
    info = src.describe()
    assert info["layout"] == "realsense"
    assert info["depth_topic"] == "/device_0/sensor_0/Depth_0/image/data"
    assert info["depth_unit_m"] == 0.001
    assert info["color_topic"] == "/device_0/sensor_1/Color_0/image/data"
    assert len(read) == 3
    for i, b in enumerate(read):
        np.testing.assert_array_equal(b.depth, pattern_counts(i) * np.float32(0.001))
        _check_intrinsics(b.intrinsics, PATTERN_K)
        # ROS1 images carry the frame's timestamp (to the microsecond) in their header.
        assert b.timestamp == pytest.approx(i / 15, abs=1e-5)
        np.testing.assert_array_equal(b.color, pattern_color(i))


def test_librealsense_ros1_bag_named_db3_is_read_as_ros1(tmp_path):
    """librealsense before 2.58 writes ROS1 whatever the file is called."""
    path = tmp_path / "old.db3"
    path.write_bytes(ROS1_PATTERN.read_bytes())
    src, read = _read(path)
    assert isinstance(src, RealSenseBagSource) and len(read) == 3


def test_librealsense_ros1_bag_fuses():
    src, read = _read(ROS1_SCENE)
    assert src.describe()["depth_unit_m"] == 0.0001 and len(read) == SCENE.views
    _check_intrinsics(read[0].intrinsics, scene_intrinsics(SCENE))
    assert [f.timestamp for f in read] == pytest.approx(
        [i * SCENE.seconds_per_view for i in range(SCENE.views)], abs=1e-5
    )
    dist = truth_distances(fuse_without_angles(read))
    assert dist.mean() < 1e-3  # read as 1 mm units it would be 10x too far: centimetres off


def test_write_with_librealsense_without_pyrealsense2(monkeypatch, tmp_path):
    from capture.synth.librealsense import write_with_librealsense

    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # what a missing package imports as
    with pytest.raises(CaptureError, match="pip install pyrealsense2"):
        write_with_librealsense(pattern_frames(0.001, n=1), tmp_path / "x.db3")
