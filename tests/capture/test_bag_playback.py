"""Our RealSense ROS1 bags play in librealsense: Open3D's RSBagReader and pyrealsense2.

librealsense plays in real time from separate threads; each test runs it in a child process so
that a crash inside the library fails the test instead of killing the test session.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from capture.synth import TurntableScene, render_turntable
from capture.synth.shapes import superquadric
from capture.synth.writers import WriteOptions, write_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    v, f = superquadric(subdivisions=3)
    scene = TurntableScene(views=3, width=160, height=120, seconds_per_view=1 / 15)
    frames = list(render_turntable(v, f, scene))
    path = write_recording(tmp_path_factory.mktemp("rs") / "scan.bag", frames)
    return path, frames


def _run(code: str, path, out) -> dict:
    script = textwrap.dedent(code)
    proc = subprocess.run(
        [sys.executable, "-c", script, str(path), str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(out.read_text())


def test_open3d_rsbagreader_plays_it(recording, tmp_path):
    path, frames = recording
    result = _run(
        """
        import json, sys
        import numpy as np, open3d as o3d
        reader = o3d.t.io.RSBagReader()
        assert reader.open(sys.argv[1])
        meta = reader.metadata
        im = reader.next_frame()
        np.save(sys.argv[2] + ".npy", np.asarray(im.depth)[..., 0])
        reader.close()
        json.dump({"w": meta.width, "h": meta.height, "fps": meta.fps,
                   "scale": meta.depth_scale, "k": meta.intrinsics.intrinsic_matrix.tolist()},
                  open(sys.argv[2], "w"))
        """,
        path,
        tmp_path / "o3d.json",
    )
    assert (result["w"], result["h"], result["fps"]) == (160, 120, 15)
    assert result["scale"] == pytest.approx(1000.0, rel=1e-5)
    k = frames[0].intrinsics
    np.testing.assert_allclose(result["k"], k.matrix, rtol=1e-6)
    depth = np.load(tmp_path / "o3d.json.npy")
    raw = frames[0].meta["depth_raw"]
    # Aligned to colour (same camera here): the depth survives the align, pixel for pixel.
    assert depth.shape == raw.shape
    assert np.mean(depth == raw) > 0.99


def test_pyrealsense2_plays_it(recording, tmp_path):
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not installable here")
    path, frames = recording
    result = _run(
        """
        import json, sys
        import numpy as np, pyrealsense2 as rs
        pipe, cfg = rs.pipeline(), rs.config()
        cfg.enable_device_from_file(sys.argv[1], repeat_playback=False)
        profile = pipe.start(cfg)
        dev = profile.get_device()
        scale = dev.first_depth_sensor().get_depth_scale()
        fs = pipe.wait_for_frames(10000)
        depth, color = fs.get_depth_frame(), fs.get_color_frame()
        intr = depth.profile.as_video_stream_profile().intrinsics
        np.save(sys.argv[2] + ".npy", np.asanyarray(depth.get_data()))
        out = {"n": depth.get_frame_number(), "scale": scale,
               "name": dev.get_info(rs.camera_info.name),
               "k": [intr.fx, intr.fy, intr.ppx, intr.ppy],
               "color": color.get_profile().format().name}
        pipe.stop()
        json.dump(out, open(sys.argv[2], "w"))
        """,
        path,
        tmp_path / "rs.json",
    )
    assert result["scale"] == pytest.approx(0.001)
    assert "synthetic" in result["name"] and result["color"] == "rgb8"
    k = frames[0].intrinsics
    np.testing.assert_allclose(result["k"], [k.fx, k.fy, k.cx, k.cy], rtol=1e-6)
    depth = np.load(tmp_path / "rs.json.npy")
    np.testing.assert_array_equal(depth, frames[result["n"] - 1].meta["depth_raw"])


def test_legacy_layout_plays_in_pyrealsense2(recording, tmp_path):
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not installable here")
    _, frames = recording
    path = write_recording(tmp_path / "old.bag", frames, WriteOptions(legacy_images=True))
    result = _run(
        """
        import json, sys
        import numpy as np, pyrealsense2 as rs
        pipe, cfg = rs.pipeline(), rs.config()
        cfg.enable_device_from_file(sys.argv[1], repeat_playback=False)
        pipe.start(cfg)
        fs = pipe.wait_for_frames(10000)
        d = fs.get_depth_frame()
        json.dump({"n": d.get_frame_number(), "units": d.get_units()}, open(sys.argv[2], "w"))
        pipe.stop()
        """,
        path,
        tmp_path / "old.json",
    )
    assert result["units"] == pytest.approx(0.001)
