"""``python -m capture.synth``: a recording plus its truth files, readable by our sources."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.errors import CaptureError
from capture.sources import open_source
from capture.synth import TurntableScene, true_poses
from capture.synth.__main__ import main
from capture.synth.recording import load_mesh, synthesize
from capture.synth.truth import load_truth, truth_paths


def test_cli_writes_bag_and_truth(tmp_path, capsys):
    out = tmp_path / "scan.bag"
    args = ["blob", "-o", str(out), "--views", "4", "--size", "96x72", "--occluder"]
    assert main(args) == 0
    assert "wrote" in capsys.readouterr().out
    ply, poses = truth_paths(out)
    assert (ply.name, poses.name) == ("scan.truth.ply", "scan.poses.json")
    truth = load_truth(out)
    assert truth.camera_to_object.shape == (4, 4, 4)
    np.testing.assert_allclose(truth.turntable_deg, [0, 90, 180, 270])
    # The truth mesh is the placed object: 15 cm across, standing on the disc at z = 0.
    extent = np.ptp(truth.vertices, axis=0)
    assert extent.max() == pytest.approx(0.15)
    assert truth.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    doc = json.loads(poses.read_text())
    assert doc["unit"] == "m" and doc["turntable"]["axis"] == [0.0, 0.0, 1.0]
    with open_source(out) as src:
        frames = list(src.frames())
    assert [f.turntable_deg for f in frames] == [0.0, 90.0, 180.0, 270.0]
    assert frames[0].depth.shape == (72, 96)


def test_poses_json_matches_the_renderer(tmp_path):
    v, f = load_mesh("rounded-box")
    scene = TurntableScene(views=3, width=64, height=48, start_deg=30.0)
    made = synthesize(v, f, tmp_path / "s.mcap", scene)
    truth = load_truth(made.recording)
    np.testing.assert_allclose(truth.camera_to_object, true_poses(scene))
    doc = json.loads(made.poses.read_text())
    axis_cam = np.asarray(doc["turntable"]["axis_in_camera"])
    # The turntable axis, seen from the tripod, points up: against the camera's y (down) axis.
    assert axis_cam[1] < -0.8 and np.linalg.norm(axis_cam) == pytest.approx(1.0)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["no-such-mesh.ply", "-o", str(tmp_path / "x.bag")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: mesh not found") and err.count("\n") == 1
    assert main(["blob", "-o", str(tmp_path / "x.bag"), "--size", "big"]) == 1
    assert "--size must look like 640x480" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_load_mesh_reads_files(tmp_path):
    import trimesh

    path = tmp_path / "box.ply"
    trimesh.creation.box().export(path)
    v, f = load_mesh(path)
    assert v.shape == (8, 3) and f.shape == (12, 3)
    (tmp_path / "bad.ply").write_text("not a mesh")
    with pytest.raises(CaptureError, match=r"bad\.ply"):
        load_mesh(tmp_path / "bad.ply")
