"""Malformed recordings give one-line RecordingErrors that say what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import RecordingError
from capture.sources import SourceOptions, open_source
from capture.sources.rosmsg import IMAGE, serialize_image
from capture.synth import TurntableScene, render_turntable
from capture.synth.shapes import superquadric
from capture.synth.writers import BagSink, WriteOptions, write_recording


@pytest.fixture(scope="module")
def frames():
    v, f = superquadric(subdivisions=2)
    return list(render_turntable(v, f, TurntableScene(views=3, width=64, height=48)))


def _read_all(path, **options):
    with open_source(path, SourceOptions(**options)) as src:
        return list(src.frames())


def _one_line(err: pytest.ExceptionInfo) -> str:
    text = str(err.value)
    assert "\n" not in text
    return text


@pytest.mark.parametrize(
    ("name", "match"),
    [
        ("notes.bag", "not a ROS1 bag: .* does not start with '#ROSBAG V2.0'"),
        ("notes.db3", r"not a ROS2 bag: .* is not an sqlite3 \(.db3\) file"),
        ("notes.mcap", "not a ROS2 bag: .* is not an MCAP file"),
    ],
)
def test_not_a_bag(tmp_path, name, match):
    path = tmp_path / name
    path.write_text("just some text, not a recording\n")
    with pytest.raises(RecordingError, match=match) as err:
        _read_all(path)
    _one_line(err)


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(RecordingError, match="recording not found"):
        open_source(tmp_path / "gone.bag")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(RecordingError, match="unsupported recording"):
        open_source(tmp_path / "x.txt")


def test_folder_without_metadata_is_not_a_ros2_bag(tmp_path):
    from capture.sources.ros2_bag import Ros2BagSource

    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match=r"has no metadata\.yaml"):
        Ros2BagSource(tmp_path / "empty").open()


@pytest.mark.parametrize("name", ["t.bag", "t.db3", "t.mcap"])
def test_truncated_bag(tmp_path, frames, name):
    path = write_recording(tmp_path / name, frames)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(RecordingError, match="truncated or damaged") as err:
        _read_all(path)
    _one_line(err)


@pytest.mark.parametrize("name", ["nodepth.bag", "nodepth.db3"])
def test_no_depth_topic_lists_the_topics(tmp_path, frames, name):
    sink = BagSink(tmp_path / name)
    sink.write_camera_info("/camera/color/camera_info", 1, frames[0].intrinsics, "plumb_bob")
    raw = serialize_image(sink.store, 5, "c", frames[0].color, "rgb8", sink.ros2)
    sink.write_raw("/camera/color/image_raw", IMAGE, 5, raw)
    sink.write("/turntable/angle_deg", "std_msgs/msg/Float64", 5, data=0.0)
    path = sink.close()
    with pytest.raises(RecordingError, match="no depth image topic") as err:
        _read_all(path)
    text = _one_line(err)
    assert "/camera/color/image_raw (sensor_msgs/msg/Image)" in text
    assert "/turntable/angle_deg (std_msgs/msg/Float64)" in text


def test_no_camera_info(tmp_path, frames):
    sink = BagSink(tmp_path / "noinfo.bag")
    for i, frame in enumerate(frames):
        raw = serialize_image(sink.store, i + 1, "d", frame.meta["depth_raw"], "16UC1", False)
        sink.write_raw("/camera/depth/image_rect_raw", IMAGE, i + 1, raw)
    path = sink.close()
    with pytest.raises(
        RecordingError,
        match=r"no camera intrinsics .* for depth topic /camera/depth/image_rect_raw .* found",
    ) as err:
        _read_all(path)
    _one_line(err)


def test_camera_info_without_focal_length(tmp_path, frames):
    from dataclasses import replace

    sink = BagSink(tmp_path / "zerok.bag")
    sink.write_camera_info("/cam/camera_info", 1, replace(frames[0].intrinsics, fx=0.0), "")
    raw = serialize_image(sink.store, 2, "d", frames[0].meta["depth_raw"], "16UC1", False)
    sink.write_raw("/cam/depth", IMAGE, 2, raw)
    with pytest.raises(RecordingError, match="no usable intrinsics"):
        _read_all(sink.close())


@pytest.mark.parametrize("name", ["dark.bag", "dark.mcap"])
def test_all_invalid_depth(tmp_path, frames, name):
    from dataclasses import replace

    dark = [replace(f, depth=np.zeros_like(f.depth), meta={}) for f in frames]
    path = write_recording(tmp_path / name, dark, WriteOptions(depth_unit=0.001))
    with pytest.raises(RecordingError, match=r"all 3 depth frames .* are invalid") as err:
        _read_all(path)
    _one_line(err)


def test_damaged_depth_message(tmp_path, frames):
    sink = BagSink(tmp_path / "short.bag")
    sink.write_camera_info("/cam/camera_info", 1, frames[0].intrinsics, "")
    good = serialize_image(sink.store, 2, "d", frames[0].meta["depth_raw"], "16UC1", False)
    sink.write_raw("/cam/depth", IMAGE, 2, good)
    sink.write_raw("/cam/depth", IMAGE, 3, good[:200])  # a message cut short inside the pixels
    with pytest.raises(RecordingError, match="unreadable depth message on /cam/depth"):
        _read_all(sink.close())
