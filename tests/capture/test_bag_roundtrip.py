"""Write synthetic scans as ROS1/ROS2 bags with our writers, read them back with our sources."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from rosbags.serde import SerdeError

from capture.errors import RecordingError
from capture.frames import Intrinsics
from capture.sources import SourceOptions, open_source
from capture.sources.realsense_bag import RealSenseBagSource
from capture.sources.ros2_bag import Ros2BagSource
from capture.sources.rosmsg import IMAGE, parse_image, serialize_image, typestore
from capture.synth import SensorModel, TurntableScene, render_turntable
from capture.synth.shapes import superquadric
from capture.synth.writers import BagSink, WriteOptions, write_recording


@pytest.fixture(scope="module")
def frames():
    """4 views at 160x120, 0.1 mm depth unit, with colour and turntable angles."""
    v, f = superquadric(subdivisions=3)
    scene = TurntableScene(
        views=4, width=160, height=120, start_deg=5.0, seconds_per_view=0.25,
        sensor=SensorModel(depth_unit=0.0001),
    )  # fmt: skip
    return list(render_turntable(v, f, scene))


def _read(path, **options):
    with open_source(path, SourceOptions(**options)) as src:
        return src, list(src.frames())


def _check_same(written, read, depth_atol=1e-6, color=True):
    assert len(read) == len(written)
    for a, b in zip(written, read):
        assert b.depth.dtype == np.float32 and b.depth.shape == a.depth.shape
        np.testing.assert_allclose(b.depth, a.depth, atol=depth_atol, rtol=0)
        assert b.intrinsics == a.intrinsics
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)
        assert b.turntable_deg == pytest.approx(a.turntable_deg, abs=1e-9)
        if color:
            np.testing.assert_array_equal(b.color, a.color)
        else:
            assert b.color is None


@pytest.mark.parametrize("name", ["scan.bag", "scan.db3", "scan.mcap", "scanfolder"])
def test_realsense_layout_round_trip(tmp_path, frames, name):
    path = write_recording(tmp_path / name, frames)
    src, read = _read(path)
    assert isinstance(src, RealSenseBagSource if name.endswith(".bag") else Ros2BagSource)
    info = src.describe()
    assert info["layout"] == "realsense"
    assert info["depth_topic"] == "/device_0/sensor_0/Depth_0/image/data"
    assert info["depth_unit_m"] == 0.0001
    assert len(src) == 4
    _check_same(frames, read)
    assert read[0].meta["topic"] == "/device_0/sensor_0/Depth_0/image/data"


def test_folder_bag_has_metadata_and_partial_files_are_gone(tmp_path, frames):
    path = write_recording(tmp_path / "scanfolder", frames)
    assert (path / "metadata.yaml").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scanfolder"]


def test_legacy_images_take_depth_scale_from_the_option_topic(tmp_path, frames):
    path = write_recording(tmp_path / "old.bag", frames, WriteOptions(legacy_images=True))
    _, read = _read(path)
    _check_same(frames, read)
    assert read[0].meta["depth_unit"] == 0.0001


def test_trailing_depth_units_break_strict_deserialisation_but_not_ours():
    store = typestore(False)
    counts = np.arange(12, dtype=np.uint16).reshape(3, 4)
    raw = serialize_image(store, 10**9, "1", counts, "mono16", cdr=False, depth_units=0.0001)
    with pytest.raises(SerdeError, match="size mismatch"):
        store.deserialize_ros1(raw, IMAGE)
    msg = parse_image(raw, cdr=False)
    assert msg.frame_id == "1"
    assert msg.depth_units == pytest.approx(0.0001)
    assert bytes(msg.data) == counts.tobytes()


def test_trailing_depth_units_set_the_scale_without_an_option_topic(tmp_path):
    """A >= 2.49 RealSense bag whose only depth scale is the float32 after the pixels."""
    sink = BagSink(tmp_path / "tail.bag")
    counts = np.full((6, 8), 5000, dtype=np.uint16)
    sink.write("/file_version", "std_msgs/msg/UInt32", 1, data=4)
    info = "/device_0/sensor_0/Depth_0/info/camera_info"
    sink.write_camera_info(info, 1, Intrinsics(8, 6, 10.0, 10.0, 3.5, 2.5), "None")
    for i in range(2):
        t = (i + 1) * 10**8
        raw = serialize_image(sink.store, t, "1", counts, "mono16", False, seq=i, depth_units=2e-4)
        sink.write_raw("/device_0/sensor_0/Depth_0/image/data", IMAGE, t, raw)
    path = sink.close()
    src, read = _read(path)
    assert src.describe()["depth_unit_m"] == 0.001  # no option topic: the ROS default
    np.testing.assert_allclose(read[0].depth, 1.0)  # but the trailing 0.2 mm wins: 5000 * 0.2 mm
    assert read[1].timestamp == pytest.approx(0.1)
    assert read[0].turntable_deg is None and read[0].color is None


@pytest.mark.parametrize("name", ["c.mcap", "c.db3", "c.bag"])
def test_compressed_depth_png(tmp_path, frames, name):
    layout = "generic" if name.endswith(".bag") else "realsense"
    opts = WriteOptions(layout=layout, compressed_depth=True)
    path = write_recording(tmp_path / name, frames, opts)
    src, read = _read(path)
    assert "compressedDepth" in src.describe()["depth_encoding"]
    # The generic layout stores millimetres (the ROS convention for 16UC1).
    _check_same(frames, read, depth_atol=5.1e-4 if layout == "generic" else 1e-6)


def test_compressed_depth_header_is_twelve_bytes_then_png(tmp_path, frames):
    from capture.sources.rosmsg import encode_compressed_depth

    payload = encode_compressed_depth(frames[0].meta["depth_raw"])
    assert struct.unpack("<iff", payload[:12]) == (0, 0.0, 0.0)
    assert payload[12:20] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("name", ["g.bag", "g.db3"])
def test_generic_32fc1_depth_in_metres(tmp_path, frames, name):
    opts = WriteOptions(layout="generic", depth_encoding="32FC1")
    src, read = _read(write_recording(tmp_path / name, frames, opts))
    info = src.describe()
    assert (info["layout"], info["depth_encoding"]) == ("generic", "32FC1")
    assert info["depth_topic"] == "/camera/depth/image_rect_raw"
    assert info["camera_info_topic"] == "/camera/depth/camera_info"
    _check_same(frames, read, depth_atol=0.0)


def test_depth_topic_selection(tmp_path, frames):
    opts = WriteOptions(layout="generic", aligned_copy=True)
    path = write_recording(tmp_path / "two.bag", frames, opts)
    src, _ = _read(path, max_frames=1)
    assert src.describe()["depth_topic"] == "/camera/depth/image_rect_raw"
    aligned = "/camera/aligned_depth_to_color/image_raw"
    src, read = _read(path, depth_topic=aligned, max_frames=2)
    assert len(read) == 2 and read[0].meta["topic"] == aligned
    assert src.describe()["camera_info_topic"] == "/camera/aligned_depth_to_color/camera_info"
    with pytest.raises(RecordingError, match="depth topic /nope is not in the recording"):
        _read(path, depth_topic="/nope")
    with pytest.raises(RecordingError, match="is not a depth image topic"):
        _read(path, depth_topic="/camera/color/image_raw")


def test_ambiguous_depth_topics_ask_for_one(tmp_path, frames):
    sink = BagSink(tmp_path / "amb.db3")
    for topic in ("/left/image", "/right/image"):
        sink.write_camera_info(topic.replace("image", "camera_info"), 1, frames[0].intrinsics, "")
        raw = serialize_image(sink.store, 5, "x", frames[0].meta["depth_raw"], "16UC1", True)
        sink.write_raw(topic, IMAGE, 5, raw)
    path = sink.close()
    with pytest.raises(RecordingError, match="several depth topics: /left/image, /right/image"):
        _read(path)
    _, read = _read(path, depth_topic="/right/image")
    assert read[0].meta["topic"] == "/right/image"


def test_max_frames_and_lazy_reading(tmp_path, frames):
    path = write_recording(tmp_path / "m.bag", frames)
    src, read = _read(path, max_frames=3)
    assert len(src) == 3 and len(read) == 3
    source = open_source(path)
    it = source.frames()  # opens on first use and closes at the end
    first = next(it)
    assert first.index == 0 and source.layout is not None
    assert len(list(it)) == 3
    assert source._reader is None


def test_librealsense_native_ros2_raw_frames(tmp_path, frames):
    """librealsense's own ROS2 recorder: untyped pixels, ``key=value`` strings for the rest."""
    sink = BagSink(tmp_path / "native.db3")
    stream = "/device_0/sensor_0/Depth_0"
    k = frames[0].intrinsics
    static = [
        ("/file_version", "librealsense/file_version", "4"),
        ("/device_0/sensor_0/option/Depth_Units/value", "librealsense/string", "0.000100"),
        (f"{stream}/info", "librealsense/stream_info", "is_recommended=true;encoding=Z16;fps=4"),
        (
            f"{stream}/info/camera_info",
            "librealsense/camera_info",
            f"width={k.width};height={k.height};fx={k.fx!r};ppx={k.cx!r};fy={k.fy!r};"
            f"ppy={k.cy!r};model=Brown Conrady;coeffs=0.000000,0.000000,0.000000,0.000000,0",
        ),
    ]
    for topic, msgtype, text in static:
        sink.write_raw(topic, msgtype, 1, text.encode())
    for frame in frames:
        t = 10**9 + round(frame.timestamp * 1e9)
        sink.write_raw(f"{stream}/image/data", "librealsense/raw_frame", t,
                       frame.meta["depth_raw"].tobytes())  # fmt: skip
    src, read = _read(sink.close())
    assert src.describe()["depth_unit_m"] == 0.0001
    assert read[0].intrinsics == k
    for a, b in zip(frames, read):
        np.testing.assert_allclose(b.depth, a.depth, atol=1e-6)
        assert b.timestamp == pytest.approx(a.timestamp)
