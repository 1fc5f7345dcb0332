"""depthai path without hardware: host-only RecordMessage/ReplayMessage recordings, no device."""

from __future__ import annotations

import datetime
from dataclasses import replace

import numpy as np
import pytest

from capture.errors import CaptureError, DeviceError, RecordingError
from capture.frames import Intrinsics
from capture.sources import SourceOptions, open_source
from capture.sources.mcap_info import is_depthai_mcap, read_mcap_info
from capture.sources.oak import (
    DepthaiRecordingSource,
    OakSource,
    import_depthai,
    write_depthai_recording,
)
from capture.sources.ros2_bag import Ros2BagSource
from capture.synth import TurntableScene, render_turntable
from capture.synth.shapes import superquadric
from capture.synth.writers import write_recording


@pytest.fixture(scope="module")
def frames():
    """5 views at 160x120 with 1 mm depth, as StereoDepth gives it."""
    v, f = superquadric(subdivisions=3)
    scene = TurntableScene(views=5, width=160, height=120, seconds_per_view=0.4)
    return list(render_turntable(v, f, scene))


@pytest.fixture(scope="module")
def recording(frames, tmp_path_factory):
    path = tmp_path_factory.mktemp("dai") / "scan.mcap"
    assert write_depthai_recording(frames, path) == len(frames)
    return path


def _same_intrinsics(a: Intrinsics, b: Intrinsics) -> None:
    assert (a.width, a.height, a.distortion_model) == (b.width, b.height, b.distortion_model)
    got, want = [a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy]
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_round_trip_through_replay_message(frames, recording):
    info = read_mcap_info(recording)
    assert info.profile == "protobuf" and info.library.startswith("depthai")
    assert info.schemas == ("dai.proto.img_frame.ImgFrame",)
    assert info.message_count == len(frames)
    with open_source(recording) as src:
        assert isinstance(src, DepthaiRecordingSource)
        assert len(src) == len(frames)
        read = list(src.frames())
    assert len(read) == len(frames)
    for a, b in zip(frames, read):
        assert b.depth.dtype == np.float32
        np.testing.assert_array_equal(b.depth, a.depth)  # 1 mm counts, exact
        # Recorded in the frame's ImgTransformation, as float32.
        _same_intrinsics(b.intrinsics, a.intrinsics)
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)
        assert b.meta["depth_unit"] == 0.001 and b.meta["depth_raw"].dtype == np.uint16
        assert b.turntable_deg is None and b.pose is None  # not part of depthai's depth message


def test_max_frames_and_grab(frames, recording):
    with open_source(recording, SourceOptions(max_frames=2)) as src:
        assert len(src) == 2
        assert [f.index for f in src.frames()] == [0, 1]
    with DepthaiRecordingSource(recording) as src:
        grabbed = [src.grab() for _ in frames]
        np.testing.assert_array_equal(grabbed[-1].depth, frames[-1].depth)
        with pytest.raises(DeviceError, match="no more frames"):
            src.grab()


def test_ros2_mcap_is_not_taken_for_a_depthai_recording(frames, recording, tmp_path):
    bag = write_recording(tmp_path / "ros.mcap", frames[:2])
    info = read_mcap_info(bag)
    assert info.profile == "ros2"
    assert not is_depthai_mcap(bag) and is_depthai_mcap(recording)
    assert not DepthaiRecordingSource.accepts(bag)
    with open_source(bag) as src:
        assert isinstance(src, Ros2BagSource)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    assert read_mcap_info(tmp_path / "junk.mcap") is None
    with pytest.raises(RecordingError, match="not a depthai recording"):
        DepthaiRecordingSource(bag).open()


def test_truncated_recording_is_refused(recording, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[: recording.stat().st_size // 2])
    assert is_depthai_mcap(cut)  # the header is intact
    with pytest.raises(RecordingError, match=r"incomplete .*not closed properly"):
        DepthaiRecordingSource(cut).open()


def test_colour_frames_are_not_depth(tmp_path):
    dai = import_depthai(quiet=True)
    path = tmp_path / "rgb.mcap"
    pipeline = dai.Pipeline(False)
    rec = pipeline.create(dai.node.RecordMessage)
    rec.setRecordFile(path)
    pipeline.start()
    msg = dai.ImgFrame()
    msg.setCvFrame(np.zeros((12, 16, 3), np.uint8), dai.ImgFrame.Type.BGR888i)
    msg.setTimestamp(datetime.timedelta(seconds=1))
    rec.input.send(msg)
    while rec.input.getSize():
        pass
    pipeline.stop()
    pipeline.wait()
    with pytest.raises(RecordingError, match="not 16-bit depth"), open_source(path) as src:
        list(src.frames())


def test_frames_without_intrinsics_are_refused(frames, tmp_path):
    dai = import_depthai(quiet=True)
    path = tmp_path / "bare.mcap"
    pipeline = dai.Pipeline(False)
    rec = pipeline.create(dai.node.RecordMessage)
    rec.setRecordFile(path)
    pipeline.start()
    msg = dai.ImgFrame()
    msg.setFrame(np.full((6, 8), 500, np.uint16))
    msg.setType(dai.ImgFrame.Type.RAW16)
    msg.setWidth(8)
    msg.setHeight(6)
    rec.input.send(msg)
    while rec.input.getSize():
        pass
    pipeline.stop()
    pipeline.wait()
    with pytest.raises(RecordingError, match="carries no camera intrinsics"):
        list(DepthaiRecordingSource(path).frames())


def test_writer_checks(frames, tmp_path):
    with pytest.raises(CaptureError, match=r"must end in \.mcap"):
        write_depthai_recording(frames, tmp_path / "scan.bag")
    odd = replace(frames[0], intrinsics=Intrinsics(160, 120, 100.0, 100.0, 80.0, 60.0))
    path = tmp_path / "one.mcap"
    write_depthai_recording([odd], path)
    (back,) = DepthaiRecordingSource(path).frames()
    _same_intrinsics(back.intrinsics, odd.intrinsics)


def _devices():
    return import_depthai(quiet=True).Device.getAllAvailableDevices()


def test_live_source_without_a_device_says_so():
    if _devices():
        pytest.skip("an OAK device is connected")
    hint = "no OAK device connected; check the USB cable and udev rules"
    with pytest.raises(DeviceError, match=hint), open_source("oak://") as src:
        next(src.frames())
    with pytest.raises(DeviceError, match="no OAK device connected"):
        OakSource("oak://14442C10D13EABCE00").open()


def test_live_source_settings_are_checked():
    src = OakSource("oak://14442C10D13EABCE00", SourceOptions(extra={"width": 1280}))
    assert src.device_id == "14442C10D13EABCE00" and src.settings.width == 1280
    with pytest.raises(DeviceError, match="sizes and fps must be positive"):
        OakSource("oak://", SourceOptions(extra={"fps": 0}))
    with pytest.raises(DeviceError, match="not open"):
        OakSource("oak://").grab()
