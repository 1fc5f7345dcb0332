"""``preview.png`` in every output folder; ``--rerun FILE.rrd`` read back with Rerun's reader."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from capture.cli import main
from capture.outputs import preview as pv
from capture.synth.recording import synthesize
from capture.synth.render import TurntableScene
from capture.synth.shapes import blob
from img_core.io import write_points_ply

FAST = ["--ref-vertices", "642", "--stages", "global,coarse", "--epochs-scale", "0.1", "-q"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    v, f = blob()
    out = tmp_path_factory.mktemp("rec") / "scan.bag"
    synthesize(v, f, out, TurntableScene(views=10, width=320, height=240, seed=3))
    return out


def _varied(image: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> bool:
    cell = image[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64)
    return bool(cell.std(axis=0).max() > 10)


def _entities(path: Path) -> dict[str, dict[str, object]]:
    """Per entity: its component names, rows logged, and the length of the last row of each
    list component (vertex counts), read with the Rerun SDK's own reader (``rerun.chunk``)."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, object]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        entry = out.setdefault(chunk.entity_path, {"rows": 0, "sizes": {}, "components": set()})
        entry["rows"] = int(entry["rows"]) + chunk.num_rows
        for name in batch.schema.names:
            if ":" in name:
                entry["components"].add(name)  # type: ignore[attr-defined]
                values = batch.column(name).to_pylist()
                sizes = [len(v) for v in values if v is not None]
                if sizes:
                    entry["sizes"][name] = sizes[-1]  # type: ignore[index]
    return out


def test_replay_writes_the_sheet_and_a_rerun_recording(recording: Path, tmp_path: Path) -> None:
    out, rrd = tmp_path / "out", tmp_path / "scan.rrd"
    truth = recording.with_name(recording.stem + ".truth.ply")
    rc = main(["--replay", str(recording), "-o", str(out), "--truth", str(truth),
               "--rerun", str(rrd), *FAST])
    assert rc == 0
    image = np.asarray(Image.open(out / "preview.png").convert("RGB"))
    strip = round(pv.SMALL * 120 / 160)  # the 320x240 frames kept at 160x120
    height = pv.TITLE + 2 * (pv.LABEL + pv.PANEL) + pv.LABEL + pv.SMALL + pv.LABEL + strip
    assert image.shape == (height, pv.WIDTH, 3)
    for row in range(2):  # mesh and cloud, three views each
        y0 = pv.TITLE + pv.LABEL + row * (pv.LABEL + pv.PANEL)
        for k in range(3):
            assert _varied(image, k * pv.PANEL, y0, (k + 1) * pv.PANEL, y0 + pv.PANEL), (row, k)
    y0 = pv.TITLE + 2 * (pv.LABEL + pv.PANEL) + pv.LABEL
    for k in (0, 1, 3):  # global, coarse, (no fine), the truth panel
        assert _varied(image, k * pv.SMALL, y0, (k + 1) * pv.SMALL, y0 + pv.SMALL), k
    y0 += pv.SMALL + pv.LABEL
    for k in range(4):
        assert _varied(image, k * pv.SMALL, y0, (k + 1) * pv.SMALL, y0 + strip), k

    report = json.loads((out / "report.json").read_text())
    ents = _entities(rrd)
    assert ents["/world/camera/depth"]["rows"] == report["frames_read"] == 10
    assert {"Pinhole:image_from_camera", "Transform3D:translation"} <= ents["/world/camera"][
        "components"]  # type: ignore[operator]
    assert len([e for e in ents if e.startswith("/world/views/")]) == report["frames_used"]
    assert ents["/world/cloud"]["sizes"]["Points3D:positions"] == report["input_points"]
    for stage in ("global", "coarse"):
        assert ents[f"/world/mesh/{stage}"]["sizes"]["Mesh3D:vertex_positions"] == 642
    assert "/world/mesh/fine" not in ents
    assert ents["/world/mesh/growing"]["rows"] >= 2
    assert ents["/world/mesh/growing"]["sizes"]["Mesh3D:vertex_positions"] == 642
    assert {"/world/turntable/axis", "/world/turntable/disc"} <= set(ents)
    assert not list(tmp_path.glob(".scan.rrd.partial-*"))


