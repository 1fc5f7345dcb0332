"""Accuracy floors of the benchmark (img_core.bench.floor): known answers on built-in shapes."""

from __future__ import annotations

import numpy as np

from img_core.bench import data as bd
from img_core.bench import floor as bench_floor
from img_core.bench.run import main
from img_core.reference import geodesic_icosphere


def test_subdivision_splits_every_triangle_in_four_and_keeps_midpoints_on_the_facets():
    v, f = geodesic_icosphere(2)
    for times in (0, 1, 2):
        sv, sf = bench_floor.subdivide(v, f, times)
        assert sf.shape == (len(f) * 4**times, 3)
        # midpoint subdivision adds no new surface: every new vertex lies on the old triangles
        assert bench_floor.metrics.point_to_mesh(sv, v, f).max() < 1e-6  # Open3D's float32
    lv, _ = bench_floor.subdivide(v, f, 1, loop=True)
    assert bench_floor.metrics.point_to_mesh(lv, v, f).max() > 1e-3  # Loop's rule smooths


def test_floor_of_a_faceted_sphere_is_the_facets_sag_and_grows_with_fewer_points():
    v, f = geodesic_icosphere(12)  # 1,442 vertices on the unit sphere, edges about 0.1
    coarse_v, coarse_f = geodesic_icosphere(6)  # edges about 0.2
    rng = np.random.default_rng(0)
    sparse = v[rng.choice(len(v), 300, replace=False)]
    # The points' quadric surface is the round sphere; the truth is its flat facets, which lie
    # inside it by up to the chord sag (edge^2 / 8): about 1.3e-3 at edges 0.1, 5e-3 at 0.2.
    own = bench_floor.surface_floor(v, v, f).value
    faceted = bench_floor.surface_floor(v, coarse_v, coarse_f).value
    assert 1e-4 < own < 1.3e-3
    assert 3 * own < faceted < 5e-3
    assert bench_floor.surface_floor(sparse, v, f).value > own


def test_floors_of_a_procedural_shape_and_the_bench_table(capsys):
    shape = bd.load_shape("ellipsoid", None, n_points=400)
    fl = bench_floor.floors(shape.points, shape.truth_vertices, shape.truth_faces)
    assert fl.truth_vertices == len(shape.truth_vertices)
    assert fl.from_truth.value < fl.from_points.value
    assert fl.loop > 0
    assert main(["--experiments", "none", "--floors", "--shapes", "ellipsoid",
                 "--points", "400", "--data", "/nonexistent"]) == 0
    out = capsys.readouterr().out
    assert "Accuracy floors" in out
    row = next(line for line in out.splitlines() if line.startswith("Ellipsoid"))
    assert f"{fl.from_points.value:.3f}" in row
