"""Stray Scanner folders: written from the synthetic renderer, read back, fused."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from phone_scan import bag_baseline, scan_frames, surface_error, true_poses

from capture.errors import RecordingError
from capture.fusion import fuse
from capture.sources import SourceOptions, open_source
from capture.sources.stray import StraySource, read_odometry
from capture.synth.exports import write_stray


@pytest.fixture(scope="module")
def stray(tmp_path_factory):
    return write_stray(scan_frames(), tmp_path_factory.mktemp("stray") / "a1b2c3d4")


def _read(path, **options):
    with open_source(path, SourceOptions(**options)) as src:
        assert isinstance(src, StraySource)
        return list(src.frames())


def test_round_trip(stray):
    written = scan_frames()
    read = _read(stray)
    assert len(read) == len(written)
    for a, b in zip(written, read):
        valid = a.valid_mask
        np.testing.assert_array_equal(b.valid_mask, valid)  # low-confidence junk dropped
        np.testing.assert_allclose(b.depth[valid], a.depth[valid], atol=0.0005 + 1e-7)
        k, want = b.intrinsics, a.intrinsics
        assert (k.width, k.height) == (256, 192)  # camera_matrix.csv is at 1920x1440
        np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [want.fx, want.fy, want.cx, want.cy])
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-9)
        assert b.timestamp == pytest.approx(a.timestamp)


def test_odometry_is_opencv_convention(stray):
    rows = read_odometry(stray / "odometry.csv")
    assert [r.frame for r in rows] == list(range(len(scan_frames())))
    pose = rows[0].pose  # Stray's poses look down their +z axis, towards the object
    assert pose[:3, 2] @ (-pose[:3, 3]) / np.linalg.norm(pose[:3, 3]) > 0.9


def test_confidence_and_rgb_size_options(stray):
    (first,) = _read(stray, min_confidence=0, max_frames=1)
    invalid = ~scan_frames()[0].valid_mask
    np.testing.assert_allclose(first.depth[invalid], 3.0, rtol=1e-6)  # the junk depth
    (wrong,) = _read(stray, max_frames=1, extra={"rgb_size": (1280, 960)})
    assert wrong.intrinsics.fx == pytest.approx(first.intrinsics.fx * 1.5)
    with pytest.raises(RecordingError, match="rgb_size must be"):
        _read(stray, extra={"rgb_size": "big"})


def test_old_odometry_without_header_and_frame_column(stray, tmp_path):
    lines = (stray / "odometry.csv").read_text().splitlines()[1:]
    old = tmp_path / "odometry.csv"
    old.write_text("\n".join(", ".join(line.split(", ")[2:]) for line in lines))
    rows = read_odometry(old)
    np.testing.assert_allclose(rows[3].pose, read_odometry(stray / "odometry.csv")[3].pose)
    assert rows[3].frame == 3


def test_fusion_matches_the_bag(stray):
    with open_source(stray) as src:
        cloud = fuse(src.frames(), true_poses=true_poses())
    err, rot = surface_error(cloud), cloud.figures["rotation_error_mean_deg"]
    bag_err, bag_rot = bag_baseline()
    figures = f"stray {err * 1e3:.3f} mm {rot:.2f} deg, bag {bag_err * 1e3:.3f} mm {bag_rot:.2f}"
    assert cloud.figures["mode"] == "poses"
    assert err < 0.001 and rot < 0.5, figures
    assert err < max(2.0 * bag_err, bag_err + 0.0003), figures


def test_malformed_folders(stray, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(stray, bad)
    (bad / "depth" / "000004.png").unlink()
    with pytest.raises(RecordingError, match=r"lacks depth/000004\.png"):
        _read(bad)
    (bad / "camera_matrix.csv").write_text("1,0\n0,1\n")
    with pytest.raises(RecordingError, match="must hold a 3x3 camera matrix"):
        _read(bad)
    (bad / "camera_matrix.csv").unlink()
    with pytest.raises(RecordingError, match=r"lacks camera_matrix\.csv"):
        _read(bad)
    odo = tmp_path / "odometry.csv"
    odo.write_text("timestamp, frame, x, y, z\n0.0, 000000, 1, 2, 3\n")
    with pytest.raises(RecordingError, match=r"expected 9 \(or 7\) columns"):
        read_odometry(odo)
    odo.write_text("timestamp, frame, x, y, z, qx, qy, qz, qw\n0.0, 0, 0, 0, 0, 0, 0, 0, 0\n")
    with pytest.raises(RecordingError, match="quaternion is all zeros"):
        read_odometry(odo)


def test_rgb_size_of_an_unusual_video_is_guessed_from_the_principal_point(tmp_path):
    frames = scan_frames()[:2]
    folder = write_stray(frames, tmp_path / "odd", rgb_size=(1024, 768))
    read = _read(folder)
    k, want = read[0].intrinsics, frames[0].intrinsics
    np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [want.fx, want.fy, want.cx, want.cy])
