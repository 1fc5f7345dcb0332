"""Record3D .r3d exports: written from the synthetic renderer, read back, fused."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from phone_scan import bag_baseline, scan_frames, surface_error, true_poses

from capture.errors import RecordingError
from capture.fusion import fuse
from capture.sources import SourceOptions, open_source
from capture.sources.arkit import pose_matrix
from capture.sources.record3d import Record3DSource
from capture.synth.exports import write_r3d


@pytest.fixture(scope="module")
def r3d(tmp_path_factory):
    return write_r3d(scan_frames(), tmp_path_factory.mktemp("r3d") / "scan.r3d", rgb_scale=7.5)


def _read(path, **options):
    with open_source(path, SourceOptions(**options)) as src:
        assert isinstance(src, Record3DSource)
        return src.describe(), list(src.frames())


def test_round_trip(r3d):
    written = scan_frames()
    info, read = _read(r3d)
    assert info["frames"] == len(written) and info["rgb_size"] == [1920, 1440]
    assert len(read) == len(written)
    for a, b in zip(written, read):
        valid = a.valid_mask
        np.testing.assert_array_equal(b.valid_mask, valid)  # low-confidence junk dropped
        np.testing.assert_array_equal(b.depth[valid], a.depth[valid])  # float32, lossless
        k, want = b.intrinsics, a.intrinsics
        assert (k.width, k.height) == (want.width, want.height)
        np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [want.fx, want.fy, want.cx, want.cy])
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-9)
        assert b.timestamp == pytest.approx(a.timestamp)
        assert b.color.shape == (*a.depth.shape, 3)
        assert b.turntable_deg is None


def test_low_confidence_pixels_come_back_when_allowed(r3d):
    _, read = _read(r3d, min_confidence=0, max_frames=2)
    assert len(read) == 2
    invalid = ~scan_frames()[0].valid_mask
    assert invalid.any()
    np.testing.assert_array_equal(read[0].depth[invalid], 3.0)  # the writer's junk depth


def test_metadata_is_record3d_shaped(r3d):
    with zipfile.ZipFile(r3d) as zf:
        meta = json.loads(zf.read("metadata"))
    first = scan_frames()[0]
    k = np.asarray(meta["K"]).reshape(3, 3).T  # column-major
    assert k[0, 0] == pytest.approx(first.intrinsics.fx * 7.5)
    assert (meta["w"], meta["h"], meta["dw"], meta["dh"]) == (1920, 1440, 256, 192)
    # ARKit convention: the camera looks down its -z axis, towards the object at the origin.
    pose = pose_matrix(np.asarray(meta["poses"])[:1, :4], np.asarray(meta["poses"])[:1, 4:])[0]
    forward = -pose[:3, 2]
    assert forward @ (-pose[:3, 3]) / np.linalg.norm(pose[:3, 3]) > 0.9
    assert pose[:3, 1] @ np.array([0.0, 0.0, 1.0]) > 0  # ARKit +y is up (object z is up)


def test_fusion_matches_the_bag(r3d):
    with open_source(r3d) as src:
        cloud = fuse(src.frames(), true_poses=true_poses())
    err, rot = surface_error(cloud), cloud.figures["rotation_error_mean_deg"]
    bag_err, bag_rot = bag_baseline()
    figures = f"r3d {err * 1e3:.3f} mm {rot:.2f} deg, bag {bag_err * 1e3:.3f} mm {bag_rot:.2f} deg"
    assert cloud.figures["mode"] == "poses"
    assert err < 0.001 and rot < 0.5, figures
    assert err < max(2.0 * bag_err, bag_err + 0.0003), figures


def _rewrite(src, dst, drop=(), replace=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if item.filename in drop:
                continue
            data = zin.read(item)
            if replace and item.filename in replace:
                data = replace[item.filename](data)
            zout.writestr(item, data)
    return dst


def test_malformed_exports(r3d, tmp_path):
    (tmp_path / "plain.r3d").write_text("hello")
    with pytest.raises(RecordingError, match="not a Record3D export"):
        _read(tmp_path / "plain.r3d")
    with pytest.raises(RecordingError, match="has no metadata"):
        _read(_rewrite(r3d, tmp_path / "a.r3d", drop={"metadata"}))

    def no_dw(data):
        meta = json.loads(data)
        del meta["dw"]
        return json.dumps(meta).encode()

    with pytest.raises(RecordingError, match="metadata lacks dw"):
        _read(_rewrite(r3d, tmp_path / "b.r3d", replace={"metadata": no_dw}))

    def short_poses(data):
        meta = json.loads(data)
        meta["poses"] = meta["poses"][:3]
        return json.dumps(meta).encode()

    with pytest.raises(RecordingError, match="3 poses for frames up to 17"):
        _read(_rewrite(r3d, tmp_path / "c.r3d", replace={"metadata": short_poses}))
    with pytest.raises(RecordingError, match="frame 0: not LZFSE data"):
        _read(_rewrite(r3d, tmp_path / "d.r3d", replace={"rgbd/0.depth": lambda d: d[:40]}))
