"""A corpus of bad and odd inputs: each ends in one ``error:`` line, no traceback, the exit code
it should, and OUTDIR as it was (absent, or holding its old files untouched).

Every reader, option and output-path kind is here, plus the inputs the fuzzers (fuzz/) found.
"""

from __future__ import annotations

import os
import re
import shutil
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from capture.cli import main
from img_core.io import write_points_ply

CORPUS = Path(__file__).parent / "corpus"
QUICK = ["--epochs-scale", "0.02", "--ref-vertices", "642", "-q"]


def _sphere(n: int = 600, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * 0.05


def _ply_header(n: int, fmt: str = "binary_little_endian", extra: str = "") -> bytes:
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
            f"property float z\n{extra}end_header\n").encode()


def _pcd_header(n: int, data: str = "binary", fields: str = "x y z") -> bytes:
    k = len(fields.split())
    return (f"VERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * k)}\n"
            f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def _rows(points: np.ndarray, prefix: str = "") -> bytes:
    return "".join(f"{prefix}{x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in points).encode()


def _cut(data: bytes, share: float = 0.5) -> bytes:
    return data[: int(len(data) * share)]


@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> dict[str, Path]:
    """One valid small file of every kind, written by our own writers."""
    from capture.sources.oak import write_depthai_recording
    from capture.synth import TurntableScene, render_turntable
    from capture.synth.exports import write_r3d, write_stray
    from capture.synth.shapes import superquadric
    from capture.synth.writers import write_recording

    root = tmp_path_factory.mktemp("samples")
    v, f = superquadric(subdivisions=1)
    frames = list(render_turntable(v, f, TurntableScene(views=3, width=32, height=24)))
    out = {name: write_recording(root / name, frames) for name in ("s.bag", "s.db3", "s.mcap")}
    write_depthai_recording(frames, root / "dai.mcap")
    out["dai.mcap"] = root / "dai.mcap"
    out["s.r3d"] = write_r3d(frames, root / "s.r3d", rgb_scale=2.0)
    out["stray"] = write_stray(frames, root / "stray", rgb_size=(64, 48))
    write_points_ply(root / "c.ply", _sphere())
    out["c.ply"] = root / "c.ply"
    return out


Make = Callable[[Path, dict[str, Path]], list[str]]
CASES: dict[str, tuple[Make, int, str]] = {}


def case(name: str, code: int, message: str) -> Callable[[Make], Make]:
    def add(make: Make) -> Make:
        CASES[name] = (make, code, message)
        return make
    return add


def cloud(name: str, suffix: str, data: bytes | Callable[[], bytes], message: str) -> None:
    def make(tmp: Path, samples: dict[str, Path]) -> list[str]:
        path = tmp / f"cloud{suffix}"
        path.write_bytes(data() if callable(data) else data)
        return ["--points", str(path)]
    CASES[name] = (make, 1, message)


S = _sphere()
_bin = _ply_header(600) + S.astype("<f4").tobytes()
# -- clouds: files ------------------------------------------------------------------------
cloud("empty-xyz", ".xyz", b"", "no points|cannot read")
cloud("nan-xyz", ".xyz", b"nan 1 2\n" + _rows(S), "NaN or inf")
cloud("plus-inf-xyz", ".xyz", b"+inf 0.1 0.2\n" + _rows(S), "NaN or inf")
cloud("plus-inf-ascii-ply", ".ply",
      _ply_header(601, "ascii") + b"+inf 0.1 0.2\n" + _rows(S), "NaN or inf")
cloud("binary-ply-cut-in-half", ".ply", _cut(_bin), "truncated .* 600 vertex")
cloud("ply-header-only", ".ply", _ply_header(600), "truncated")
cloud("ply-faces-cut", ".ply",
      _ply_header(600, extra="element face 10\nproperty list uchar int vertex_indices\n")
      + S.astype("<f4").tobytes() + b"\x03" + b"\0" * 12, "truncated .* face")
cloud("ascii-ply-short", ".ply", _ply_header(600, "ascii") + _rows(S[:300]), "truncated")
cloud("ascii-ply-words", ".ply", _ply_header(3, "ascii") + b"1 2 3\na b c\n4 5 6\n", "damaged")
cloud("ply-bad-magic", ".ply", b"plx\n" + _bin[4:], "not a PLY")
cloud("ply-no-end-header", ".ply", b"ply\nformat ascii 1.0\n" + b"x" * 100, "no complete header")
cloud("ply-no-vertex", ".ply", b"ply\nformat ascii 1.0\nelement face 0\n"
      b"property list uchar int vertex_indices\nend_header\n", "no vertex element")
cloud("ply-no-z", ".ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
      b"property float y\nend_header\n1 2\n", "no x, y and z")
cloud("ply-unknown-type", ".ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
      b"property quad x\nend_header\n", "malformed header")
cloud("ply-unknown-format", ".ply", _ply_header(1, "binary_middle_endian") + b"\0" * 12,
      "unknown PLY format")
cloud("ply-negative-count", ".ply", _ply_header(-5), "negative")
cloud("ply-huge-count", ".ply", _ply_header(10**15) + b"\0" * 120, "truncated")
cloud("pcd-binary-cut", ".pcd", _cut(_pcd_header(600) + S.astype("<f4").tobytes()), "truncated")
cloud("pcd-ascii-short", ".pcd", _pcd_header(600, "ascii") + _rows(S[:10]), "truncated")
cloud("pcd-no-z", ".pcd", _pcd_header(600, "ascii", "x y") + b"1 2\n" * 600, "no x, y and z")
cloud("pcd-unknown-data", ".pcd", _pcd_header(1, "zipped") + b"\0" * 12, "unknown PCD DATA")
cloud("pcd-garbage", ".pcd", bytes(range(256)) * 4, "cannot read")
cloud("xyz-ragged", ".xyz", _rows(S) + b"0.1 0.2\n", "cannot read")
cloud("xyz-two-columns", ".xyz", b"0.1 0.2\n" * 300, "hold 2 numbers")  # found by fuzzing
cloud("xyz-one-number", ".xyz", b"5\n", "hold 1 numbers")  # found by fuzzing
cloud("xyz-binary", ".xyz", bytes(range(256)) * 8, "cannot read")
cloud("obj-malformed", ".obj", b"v 1 2 x\n", "malformed")
cloud("obj-faces-only", ".obj", b"f 1 2 3\n", "no points")
cloud("off-garbage", ".off", b"OFF\n3 1 zero\n", "cannot read|no points")
cloud("stl-garbage", ".stl", b"\x00" * 40, "cannot read|no points")
cloud("unknown-suffix", ".las", b"LASF", "unsupported")
# -- clouds: shapes and units -------------------------------------------------------------
cloud("too-few-points", ".xyz", _rows(S[:50]), "at least 100")
cloud("collinear-3000", ".xyz", lambda: _rows(np.linspace(0, 1, 3000)[:, None] * [1, 2, 3]),
      "on a line")
cloud("coincident", ".xyz", _rows(np.ones((500, 3))), "coincide")
cloud("five-distinct", ".xyz", _rows(np.repeat(S[:5], 100, axis=0)), "only 5 distinct")
cloud("scaled-1e25", ".xyz", lambda: _rows(S * 1e25), "float32")
cloud("tiny-1e-20", ".xyz", lambda: _rows(S * 1e-20), "float32")
cloud("offset-1e14", ".xyz", lambda: _rows(S + 1e14), "move it near the origin")


@case("fuzz-xyz-one-column", 1, "x y z needs 3")
def _(tmp, samples):
    return ["--points", str(CORPUS / "fuzz-xyz-one-column.xyz")]


@case("points-is-a-folder", 1, "not found")
def _(tmp, samples):
    (tmp / "dir.ply").mkdir()
    return ["--points", str(tmp / "dir.ply")]


@case("points-missing", 1, "not found")
def _(tmp, samples):
    return ["--points", str(tmp / "gone.ply")]


# -- recordings ---------------------------------------------------------------------------
def recording(name: str, sample: str, change: Callable[[bytes], bytes], message: str,
              suffix: str | None = None) -> None:
    def make(tmp: Path, samples: dict[str, Path]) -> list[str]:
        src = samples[sample]
        path = tmp / f"rec{suffix or src.suffix}"
        path.write_bytes(change(src.read_bytes()))
        return ["--replay", str(path)]
    CASES[name] = (make, 1, message)


recording("bag-text", "s.bag", lambda d: b"hello\n", "not a ROS1 bag")
recording("bag-cut", "s.bag", _cut, "truncated or damaged")
recording("bag-empty", "s.bag", lambda d: b"", "not a ROS1 bag|empty|truncated")
recording("db3-cut", "s.db3", _cut, "truncated or damaged|not an sqlite3")
recording("db3-zeroed-tail", "s.db3", lambda d: d[:4096] + b"\0" * (len(d) - 4096),
          "truncated or damaged|no depth|not an sqlite3|damaged")
recording("ros2-mcap-cut", "s.mcap", lambda d: _cut(d, 0.6), "truncated or damaged")
recording("ros2-mcap-text", "s.mcap", lambda d: b"not mcap", "not an MCAP")
recording("depthai-mcap-cut", "dai.mcap", lambda d: _cut(d, 0.6), "incomplete|truncated")
recording("r3d-garbage", "s.r3d", lambda d: b"PK\x03\x04" + b"\0" * 50, "r3d|zip|damaged")
recording("r3d-cut", "s.r3d", _cut, "r3d|zip|damaged|truncated")
recording("unknown-recording-suffix", "s.bag", lambda d: b"notes\n", "unsupported recording",
          ".txt")
for _name in ("fuzz-bag-depth-unit-text.bag", "fuzz-bag-depth-unit-short.bag",
              "fuzz-db3-topic-bytes.db3"):
    CASES[_name.rsplit(".", 1)[0]] = (
        lambda tmp, samples, n=_name: ["--replay", str(CORPUS / n)], 1,
        "depth unit|truncated or damaged")


@case("r3d-without-metadata", 1, "metadata")
def _(tmp, samples):
    path = tmp / "bare.r3d"
    with zipfile.ZipFile(samples["s.r3d"]) as src, zipfile.ZipFile(path, "w") as dst:
        for item in src.namelist():
            if item != "metadata":
                dst.writestr(item, src.read(item))
    return ["--replay", str(path)]


def stray(name: str, change: Callable[[Path], None], message: str) -> None:
    def make(tmp: Path, samples: dict[str, Path]) -> list[str]:
        folder = tmp / "stray"
        shutil.copytree(samples["stray"], folder)
        change(folder)
        return ["--replay", str(folder)]
    CASES[name] = (make, 1, message)


stray("stray-empty-folder", lambda f: [p.unlink() for p in f.rglob("*") if p.is_file()],
      "unsupported recording|odometry|camera_matrix|Stray")
stray("stray-no-odometry", lambda f: (f / "odometry.csv").unlink(), "odometry.csv")
stray("stray-bad-camera-matrix", lambda f: (f / "camera_matrix.csv").write_text("1,2\n"),
      "camera matrix")
stray("stray-png-cut", lambda f: [p.write_bytes(_cut(p.read_bytes()))
                                  for p in (f / "depth").glob("*.png")],
      "damaged|truncated|cannot read|png")
stray("stray-odometry-words", lambda f: (f / "odometry.csv").write_text("a,b,c\n1,x,y\n"),
      "odometry")


@case("recording-missing", 1, "recording not found")
def _(tmp, samples):
    return ["--replay", str(tmp / "gone.bag")]


# -- options ------------------------------------------------------------------------------
def option(name: str, extra: list[str], message: str, code: int = 1,
           mode: str = "points") -> None:
    def make(tmp: Path, samples: dict[str, Path]) -> list[str]:
        source = ["--points", str(samples["c.ply"])] if mode == "points" else \
            ["--replay", str(samples["s.bag"])]
        return [*source, *extra]
    CASES[name] = (make, code, message)


option("max-frames-0", ["--max-frames", "0"], "--max-frames must be >= 1", mode="replay")
option("max-frames-negative", ["--max-frames", "-3"], "--max-frames must be >= 1",
       mode="replay")
option("max-frames-word", ["--max-frames", "all"], "invalid int value", code=2, mode="replay")
option("points-target-negative", ["--points-target", "-1"], "--points-target must be >= 0")
option("points-target-0-replay", ["--points-target", "0"], "applies to --points",
       mode="replay")
option("epochs-scale-0", ["--epochs-scale", "0"], "--epochs-scale must be > 0")
option("epochs-scale-nan", ["--epochs-scale", "nan"], "--epochs-scale must be > 0")
option("epochs-scale-inf", ["--epochs-scale", "inf"], "--epochs-scale must be > 0")
option("ref-vertices-1000", ["--ref-vertices", "1000"], r"10\*n\^2\+2")
option("ref-vertices-0", ["--ref-vertices", "0"], r"10\*n\^2\+2")
option("ref-vertices-10000002", ["--ref-vertices", "10000002"], "GB available: at most")
option("stages-not-prefix", ["--stages", "fine"], "prefix of global,coarse,fine")
option("stages-unknown", ["--stages", "global,shiny"], "prefix of global,coarse,fine")
option("threads-negative", ["--threads", "-1"], "--threads must be >= 0")
option("seed-negative", ["--seed", "-1"], "--seed must be")
option("views-2", ["--views", "2"], "--views must be >= 3")
option("settle-negative", ["--settle", "-1"], "--settle must be")
option("truth-missing", ["--truth", "/nonexistent/truth.ply"], "truth mesh not found",
       mode="replay")
option("reference-missing", ["--reference", "/nonexistent/ref.obj"], "mesh not found")
option("device-unknown", ["--device", "tpu"], "invalid choice", code=2)


@case("reference-garbage", 1, "cannot read mesh|no triangles")
def _(tmp, samples):
    (tmp / "ref.obj").write_text("v 0 0 0\nv 1 0 0\n")
    return ["--points", str(samples["c.ply"]), "--reference", str(tmp / "ref.obj")]


# -- output paths -------------------------------------------------------------------------
@case("outdir-is-a-file", 1, "is an existing file")
def _(tmp, samples):
    return ["--points", str(samples["c.ply"]), "-o", str(tmp / "out" / "a-file")]


@case("outdir-under-a-file", 1, "is a file")
def _(tmp, samples):
    return ["--points", str(samples["c.ply"]), "-o", str(tmp / "out" / "a-file" / "sub")]


@case("output-name-is-a-folder", 1, "a folder is in its place")
def _(tmp, samples):
    (tmp / "out" / "mesh.ply").mkdir(parents=True)
    return ["--points", str(samples["c.ply"]), "--stages", "global"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input(name: str, tmp_path: Path, samples, capfd: pytest.CaptureFixture[str]):
    make, code, message = CASES[name]
    out = tmp_path / "out"
    if name.startswith(("outdir", "output")) or zlib.crc32(name.encode()) % 2:
        out.mkdir(exist_ok=True)
        (out / "old.txt").write_text("from an earlier run\n")
        (out / "a-file").write_text("not a folder\n")
    argv = make(tmp_path, samples)
    if "-o" not in argv:
        argv += ["-o", str(out)]
    before = _tree(tmp_path)
    try:
        rc = main([*QUICK, *argv])  # the case's own options win
    except SystemExit as exc:  # argparse: usage and one error line
        rc = exc.code
    err = capfd.readouterr().err
    assert rc == code, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    assert re.search(message, errors[0]), errors[0]
    if code == 1:
        assert err.strip().splitlines()[-1].startswith("error: "), err
    assert _tree(tmp_path) == before  # OUTDIR as it was, nothing staged left beside it


def _tree(root: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_outdir_without_permission(tmp_path: Path, samples, capfd) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        rc = main(["--points", str(samples["c.ply"]), "-o", str(locked / "out"), *QUICK])
    finally:
        locked.chmod(0o700)
    err = capfd.readouterr().err
    assert rc == 1 and "permission denied" in err and "Traceback" not in err
    assert not list(locked.iterdir())


def test_corpus_size() -> None:
    assert len(CASES) >= 40
