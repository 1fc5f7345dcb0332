"""``img-capture --live`` without hardware: a depthai recording as the camera, a timed rig."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture.cli import main
from capture.sources import open_source
from capture.sources.oak import write_depthai_recording
from capture.synth.render import TurntableScene, render_turntable
from capture.synth.shapes import blob
from img_core.io import read_mesh


@pytest.fixture(scope="module")
def depthai_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    v, f = blob()
    scene = TurntableScene(views=12, width=256, height=192, seed=3)
    path = tmp_path_factory.mktemp("live") / "oak.mcap"
    write_depthai_recording(render_turntable(v, f, scene), path)
    return path


def test_live_scan_records_fuses_and_meshes(depthai_mcap: Path, tmp_path: Path) -> None:
    out, rec = tmp_path / "out", tmp_path / "scan.db3"
    rc = main([
        "--live", "--camera", str(depthai_mcap), "--rig", "timed:60", "--settle", "0",
        "--views", "12", "--record", str(rec), "-o", str(out), "--ref-vertices", "642",
        "--stages", "global", "--epochs-scale", "0.1", "-q",
    ])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["mode"] == "live"
    assert report["frames_used"] == 12
    v, f = read_mesh(out / "mesh.ply")
    assert v.shape == (642, 3) and f.shape == (1280, 3)
    assert (out / "cloud.ply").is_file()
    # The recording replays through our own reader, with the rig's angles.
    with open_source(rec) as src:
        angles = [fr.turntable_deg for fr in src.frames()]
    np.testing.assert_allclose(np.asarray(angles) - angles[0], np.arange(12) * 30.0, atol=1e-3)


def test_live_without_device_is_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["--live", "-o", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert err[-1].startswith("error: no OAK device connected")
    assert not (tmp_path / "o").exists()
