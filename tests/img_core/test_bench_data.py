"""Protocol helpers of the benchmark: paper sizes, noise, point reduction, tables (no iMG runs)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from img_core.bench import data as bd
from img_core.config import ImgConfig, scaled_epochs
from img_core.errors import InputError
from img_core.geometry.metrics import point_to_mesh

DATA = bd.default_data_dir()
needs_data = pytest.mark.skipif(not bd.has_paper_data(DATA), reason=f"no benchmark data in {DATA}")


def test_scale_to_extent_matches_the_target_and_keeps_proportions():
    rng = np.random.default_rng(0)
    v = rng.uniform(-1, 1, size=(500, 3)) * [0.2, 0.34, 0.25] + [5.0, -2.0, 1.0]
    out = bd.scale_to_extent(v, 98.9)
    ext_in, ext_out = np.ptp(v, axis=0), np.ptp(out, axis=0)
    assert ext_out.max() == pytest.approx(98.9)
    np.testing.assert_allclose(ext_out / ext_out.max(), ext_in / ext_in.max(), rtol=1e-12)
    np.testing.assert_allclose((out.min(0) + out.max(0)) / 2, 0.0, atol=1e-9)
    assert np.ptp(bd.scale_to_extent(v, 10.0, axis=0), axis=0)[0] == pytest.approx(10.0)
    with pytest.raises(InputError, match="zero extent"):
        bd.scale_to_extent(np.ones((4, 3)), 1.0)


def test_noise_moves_exactly_delta_percent_of_points_within_sigma():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2500, 3))
    out = bd.add_uniform_noise(pts, 40.0, 3.0, np.random.default_rng(7))
    moved = np.any(out != pts, axis=1)
    assert moved.sum() == 1000
    d = out[moved] - pts[moved]
    assert np.abs(d).max() <= 3.0
    assert np.abs(d).max() > 2.9  # uniform over the whole range, not a narrower one
    assert abs(d.mean()) < 0.2
    np.testing.assert_array_equal(
        out, bd.add_uniform_noise(pts, 40.0, 3.0, np.random.default_rng(7))
    )
    assert not np.array_equal(out, bd.add_uniform_noise(pts, 40.0, 3.0, np.random.default_rng(8)))
    with pytest.raises(InputError, match="delta"):
        bd.add_uniform_noise(pts, 120.0, 1.0, rng)


def test_data_rng_depends_on_seed_and_case_only():
    a = bd.data_rng(0, "box", 40.0, 3.0).random(3)
    np.testing.assert_array_equal(a, bd.data_rng(0, "box", 40.0, 3.0).random(3))
    assert not np.array_equal(a, bd.data_rng(0, "box", 20.0, 3.0).random(3))
    assert not np.array_equal(a, bd.data_rng(1, "box", 40.0, 3.0).random(3))


def test_farthest_point_subset_has_the_count_and_spreads_better_than_random():
    rng = np.random.default_rng(2)
    pts = rng.uniform(size=(3000, 3))
    idx = bd.farthest_point_subset(pts, 300, np.random.default_rng(0))
    assert idx.shape == (300,) and np.unique(idx).size == 300
    rand = rng.choice(3000, 300, replace=False)

    def min_gap(sel: np.ndarray) -> float:
        d = np.linalg.norm(pts[sel][:, None] - pts[sel][None], axis=2)
        return float(d[np.triu_indices(len(sel), 1)].min())

    assert min_gap(idx) > 3 * min_gap(rand)
    assert bd.farthest_point_subset(pts[:50], 100, rng).shape == (50,)


def test_weld_merges_repeated_stl_corners():
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    v, f = bd.weld(tri, np.arange(6).reshape(2, 3))
    assert v.shape == (4, 3)
    np.testing.assert_array_equal(v[f].reshape(-1, 3), tri)


def test_procedural_shapes_and_unknown_names():
    s = bd.load_shape("roundbox", None, n_points=500)
    assert s.points.shape == (500, 3)
    assert np.ptp(s.truth_vertices, axis=0) == pytest.approx([100.0, 80.0, 60.0], abs=0.5)
    dist = point_to_mesh(s.points, s.truth_vertices, s.truth_faces)
    assert dist.max() < 1e-4  # input points are truth vertices
    with pytest.raises(InputError, match="unknown benchmark shape"):
        bd.load_shape("teapot", None)
    with pytest.raises(InputError, match="needs the benchmark data"):
        bd.load_shape("rabbit", Path("/nonexistent"))


@needs_data
def test_paper_shapes_have_the_paper_sizes_and_point_counts():
    rabbit = bd.load_shape("rabbit", DATA, 2500)
    assert np.ptp(rabbit.truth_vertices, axis=0).max() == pytest.approx(98.0)
    assert rabbit.points.shape == (2500, 3)
    maxp = bd.load_shape("maxplanck", DATA, 2500)
    ext = np.ptp(maxp.truth_vertices, axis=0)
    assert ext[1] == pytest.approx(98.9) and ext.argmax() == 1  # y is the bust's height
    box = bd.load_shape("box", DATA)
    assert box.points.shape == (2402, 3)
    assert box.truth_vertices.shape[0] == 6146  # welded box100_fine.stl
    assert np.ptp(box.truth_vertices, axis=0) == pytest.approx([100.0] * 3)
    assert point_to_mesh(box.points, box.truth_vertices, box.truth_faces).mean() < 0.5
    # The authors' cloud lies on a cube 0.235 mm off the truth's: its own cube is the aligned truth.
    aligned = box.aligned_truth_vertices
    offset = (aligned.min(0) + aligned.max(0)) / 2
    assert np.linalg.norm(offset) == pytest.approx(0.235, abs=0.002)
    assert point_to_mesh(box.points, aligned, box.truth_faces).mean() < 0.01
    assert rabbit.aligned_truth_vertices is None and maxp.aligned_truth_vertices is None
    scan = bd.load_scan_box(DATA)
    assert scan is not None and scan.points.shape == (2621, 3)


def test_fit_axis_box_recovers_a_moved_box_from_points_on_its_faces():
    rng = np.random.default_rng(3)
    sides, centre = np.array([40.0, 30.0, 20.0]), np.array([1.5, -0.7, 0.25])
    u = rng.uniform(-0.5, 0.5, size=(3000, 3))
    axis = rng.integers(3, size=3000)
    u[np.arange(3000), axis] = rng.choice([-0.5, 0.5], size=3000)  # each point on a face
    got_centre, got_sides = bd.fit_axis_box(u * sides + centre)
    np.testing.assert_allclose(got_centre, centre, atol=1e-9)
    np.testing.assert_allclose(got_sides, sides, atol=1e-9)
    with pytest.raises(InputError, match="fitting a box"):
        bd.fit_axis_box(np.zeros((3, 3)))


def test_scale_epochs_touches_only_epoch_fields():
    cfg = ImgConfig()
    small = scaled_epochs(cfg, 0.1)
    assert small.global_map.epochs == round(cfg.global_map.epochs * 0.1)
    assert small.fine.epochs_second == 0 == cfg.fine.epochs_second  # a pass that is off stays off
    assert small.coarse.refine_epochs == 0 == cfg.coarse.refine_epochs
    two = replace(cfg, coarse=replace(cfg.coarse, refine_epochs=60))
    assert scaled_epochs(two, 0.1).coarse.refine_epochs == 6
    assert small.coarse.lr == cfg.coarse.lr and small.sinkhorn == cfg.sinkhorn
    assert scaled_epochs(cfg, 0.0001).coarse.epochs == 1
    assert scaled_epochs(cfg, 1.0) is cfg


def test_tables_and_statistics_format():
    assert bd.mean_std([0.1, 0.3]) == "0.20 ± 0.10"
    assert bd.mean_std([0.5]) == "0.50"
    assert bd.mean_std([float("nan")]) == "n/a"
    assert bd.paper_cell((0.07, 0.0)) == "0.07 ± 0.00" and bd.paper_cell(None) == "—"
    md = bd.format_table(("a", "bb"), [("1", "2")], markdown=True).splitlines()
    assert md == ["| a | bb |", "| --- | --- |", "| 1 | 2 |"]
    plain = bd.format_table(("a", "bb"), [("100", "2")]).splitlines()
    assert plain[0] == "a    bb" and plain[2] == "100  2"
    sec = bd.Section("T", ("x",), (("1",),), ("note",))
    text = bd.render([sec], {"cpu": "test"}, markdown=True)
    assert "## T" in text and "| x |" in text and "- note" in text
