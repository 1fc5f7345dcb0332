"""Ctrl-C at every stage leaves OUTDIR as it was (exit 130); a full disk is one error line; the
same seed writes the same bytes.

The CLI runs in a subprocess with the documented test hook ``IMG_CAPTURE_TEST_PAUSE`` (see
capture.app.TEST_PAUSE): it waits at the named stage until the test sends SIGINT.
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from capture.cli import main
from img_core.io import write_points_ply

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "recordings" / "sample_turntable.bag"
QUICK = ["--epochs-scale", "0.02", "--ref-vertices", "642", "-q", "--threads", "1"]


@pytest.fixture(scope="module")
def cloud(tmp_path_factory) -> Path:
    rng = np.random.default_rng(1)
    d = rng.normal(size=(800, 3))
    path = tmp_path_factory.mktemp("cloud") / "ellipsoid.ply"
    write_points_ply(path, d / np.linalg.norm(d, axis=1, keepdims=True) * [0.06, 0.04, 0.03])
    return path


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return {**env, **extra}


def _tree(root: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize(
    ("stage", "source"),
    [("reading", "points"), ("global", "points"), ("coarse", "points"), ("fine", "points"),
     ("writing", "points"), ("reading", "replay"), ("fusion", "replay")],
)
def test_sigint_at_a_stage_leaves_outdir_as_it_was(tmp_path: Path, cloud: Path, stage: str,
                                                   source: str) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "mesh.ply").write_text("an earlier run's mesh\n")
    before = _tree(tmp_path)
    given = ["--points", str(cloud)] if source == "points" else \
        ["--replay", str(BAG), "--max-frames", "6"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "capture.cli", *given, "-o", str(out), *QUICK],
        stderr=subprocess.PIPE, text=True, env=_env(IMG_CAPTURE_TEST_PAUSE=stage))
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if f"test hook: paused at {stage}" in line:
                proc.send_signal(signal.SIGINT)
                break
        rest = proc.stderr.read()
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = "".join(seen) + rest
    assert f"paused at {stage}" in err, err
    assert rc == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "error: interrupted; nothing was written"
    assert _tree(tmp_path) == before


def test_a_full_disk_is_one_error_line(tmp_path: Path, cloud: Path) -> None:
    """Files may grow to 20 kB only (RLIMIT_FSIZE): mesh.ply (642 vertices, 24 kB) fails."""
    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # write() fails with EFBIG instead

    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "capture.cli", "--points", str(cloud), "-o", str(out),
         "--stages", "global", *QUICK],
        capture_output=True, text=True, env=_env(), preexec_fn=small_files, timeout=300)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: cannot write outputs for")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_same_seed_same_mesh_bytes(tmp_path: Path, cloud: Path) -> None:
    meshes = []
    for run in range(2):
        out = tmp_path / f"run{run}"
        assert main(["--points", str(cloud), "-o", str(out), "--seed", "3", *QUICK]) == 0
        meshes.append((out / "mesh.ply").read_bytes())
    assert meshes[0] == meshes[1]
