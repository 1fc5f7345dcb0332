"""``img-capture --points``: a real (small) iMG run, and bad input that writes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture.cli import main
from img_core.geometry.intersections import self_intersections
from img_core.geometry.metrics import point_to_mesh
from img_core.io import read_mesh, write_points_ply
from img_core.reference import icosphere_reference


def _ellipsoid_points(n: int = 600, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * np.array([0.06, 0.04, 0.03]) + np.array([0.2, -0.1, 0.05])


def test_points_run_writes_isomorphic_mesh_and_report(tmp_path: Path) -> None:
    cloud = tmp_path / "ellipsoid.ply"
    pts = _ellipsoid_points()
    write_points_ply(cloud, pts)
    out = tmp_path / "out"
    rc = main(["--points", str(cloud), "-o", str(out), "--ref-vertices", "642",
               "--stages", "global,coarse", "--epochs-scale", "0.15", "-q"])
    assert rc == 0
    v, f = read_mesh(out / "mesh.ply")
    ref = icosphere_reference(642)
    assert v.shape == (642, 3)
    np.testing.assert_array_equal(f, ref.faces)
    report = json.loads((out / "report.json").read_text())
    assert report["input_points"] == 600
    assert report["reference_vertices"] == 642 and report["reference_faces"] == 1280
    assert [s["name"] for s in report["stages"]] == ["global", "coarse"]
    assert all(s["seconds"] > 0 for s in report["stages"])
    assert report["machine"]["device"] == "cpu"
    assert report["machine"]["precision"] in ("float32", "bfloat16")
    # The mesh is in the input's units and frame, and hugs the cloud (semi-axes 30-60 mm).
    d = point_to_mesh(pts, v, f)
    assert d.mean() < 0.004
    assert report["pm_distance_cloud_to_mesh"] == pytest.approx(d.mean(), rel=1e-3)
    assert not list(tmp_path.glob(".out.partial-*"))


@pytest.mark.parametrize(
    ("content", "suffix", "message"),
    [
        (None, ".ply", "not found"),
        (b"", ".xyz", "no points|cannot read"),
        (b"1 2 3\n" * 50, ".xyz", "at least 100"),
        (b"nan 1 2\n" + b"1 2 3\n4 5 6\n" * 100, ".xyz", "NaN"),
        (b"garbage", ".las", "unsupported"),
        (b"v 1 2 x\n", ".obj", "malformed"),
    ],
)
def test_bad_clouds_give_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes | None, suffix: str,
    message: str,
) -> None:
    path = tmp_path / f"cloud{suffix}"
    if content is not None:
        path.write_bytes(content)
    out = tmp_path / "out"
    rc = main(["--points", str(path), "-o", str(out), "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert err.startswith("error: ") and "\n" not in err
    import re

    assert re.search(message, err)
    assert not out.exists()


def test_bad_reference_size(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cloud = tmp_path / "c.ply"
    write_points_ply(cloud, _ellipsoid_points())
    assert main(["--points", str(cloud), "-o", str(tmp_path / "o"), "--ref-vertices", "1000"]) == 1
    assert "10*n^2+2" in capsys.readouterr().err


@pytest.mark.slow
def test_a_turntable_hole_is_spanned_flat_unless_disabled(tmp_path: Path, holed_cube) -> None:
    cloud = tmp_path / "box.ply"
    write_points_ply(cloud, holed_cube(20, 50.0, 42.0))  # a 100 mm cube, mm
    g = np.linspace(-35.0, 35.0, 11)
    bottom = np.stack([*np.meshgrid(g, g), np.full((11, 11), -50.0)], axis=-1).reshape(-1, 3)
    meshes, filled = {}, {}
    for flag in ([], ["--no-fill-holes"]):
        out = tmp_path / f"out{len(flag)}"
        rc = main(["--points", str(cloud), "-o", str(out), "--ref-vertices", "642",
                   "--stages", "global", "--epochs-scale", "0.5", "-q", *flag])
        assert rc == 0
        meshes[bool(flag)], f = read_mesh(out / "mesh.ply")
        report = json.loads((out / "report.json").read_text())
        filled[bool(flag)] = report["stages"][0]["filled_vertices"]
        # The count generate() made to weigh the last fill is the mesh's own.
        assert report["stages"][0]["self_intersections"] == self_intersections(
            meshes[bool(flag)], f)
    # Same seed, same R1: the fill moved exactly the vertices it reports, and only those.
    assert filled[True] == 0 and filled[False] > 0
    moved = np.linalg.norm(meshes[False] - meshes[True], axis=1) > 1e-9
    assert moved.sum() == filled[False]
    # They lie over the hole (|x|, |y| < 42 mm) or next to it, on the bottom's side of the cube,
    # around its centre, flatter than R1 left them, and the bottom face's farthest point from
    # the mesh comes closer. (Where R1 already spans the hole within a millimetre, as on the
    # AMD machine since dd7e480, the fill's plane can lie a few tenths of a millimetre off the
    # face, so the mean distance is not a test of it.) How many sit on the rim rather than
    # inside depends on R1, which differs between CPUs (float32 or bfloat16 training steps):
    # 5 of 12 inside on a 2-core AMD EPYC, all within a point spacing (5 mm).
    over = meshes[True][moved]
    assert np.abs(over[:, :2]).max() < 52.0 and over[:, 2].max() < -40.0, over[:, 2].max()
    assert (np.abs(over[:, :2]).max(axis=1) < 47.0).mean() > 0.5
    assert np.abs(over[:, :2].mean(axis=0)).max() < 21.0
    assert np.ptp(meshes[False][moved][:, 2]) < np.ptp(over[:, 2])
    sag = {k: point_to_mesh(bottom, v, f).max() for k, v in meshes.items()}
    assert sag[False] < sag[True]


def test_points_runs_without_open3d(tmp_path: Path) -> None:
    """Open3D made unimportable in a fresh interpreter: the large cloud is still reduced (our
    farthest-point sampling, the same points as Open3D's) and the report's distances come from
    img_core's own exact query, which agrees with Open3D's."""
    import subprocess
    import sys

    from capture.app import farthest_points, reduce_points

    cloud = tmp_path / "big.ply"
    d = np.random.default_rng(3).normal(size=(3000, 3))
    points = d / np.linalg.norm(d, axis=1, keepdims=True) * [0.05, 0.04, 0.03]
    write_points_ply(cloud, points)
    np.testing.assert_array_equal(farthest_points(points, 400), reduce_points(points, 400)[0])
    out = tmp_path / "out"
    code = ("import sys; sys.modules['open3d'] = None\n"
            "from capture.cli import main\n"
            f"rc = main(['--points', {str(cloud)!r}, '-o', {str(out)!r}, '--ref-vertices', "
            "'642', '--stages', 'global', '--epochs-scale', '0.05', '-q'])\n"
            "assert 'open3d' not in sys.modules or sys.modules['open3d'] is None\n"
            "sys.exit(rc)\n")
    ran = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=False)
    assert ran.returncode == 0, ran.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["distances_by"].startswith("img_core.geometry.closest")
    assert report["reduction"]["kept_points"] == 2500
    v, f = read_mesh(out / "mesh.ply")
    kept = farthest_points(points, 2500)
    centre = 0.5 * (kept.min(0) + kept.max(0))
    expected = point_to_mesh(kept - centre, v - centre, f).mean()
    assert report["pm_distance_cloud_to_mesh"] == pytest.approx(expected, rel=0.01)
