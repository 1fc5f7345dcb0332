"""``img-capture --replay`` on recordings of odd scenes, and the options that narrow the search.

The recordings are written by the project's RealSense-layout writer from rendered scenes with
a wall behind the turntable and clutter on a big table, in 0.1 mm depth units, and replayed
through the real reader, fusion and a short iMG run.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from capture.cli import main
from capture.synth.recording import synthesize
from capture.synth.render import TurntableScene
from capture.synth.sensor import SensorModel
from capture.synth.shapes import blob

QUICK = ["--ref-vertices", "642", "--stages", "global", "--epochs-scale", "0.02", "-q"]
ROOM = dict(
    width=320, height=240, camera_distance=0.45, elevation_deg=20.0, object_size=0.1,
    disc_radius=0.06, wall_distance=1.6, table_size=(1.2, 0.8), clutter=4,
    sensor=SensorModel(depth_unit=0.0001, max_range=4.0), color=False,
)  # fmt: skip


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12-view scan of the blob in front of a wall, on a table with clutter, with angles."""
    out = tmp_path_factory.mktemp("room") / "room.bag"
    v, f = blob(subdivisions=3)
    synthesize(v, f, out, TurntableScene(views=12, **ROOM))
    return out


@pytest.fixture(scope="module")
def sparse(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six views at 0, 34, 90, 180, 270, 315 degrees, recorded without angles."""
    from dataclasses import replace

    from capture.synth.render import render_turntable
    from capture.synth.writers import WriteOptions, write_recording

    scene = TurntableScene(**{**ROOM, "wall_distance": None, "clutter": 0},
                           angles=(0.0, 34.0, 90.0, 180.0, 270.0, 315.0))  # fmt: skip
    v, f = blob(subdivisions=3)
    frames = [replace(fr, turntable_deg=None) for fr in render_turntable(v, f, scene)]
    out = tmp_path_factory.mktemp("sparse") / "sparse.bag"
    write_recording(out, frames, WriteOptions())
    return out


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def test_a_room_scene_replays_with_default_settings(room: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    truth = room.with_name("room.truth.ply")
    assert main(["--replay", str(room), "-o", str(out), "--truth", str(truth), *QUICK]) == 0
    report = _report(out)
    assert report["frames_used"] == 12
    assert report["truth"]["cloud_to_truth_mean_m"] < 0.001
    assert report["fusion"]["confidence"]["confident"]
    assert report["fusion"]["planes_in_first_view"] >= 2


def test_depth_limits_and_a_region(room: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    truth = room.with_name("room.truth.ply")
    args = ["--replay", str(room), "-o", str(out), "--truth", str(truth), "--max-depth", "1.0",
            "--min-depth", "0.2", "--roi", "40,20,280,230", *QUICK]  # fmt: skip
    assert main(args) == 0
    assert _report(out)["truth"]["cloud_to_truth_mean_m"] < 0.001


def test_sparse_views_with_the_nominal_angles(sparse: Path, tmp_path: Path) -> None:
    """--angles gives 45 for a view taken at 34: a first guess, refined."""
    from capture.synth.truth import write_truth  # noqa: F401 - the truth is not written here

    out = tmp_path / "out"
    args = ["--replay", str(sparse), "-o", str(out), "--angles", "0,45,90,180,270,315", *QUICK]
    assert main(args) == 0
    report = _report(out)
    assert report["fusion"]["mode"] == "icp"  # the angles seeded the search, not fixed it
    turns = report["fusion"]["final_turns_deg"]
    # The view at 34 degrees lands at 34 (clockwise or not, by the first view's sense).
    assert min(abs(abs(turns[1]) - 34.0), abs(abs(turns[1]) - 326.0)) < 1.5


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--roi", "1,2,3"], "--roi must be X0,Y0,X1,Y1"),
        (["--roi", "10,10,5,20"], "--roi must be X0,Y0,X1,Y1"),
        (["--roi", "900,10,950,100"], "outside the 320x240 image"),
        (["--angles", "0,a,90"], "--angles must be numbers"),
        (["--angles", "0,30"], "--angles lists 2 angles but the recording has more frames"),
        (["--turn-step", "0"], "--turn-step must be within"),
        (["--min-depth", "-1"], "min_depth must be > 0"),
        (["--min-depth", "2", "--max-depth", "1"], "must be below max_depth"),
    ],
)
def test_bad_scene_options_are_one_line_errors(room: Path, tmp_path: Path, capsys, extra,
                                               message) -> None:  # fmt: skip
    out = tmp_path / "out"
    rc = main(["--replay", str(room), "-o", str(out), *extra, *QUICK])
    err = capsys.readouterr().err
    assert rc == 1
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines[-1].startswith("error: ") and message in lines[-1], err
    assert "Traceback" not in err
    assert not out.exists()