@pytest.fixture(scope="module")
def cloud(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    path = tmp_path_factory.mktemp("cloud") / "ellipsoid.ply"
    write_points_ply(path, d / np.linalg.norm(d, axis=1, keepdims=True) * [0.06, 0.04, 0.03])
    return path


def test_points_run_has_a_sheet_unless_turned_off(cloud: Path, tmp_path: Path) -> None:
    quick = ["--ref-vertices", "642", "--stages", "global", "--epochs-scale", "0.05", "-q"]
    assert main(["--points", str(cloud), "-o", str(tmp_path / "a"), *quick]) == 0
    image = np.asarray(Image.open(tmp_path / "a" / "preview.png").convert("RGB"))
    assert image.shape == (pv.TITLE + 2 * (pv.LABEL + pv.PANEL) + pv.LABEL + pv.SMALL,
                           pv.WIDTH, 3)
    assert main(["--points", str(cloud), "-o", str(tmp_path / "b"), "--no-preview", *quick]) == 0
    assert (tmp_path / "b" / "mesh.ply").exists()
    assert not (tmp_path / "b" / "preview.png").exists()


@pytest.mark.parametrize("target", ["missing/x.rrd", "x.txt", "adir.rrd"])
def test_an_unusable_rerun_file_is_one_error_line(target: str, cloud: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "adir.rrd").mkdir()
    out = tmp_path / "out"
    rc = main(["--points", str(cloud), "-o", str(out), "--rerun", str(tmp_path / target),
               *FAST])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err.startswith(("error: --rerun", "error: cannot write --rerun"))
    assert "\n" not in err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir.rrd"]


def test_a_failed_run_leaves_no_rerun_file(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.ply"
    bad.write_text("not a cloud\n")
    rc = main(["--points", str(bad), "-o", str(tmp_path / "out"), "--rerun",
               str(tmp_path / "x.rrd"), *FAST])
    assert rc == 1 and capsys.readouterr().err.startswith("error: ")
    assert [p.name for p in tmp_path.iterdir()] == ["bad.ply"]


def test_rerun_without_the_extra_says_how_to_install(
    cloud: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)
    rc = main(["--points", str(cloud), "-o", str(tmp_path / "out"), "--rerun",
               str(tmp_path / "x.rrd"), *FAST])
    assert rc == 1
    assert capsys.readouterr().err.strip() == (
        "error: --rerun needs the rerun extra: pip install img-capture[rerun]")
    assert not (tmp_path / "out").exists()


def test_live_logs_each_view_as_captured(tmp_path: Path) -> None:
    from capture.sources.oak import write_depthai_recording
    from capture.synth.render import render_turntable

    v, f = blob()
    camera = tmp_path / "oak.mcap"
    write_depthai_recording(render_turntable(v, f, TurntableScene(views=8, width=256,
                                                                  height=192, seed=3)), camera)
    out, rrd = tmp_path / "out", tmp_path / "live.rrd"
    rc = main(["--live", "--camera", str(camera), "--rig", "timed:90", "--settle", "0",
               "--views", "8", "-o", str(out), "--rerun", str(rrd), "--ref-vertices", "642",
               "--stages", "global", "--epochs-scale", "0.05", "-q"])
    assert rc == 0
    assert (out / "preview.png").is_file()
    chunks = []
    from rerun.chunk import RrdReader

    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path == "/world/camera/depth":
            chunks.append((chunk.timeline_names, chunk.num_rows))
    captured = sum(n for names, n in chunks if "capture" in names)
    replayed = sum(n for names, n in chunks if "frame" in names)
    assert captured == 8 and replayed == 8
    assert _entities(rrd)["/world/mesh/global"]["sizes"]["Mesh3D:vertex_positions"] == 642
