"""The steps' own closest-point query (numpy and scipy) against Open3D's ray-casting scene."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from img_core.geometry.closest import Surface, closest_on_triangles, mean_distance_to_mesh
from img_core.geometry.metrics import point_to_mesh
from img_core.reference import geodesic_icosphere

ROOT = Path(__file__).resolve().parents[2]


def _bumpy_mesh(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    v, f = geodesic_icosphere(12)
    v = v * np.array([50.0, 40.0, 30.0]) + rng.normal(0.0, 1.0, v.shape)
    v[:40] *= 1.8  # some long triangles, so that the search has several levels
    return v + np.array([300.0, -200.0, 100.0]), f


def test_distances_and_closest_points_agree_with_open3d() -> None:
    rng = np.random.default_rng(0)
    v, f = _bumpy_mesh(rng)
    near = v[rng.integers(0, len(v), 2000)] + rng.normal(0.0, 2.0, (2000, 3))
    far = rng.uniform(-400.0, 800.0, (300, 3))
    q = np.concatenate([near, far])
    feet, tri = Surface(v, f).closest_with_faces(q)
    ours = np.linalg.norm(feet - q, axis=1)
    theirs = point_to_mesh(q, v, f)  # Open3D, float32
    np.testing.assert_allclose(ours, theirs, atol=1e-4 * np.ptp(v))
    # Each foot lies on the triangle reported, and that triangle is as close as any.
    corners = v[f[tri]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    off_plane = np.abs(np.einsum("ij,ij->i", feet - corners[:, 0], normal))
    assert (off_plane <= 1e-9 * np.linalg.norm(normal, axis=1) * np.ptp(v)).all()
    assert mean_distance_to_mesh(v, f, q) == pytest.approx(ours.mean())


def test_closest_point_of_each_voronoi_region_of_a_triangle() -> None:
    a, b, c = np.array([0.0, 0, 0]), np.array([2.0, 0, 0]), np.array([0.0, 2, 0])
    p = np.array([[-1.0, -1, 3], [3, -1, 0], [-1, 3, 0], [1, -1, 0], [-1, 1, 0], [2, 2, 0],
                  [0.5, 0.5, -4]])
    expect = np.array([a, b, c, [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]])
    n = len(p)
    got = closest_on_triangles(p, np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.tile(c, (n, 1)))
    np.testing.assert_allclose(got, expect, atol=1e-12)
    # A degenerate (zero-area) triangle gives the closest point of its segment.
    flat = closest_on_triangles(np.array([[1.0, 1, 0]]), a[None], b[None], (a + b)[None] / 2)
    np.testing.assert_allclose(flat, [[1.0, 0, 0]], atol=1e-12)


@pytest.mark.slow
def test_img_core_trains_without_open3d(tmp_path: Path) -> None:
    # A fresh interpreter in which ``import open3d`` fails: all three steps still run.
    script = """
import sys
sys.modules["open3d"] = None
import numpy as np
from img_core import ImgConfig, generate, icosphere_reference
from img_core.config import scaled_epochs
rng = np.random.default_rng(0)
d = rng.normal(size=(800, 3))
pts = 30.0 * d / np.linalg.norm(d, axis=1, keepdims=True) * np.array([1.0, 0.8, 0.6])
gen = generate(pts, icosphere_reference(642), config=scaled_epochs(ImgConfig(), 0.05),
               device="cpu")
assert "open3d" not in sys.modules or sys.modules["open3d"] is None
print([s.name for s in gen.stages], gen.vertices.shape)
"""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                         timeout=600, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "['global', 'coarse', 'fine'] (642, 3)" in out.stdout
