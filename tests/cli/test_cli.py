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


def test_help_imports_neither_torch_nor_open3d() -> None:
    code = (
        "import sys\n"
        "from capture.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('torch', 'open3d') if m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    assert proc.stdout.strip().splitlines()[-1] == "[]"


def test_modes_are_exclusive() -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--points", "a.ply", "--live"])
    assert exc.value.code == 2
