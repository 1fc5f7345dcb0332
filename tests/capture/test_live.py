"""The live loop without hardware: a depthai replay as the camera, a serial rig on a pty."""

from __future__ import annotations

import io

import numpy as np
import pytest
from phone_scan import bag_baseline, scan_frames, surface_error, true_poses
from serial_peer import SerialPeer

from capture.errors import CaptureError, DeviceError
from capture.fusion import fuse
from capture.live import ScanAbortedError, record_frames, run_live_scan, scan
from capture.rig import ManualTurntable, SerialTurntable, TimedTurntable
from capture.sources import open_source
from capture.sources.oak import DepthaiRecordingSource, write_depthai_recording
from capture.synth.writers import write_recording


@pytest.fixture(scope="module")
def camera_recording(tmp_path_factory):
    """The synthetic scan as a depthai message recording: what an OAK session would replay."""
    path = tmp_path_factory.mktemp("live") / "oak_session.mcap"
    write_depthai_recording(scan_frames(), path)
    return path


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("bag") / "cam.bag", scan_frames()[:4])


def test_serial_rig_scan_is_recorded_and_fuses_like_the_bag(camera_recording, tmp_path):
    calls = []
    with SerialPeer("line") as peer, open_source(camera_recording) as camera:
        rig = SerialTurntable(peer.port, timeout_s=2.0)
        result = run_live_scan(
            camera, rig, views=18, record=tmp_path / "live.bag", settle_s=0.0,
            progress=lambda *a: calls.append(a),
        )  # fmt: skip
        rig.close()
    assert result.error is None
    assert len(peer.commands) == 17 and peer.commands[0] == "ROT 20.0000"
    assert [f.turntable_deg for f in result.frames] == pytest.approx(np.arange(18) * 20.0)
    assert calls[-1] == ("scan", 18, 18)
    with open_source(result.recording) as src:
        replayed = list(src.frames())
    assert [f.turntable_deg for f in replayed] == pytest.approx(np.arange(18) * 20.0)
    for a, b in zip(result.frames, replayed):
        np.testing.assert_array_equal(a.depth, b.depth)
    cloud = fuse(replayed, true_poses=true_poses())
    err, bag_err = surface_error(cloud), bag_baseline()[0]
    assert cloud.figures["mode"] == "turntable"
    assert err < max(1.5 * bag_err, bag_err + 0.0002), (err, bag_err)


def test_controller_that_stops_answering_keeps_the_views_taken(camera_recording, tmp_path):
    with SerialPeer("line", answer=3) as peer, DepthaiRecordingSource(camera_recording) as cam:
        rig = SerialTurntable(peer.port, timeout_s=0.3)
        result = run_live_scan(cam, rig, views=18, record=tmp_path / "cut.db3", settle_s=0.0)
        rig.close()
    err = result.error
    assert isinstance(err, ScanAbortedError) and isinstance(err, DeviceError)
    assert str(err).startswith("scan stopped after 4 of 18 views: turntable controller on")
    assert "did not answer 'ROT 20.0000' within 0.3 s" in str(err)
    assert len(result.frames) == len(err.frames) == 4
    with open_source(result.recording) as src:  # the partial scan was recorded properly
        assert [f.turntable_deg for f in src.frames()] == pytest.approx([0, 20, 40, 60])


def test_scan_raises_with_the_frames_so_far(small_bag):
    rig = ManualTurntable(io.StringIO(), io.StringIO("\n\n"))
    got = []
    with open_source(small_bag) as camera, pytest.raises(ScanAbortedError) as info:
        for frame in scan(camera, rig, views=4, settle_s=0.0):
            got.append(frame)
    assert "after 3 of 4 views: no answer to the turntable prompt" in str(info.value)
    assert [f.index for f in info.value.frames] == [0, 1, 2] == [f.index for f in got]
    assert [f.turntable_deg for f in got] == [0.0, 90.0, 180.0]


def test_timed_rig_takes_angles_from_timestamps(small_bag):
    waits = []
    rig = TimedTurntable(40.0, sleep=waits.append)
    with open_source(small_bag) as camera:
        frames = list(scan(camera, rig, views=4, step_deg=20.0, settle_s=0.25, sleep=waits.append))
    # Frames are 0.5 s apart in the recording: 20 degrees at 40 deg/s.
    assert [f.turntable_deg for f in frames] == pytest.approx([0, 20, 40, 60])
    assert waits == pytest.approx([0.5, 0.25] * 3)  # the turn, then the settle time


def test_nothing_captured_writes_nothing(camera_recording, tmp_path):
    rig = ManualTurntable(io.StringIO(), io.StringIO(""))

    class DeadCamera:
        def grab(self):
            raise DeviceError("no frame from the OAK camera within 5 s")

    result = run_live_scan(DeadCamera(), rig, views=3, record=tmp_path / "none.bag")
    assert result.frames == [] and result.recording is None
    assert "after 0 of 3 views: no frame" in str(result.error)
    assert not (tmp_path / "none.bag").exists()


def test_recording_failure_is_reported(small_bag, tmp_path):
    (tmp_path / "file").write_text("")
    with open_source(small_bag) as src, pytest.raises(CaptureError, match=r"recording to .*failed"):
        list(record_frames(src.frames(), tmp_path / "file" / "scan.bag"))


def test_scan_arguments_are_checked(small_bag):
    rig = ManualTurntable(io.StringIO(), io.StringIO())
    with open_source(small_bag) as camera:
        with pytest.raises(CaptureError, match="views must be a positive integer"):
            list(scan(camera, rig, views=0))
        with pytest.raises(CaptureError, match="settle time must be"):
            list(scan(camera, rig, views=2, settle_s=-1))
