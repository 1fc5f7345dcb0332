"""The fusion benchmark's harness: every selected case gets a row, failures included."""

from __future__ import annotations

import numpy as np

from capture.bench_fusion import CASES, NOMINAL, main, strip
from capture.synth import SensorModel, TurntableScene, render_turntable
from capture.synth.shapes import blob


def test_each_case_prints_one_row_and_failures_do_not_stop_the_table(capsys):
    picked = ["wall 1.6 m, no angles", "8 views, no angles", "librealsense .db3"]
    code = main(["--width", "96", "--height", "72", "--views", "8", "--points", "300",
                 *(x for name in picked for x in ("--case", name))])  # fmt: skip
    out = capsys.readouterr().out
    assert code in (0, 1)  # 1: over budget on a busy machine
    rows = [line for line in out.splitlines() if line.startswith(tuple(picked))]
    assert len(rows) == 3, out
    for row in rows:
        # Figures, an error in the row (FusionError) or why the case cannot run here.
        assert ("FusionError" in row or "skipped:" in row
                or len(row.split()) > 12), row  # fmt: skip


def test_names_filter_and_list(capsys):
    assert main(["--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed == [c.name for c in CASES]
    assert len(set(listed)) == len(listed)
    assert main(["--case", "no such case"]) == 1


def test_given_angles_replace_the_true_ones():
    case = next(c for c in CASES if c.name == "6 irregular, nominal angles")
    scene = TurntableScene(width=32, height=24, angles=(0, 34, 90, 180, 270, 315),
                           sensor=SensorModel.ideal(), color=False)  # fmt: skip
    frames = list(render_turntable(*blob(subdivisions=2), scene))
    out = strip(frames, case, np.random.default_rng(0))
    assert [f.turntable_deg for f in out] == list(NOMINAL)
    assert all(f.pose is None and f.meta == {} for f in out)
