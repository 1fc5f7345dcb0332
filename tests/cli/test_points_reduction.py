"""``--points`` reduces a large cloud to ``--points-target`` as fusion does, and says so."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from capture.app import reduce_points
from capture.cli import main
from img_core.io import write_points_ply


def _sphere(n: int) -> np.ndarray:
    d = np.random.default_rng(2).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * 0.05


def test_a_large_cloud_is_farthest_point_sampled_and_reported(tmp_path: Path, caplog) -> None:
    cloud = tmp_path / "big.ply"
    write_points_ply(cloud, _sphere(6000))
    out = tmp_path / "out"
    rc = main(["--points", str(cloud), "-o", str(out), "--stages", "global",
               "--epochs-scale", "0.02", "--ref-vertices", "642", "-q"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    assert report["input_points"] == 2500
    assert report["reduction"] == {"input_points": 6000, "points_target": 2500,
                                   "method": "farthest_point", "kept_points": 2500}
    assert any("reduced the cloud from 6000 to 2500" in r.message for r in caplog.records)


def test_points_target_0_keeps_every_point_and_sampling_spreads() -> None:
    pts = _sphere(3000)
    kept, facts = reduce_points(pts, 0)
    assert kept is pts and facts["method"] == "none"
    few, facts = reduce_points(pts, 300)
    assert len(few) == 300 and facts["kept_points"] == 300
    # Farthest-point: the kept points are spread out, unlike the first 300 drawn.
    from scipy.spatial import cKDTree

    gap = cKDTree(few).query(few, k=2)[0][:, 1].min()
    assert gap > cKDTree(pts[:300]).query(pts[:300], k=2)[0][:, 1].min()
