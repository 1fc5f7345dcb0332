"""``img-capture --batch``: many inputs -> one dataset, on a local pool and on a Ray cluster.

Real workers, real meshes: two clouds, one synthetic recording and one corrupt file, each row
compared byte for byte with what the single modes write for the same input and seed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from capture.batch.inputs import expand_inputs
from capture.batch.run import EXIT_SOME_FAILED, plan_threads
from capture.cli import main
from capture.synth.recording import synthesize
from capture.synth.render import TurntableScene
from capture.synth.shapes import blob
from img_core.dataset import MANIFEST, VERTICES, load
from img_core.errors import InputError
from img_core.io import read_mesh, write_points_ply

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
QUICK = ["--ref-vertices", "642", "--stages", "global,coarse", "--epochs-scale", "0.03", "-q"]


def _ellipsoid(path: Path, axes: tuple[float, float, float], seed: int) -> Path:
    d = np.random.default_rng(seed).normal(size=(700, 3))
    points = d / np.linalg.norm(d, axis=1, keepdims=True) * np.array(axes)
    if path.suffix == ".xyz":
        np.savetxt(path, points)
    else:
        write_points_ply(path, points)
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("inputs")
    v, f = blob()
    scan = root / "scan.bag"
    synthesize(v, f, scan, TurntableScene(views=8, width=160, height=120, seed=3))
    corrupt = root / "broken.ply"
    corrupt.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 900\n")
    return {
        "egg": _ellipsoid(root / "egg.ply", (0.06, 0.04, 0.03), 1),
        "ball": _ellipsoid(root / "ball.xyz", (0.04, 0.04, 0.05), 2),
        "scan": scan,
        "broken": corrupt,
    }


@pytest.fixture(scope="module")
def single(inputs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """What the single modes write for each good input (same options and seed)."""
    out = tmp_path_factory.mktemp("single")
    meshes = {}
    for name in ("egg", "ball", "scan"):
        mode = "--replay" if name == "scan" else "--points"
        assert main([mode, str(inputs[name]), "-o", str(out / name), *QUICK]) == 0
        meshes[name] = out / name / "mesh.ply"
    return meshes


def _manifest(dataset: Path) -> list[dict]:
    return [json.loads(line) for line in (dataset / MANIFEST).read_text().splitlines()]


def _check_dataset(dataset: Path, single: dict[str, Path]) -> None:
    rows = _manifest(dataset)
    assert [(r["name"], r["status"]) for r in rows] == [
        ("egg", "done"), ("ball", "done"), ("scan", "done"), ("broken", "failed")]
    broken = rows[3]
    assert "broken.ply" in broken["error"] and "\n" not in broken["error"]
    assert broken["row"] is None
    data = load(dataset)
    assert data.vertices.shape == (3, 642, 3)
    assert data.vertices.dtype == np.float32
    for i, name in enumerate(("egg", "ball", "scan")):
        assert rows[i]["row"] == i
        v, f = read_mesh(single[name])
        np.testing.assert_array_equal(data.vertices[i], v.astype(np.float32))
        np.testing.assert_array_equal(data.faces, f)
        item = dataset / "items" / name
        assert (item / "mesh.ply").read_bytes() == single[name].read_bytes()
        assert json.loads((item / "report.json").read_text())["reference_vertices"] == 642
        assert rows[i]["points"] > 100 and rows[i]["cloud_to_mesh_mean"] > 0
    assert (dataset / "items" / "scan" / "cloud.ply").is_file()
    assert "turntable" in rows[2]["frame"]
    from PIL import Image

    with Image.open(dataset / "contact_sheet.png") as sheet:  # one thumbnail per done item
        assert sheet.width >= 2 * 96 and np.asarray(sheet).std() > 10
    assert all((dataset / "items" / n / "preview.png").is_file() for n in ("egg", "ball", "scan"))


def _batch(inputs: dict[str, Path], dataset: Path, *extra: str) -> list[str]:
    return ["--batch", *(str(inputs[k]) for k in ("egg", "ball", "scan", "broken")),
            "-o", str(dataset), *QUICK, *extra]


def _summary(dataset: Path) -> dict:
    return json.loads((dataset / "summary.json").read_text())


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _interrupt_after_first_item(command: list[str], dataset: Path) -> subprocess.CompletedProcess:
    """Run the CLI, send SIGINT once the first item is written, and wait for it to exit."""
    proc = subprocess.Popen([sys.executable, "-m", "capture.cli", *command], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            # A finished item: swapped in under its name (not its hidden staging folder).
            if [p for p in (dataset / "items").glob("*/item.json")
                    if not p.parent.name.startswith(".")]:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _check_interrupted_then_resumed(inputs, single, dataset: Path, extra: list[str]) -> None:
    command = _batch(inputs, dataset, *extra)
    cut = _interrupt_after_first_item(command, dataset)
    assert cut.returncode == 130, cut.stderr
    assert "Traceback" not in cut.stderr
    assert cut.stderr.strip().splitlines()[-1].startswith("error: interrupted;")
    part = load(dataset)  # a valid dataset of the items finished so far
    finished = [r for r in part.manifest if r["status"] != "pending"]
    assert 1 <= len(finished) < 4 and len(part) == len(part.rows)
    assert not list((dataset / "items").glob(".*partial*"))
    assert main(command) == EXIT_SOME_FAILED
    assert _summary(dataset)["computed"] == 4 - len(finished)
    _check_dataset(dataset, single)


def test_batch_on_local_workers(inputs, single, tmp_path: Path) -> None:
    dataset = tmp_path / "dataset"
    assert main(_batch(inputs, dataset, "--workers", "2")) == EXIT_SOME_FAILED
    _check_dataset(dataset, single)
    summary = _summary(dataset)
    assert summary["workers"] == 2 and summary["threads_per_worker"] >= 1
    assert summary["computed"] == 4 and len(summary["worker_start_seconds"]) == 2

    # The same command again recomputes nothing and leaves every item as it was.
    stamps = {p: p.stat().st_mtime_ns for p in (dataset / "items").rglob("*") if p.is_file()}
    assert main(_batch(inputs, dataset, "--workers", "2")) == EXIT_SOME_FAILED
    assert _summary(dataset)["computed"] == 0
    assert stamps == {p: p.stat().st_mtime_ns for p in (dataset / "items").rglob("*")
                      if p.is_file()}

    # --retry-failed tries the broken input again, and only it.
    assert main(_batch(inputs, dataset, "--retry-failed")) == EXIT_SOME_FAILED
    assert _summary(dataset)["computed"] == 1
    _check_dataset(dataset, single)


def test_a_renamed_input_is_not_meshed_again(inputs, single, tmp_path: Path) -> None:
    dataset = tmp_path / "dataset"
    assert main(["--batch", str(inputs["egg"]), "-o", str(dataset), *QUICK]) == 0
    renamed = tmp_path / "same-egg.ply"
    renamed.write_bytes(inputs["egg"].read_bytes())
    assert main(["--batch", str(renamed), "-o", str(dataset), *QUICK]) == 0
    assert _summary(dataset)["computed"] == 0
    data = load(dataset)
    assert [r["name"] for r in data.rows] == ["same-egg"]
    assert (dataset / "items" / "same-egg" / "mesh.ply").read_bytes() == \
        single["egg"].read_bytes()


def test_keys_follow_content_and_mesh_settings_only(tmp_path: Path) -> None:
    from capture.batch.keys import content_digest, item_key, settings_of
    from capture.cli import build_parser

    a = tmp_path / "a.ply"
    a.write_bytes(b"one")
    args = build_parser().parse_args(["--batch", str(a), *QUICK])
    key = item_key("cloud", content_digest(a), settings_of(args))
    again = build_parser().parse_args(["--batch", str(a), *QUICK, "--threads", "1",
                                       "--workers", "2", "-o", "elsewhere"])
    assert item_key("cloud", content_digest(a), settings_of(again)) == key
    for change in (["--seed", "1"], ["--epochs-scale", "0.04"], ["--ref-vertices", "2562"],
                   ["--no-fill-holes"], ["--max-depth", "1.0"]):
        other = build_parser().parse_args(["--batch", str(a), *QUICK, *change])
        assert item_key("cloud", content_digest(a), settings_of(other)) != key, change
    a.write_bytes(b"two")
    assert item_key("cloud", content_digest(a), settings_of(args)) != key
    assert content_digest(tmp_path / "gone.ply") == "missing"


def test_an_interrupted_local_batch_resumes(inputs, single, tmp_path: Path) -> None:
    _check_interrupted_then_resumed(inputs, single, tmp_path / "dataset", ["--workers", "2"])


def _workers_of(pid: int) -> list[int]:
    """Pids of the pool's worker processes under the driver ``pid`` (not its resource tracker)."""
    found = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        if b"spawn_main" in cmdline:
            found.append(int(child))
    return found


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_worker_killed_mid_item_costs_it_one_retry(inputs, single, tmp_path: Path) -> None:
    dataset = tmp_path / "dataset"
    proc = subprocess.Popen(
        [sys.executable, "-m", "capture.cli", "--batch", str(inputs["egg"]), str(inputs["ball"]),
         "-o", str(dataset), *QUICK, "--workers", "1"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while time.monotonic() < deadline and not workers and proc.poll() is None:
        workers = _workers_of(proc.pid)
        time.sleep(0.2)
    assert workers, proc.communicate()
    os.kill(workers[0], signal.SIGKILL)  # the OOM killer's way: no chance to clean up
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    rows = _manifest(dataset)
    assert [(r["name"], r["status"]) for r in rows] == [("egg", "done"), ("ball", "done")]
    assert (dataset / "items" / "egg" / "mesh.ply").read_bytes() == single["egg"].read_bytes()


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_batch_on_a_ray_cluster(ray_cluster, inputs, single, tmp_path: Path) -> None:
    dataset = tmp_path / "dataset"
    assert main(_batch(inputs, dataset, "--ray", "auto")) == EXIT_SOME_FAILED
    _check_dataset(dataset, single)
    assert _summary(dataset)["workers"] == 2  # the cluster's 2 CPUs, one thread each
    assert main(_batch(inputs, dataset, "--ray", "auto")) == EXIT_SOME_FAILED
    assert _summary(dataset)["computed"] == 0


def test_an_interrupted_ray_batch_resumes(ray_cluster, inputs, single, tmp_path: Path) -> None:
    # The CLI in a subprocess joins the test's cluster by its address.
    address = ray_cluster.get_runtime_context().gcs_address
    _check_interrupted_then_resumed(inputs, single, tmp_path / "dataset", ["--ray", address])


# -- the parts ----------------------------------------------------------------------------


def test_inputs_expand_folders_and_globs_skipping_sidecars(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "one.ply").write_text("x")
    (tmp_path / "a" / "scan.bag").write_text("x")
    (tmp_path / "a" / "scan.truth.ply").write_text("x")  # a synthetic recording's truth
    (tmp_path / "a" / "scan.poses.json").write_text("{}")
    (tmp_path / "a" / "notes.txt").write_text("x")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "one.ply").write_text("x")
    items, warnings = expand_inputs([str(tmp_path / "a"), str(tmp_path / "b" / "*.ply"),
                                     str(tmp_path / "a" / "one.ply"),
                                     str(tmp_path / "c" / "*.bag")])
    assert [(i.name, i.kind, i.path.parent.name) for i in items] == [
        ("one", "cloud", "a"), ("scan", "recording", "a"), ("one-2", "cloud", "b")]
    assert len(warnings) == 1 and "matches no" in warnings[0]


def test_threads_share_the_cores() -> None:
    assert plan_threads(2, 0, 8) == (4, None)
    assert plan_threads(3, 0, 2)[0] == 1
    threads, warning = plan_threads(2, 4, 4)
    assert threads == 4 and "8 threads on 4 cores" in warning


def test_load_refuses_arrays_from_another_run(tmp_path: Path) -> None:
    (tmp_path / "items").mkdir()
    np.save(tmp_path / VERTICES, np.zeros((2, 12, 3), np.float32))
    np.save(tmp_path / "faces.npy", np.zeros((20, 3), np.int32))
    (tmp_path / MANIFEST).write_text(json.dumps({"name": "a", "status": "done", "row": 0}) + "\n")
    with pytest.raises(InputError, match="manifest names 1 rows"):
        load(tmp_path)
    with pytest.raises(InputError, match="not an isomorphic-mesh dataset"):
        load(tmp_path / "items")


@pytest.mark.parametrize(
    ("given", "message"),
    [(["--workers", "0"], "--workers must be 1 .. 1024"),
     (["--truth", "t.ply"], "does not apply to --batch")],
)
def test_batch_option_errors(tmp_path: Path, given: list[str], message: str,
                             capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["--batch", str(tmp_path / "x.ply"), "-o", str(tmp_path / "d"), *given])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [err[0]] and message in err[0] and err[0].startswith("error:")
    assert not (tmp_path / "d").exists()


def test_batch_only_options_need_batch(tmp_path: Path, capsys) -> None:
    rc = main(["--points", "x.ply", "-o", str(tmp_path / "o"), "--workers", "2"])
    assert rc == 1 and "applies to --batch only" in capsys.readouterr().err
