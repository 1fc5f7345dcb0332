"""The benchmark driver: real (tiny) iMG runs, split by seed, written as JSON and merged back."""

from __future__ import annotations

import json

import pytest

from img_core.bench import run as bench
from img_core.config import ImgConfig
from img_core.errors import InputError

TINY = ["--experiments", "1", "--shapes", "ellipsoid", "--ref-vertices", "642", "--points", "300",
        "--epoch-scale", "0.02", "--no-self-intersections", "--markdown"]


def _records(path, shape: str | None = None) -> dict[int, dict]:
    """The runs in a bench JSON file by seed (only ``shape``'s when given)."""
    return {r["seed"]: r for r in json.loads(path.read_text()) if shape in (None, r["shape"])}


def test_split_seeds_merge_into_one_table_without_rerunning(tmp_path, capsys, monkeypatch):
    a, b, both = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "both.json"
    assert bench.main([*TINY, "--seeds", "1", "--json", str(a)]) == 0
    assert bench.main([*TINY, "--seeds", "1", "--first-seed", "1", "--json", str(b)]) == 0
    first, second = _records(a), _records(b)
    assert list(first) == [0] and list(second) == [1]
    # A different seed is a different run, not a relabelled copy.
    assert first[0]["stages"]["fine"]["pm"] != second[1]["stages"]["fine"]["pm"]
    capsys.readouterr()

    def no_runs(*_args, **_kwargs):
        raise AssertionError("a loaded case was run again")

    monkeypatch.setattr(bench, "generate", no_runs)
    # A loaded case that no table asks for does not enter the seeds line.
    other = tmp_path / "other.json"
    other.write_text(json.dumps([{**first[0], "shape": "box", "seed": 7}]))
    assert bench.main([*TINY, "--seeds", "2", "--load", str(b), str(a), str(other),
                       "--json", str(both)]) == 0
    out = capsys.readouterr().out
    merged = _records(both, "ellipsoid")
    assert sorted(merged) == [0, 1]
    assert merged[0] == first[0] and merged[1] == second[1]
    assert "| seeds | 0-1 |" in out
    fine = [first[0]["stages"]["fine"]["pm"], second[1]["stages"]["fine"]["pm"]]
    mean = sum(fine) / 2
    assert f"{mean:.2f} ± " in out  # the table shows the mean over both files' seeds


def test_load_rejects_files_that_are_not_bench_runs(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"shape": "box"}')
    with pytest.raises(InputError, match="cannot load bench runs"):
        bench._read_records(bad)
    assert bench.main([*TINY, "--load", str(tmp_path / "missing.json")]) == 1
    assert bench.main([*TINY, "--seeds", "0"]) == 1
    assert bench.main([*TINY, "--first-seed", "-1"]) == 1
    odd = {"shape": "box", "condition": "clean", "ref_vertices": 642, "seed": 0,
           "stages": {"fine": {"pm": 1.0}}}
    with pytest.raises(InputError, match="bad stage metrics"):
        bench.Runner(ImgConfig(), 1, "cpu").load([odd])
