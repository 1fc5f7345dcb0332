"""``img-capture --replay``: synthetic noisy, occluded recordings end to end, and bad ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture.cli import main
from capture.synth.recording import synthesize
from capture.synth.render import TurntableScene
from capture.synth.shapes import blob
from img_core.io import read_mesh
from img_core.reference import icosphere_reference

FAST = ["--ref-vertices", "642", "--stages", "global,coarse", "--epochs-scale", "0.25", "-q"]


@pytest.fixture(scope="module", params=["scan.bag", "scan.db3"])
def recording(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    v, f = blob()
    # Default sensor model: z^2 noise, quantisation, flying pixels, dropouts; plus the pole.
    scene = TurntableScene(views=12, width=320, height=240, occluder=True, seed=5)
    out = tmp_path_factory.mktemp("rec") / request.param
    synthesize(v, f, out, scene)
    return out


def test_replay_end_to_end(recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    truth = recording.with_name(recording.stem + ".truth.ply")
    rc = main(["--replay", str(recording), "-o", str(out), "--truth", str(truth), *FAST])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["frames_read"] == 12 and report["frames_used"] == 12
    assert report["unit"] == "m"
    assert np.asarray(report["output_from_first_camera"]).shape == (4, 4)
    # Fusion: the fused cloud lies on the true surface, the views are registered.
    assert report["truth"]["cloud_to_truth_mean_m"] < 0.0015
    errors = [v["rotation_error_deg"] for v in report["fusion"]["views"]]
    assert max(errors) < 1.0
    # iMG: an isomorphic mesh close to the 15 cm object even with few training steps.
    v, f = read_mesh(out / "mesh.ply")
    assert v.shape == (642, 3)
    np.testing.assert_array_equal(f, icosphere_reference(642).faces)
    assert report["isomorphic"] is True
    assert report["truth"]["pm_distance_m"] < 0.006
    pms = report["truth"]["stages_pm_distance_m"]
    assert set(pms) == {"global", "coarse"} and max(pms.values()) < 0.006
    cloud = np.asarray(__import__("open3d").io.read_point_cloud(str(out / "cloud.ply")).points)
    assert 2000 <= len(cloud) <= 2600


def _corrupt(kind: str, path: Path, good: Path) -> None:
    if kind == "text":
        path.write_text("this is not a bag\n")
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[: good.stat().st_size // 3])
    elif kind == "empty":
        path.write_bytes(b"")


@pytest.mark.parametrize("kind", ["text", "truncated", "empty", "missing"])
def test_bad_recordings_give_one_line_error_and_write_nothing(
    kind: str, recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / f"bad{recording.suffix}"
    _corrupt(kind, bad, recording)
    out = tmp_path / "out"
    rc = main(["--replay", str(bad), "-o", str(out), *FAST])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert err.startswith("error: ") and "\n" not in err
    assert not out.exists()
    assert not list(tmp_path.glob(".out.partial-*"))


def test_existing_outputs_survive_a_failed_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "mesh.ply").write_text("previous result")
    (tmp_path / "bad.bag").write_text("junk")
    assert main(["--replay", str(tmp_path / "bad.bag"), "-o", str(out), *FAST]) == 1
    assert (out / "mesh.ply").read_text() == "previous result"
