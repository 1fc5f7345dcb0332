"""The command line's contract: help lists the modes; bad input gives one error line."""

from __future__ import annotations

import subprocess
import sys

import pytest

from capture.cli import build_parser, main


def test_help_lists_modes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--replay RECORDING", "--points CLOUD", "--live"):
        assert flag in out


def test_console_script_help_runs() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "capture.cli", "--help"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0
    assert "isomorphic mesh" in proc.stdout


def test_modes_are_exclusive() -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--points", "a.ply", "--live"])
    assert exc.value.code == 2
