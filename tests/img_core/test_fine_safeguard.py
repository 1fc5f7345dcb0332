"""The strain limit that keeps fine mapping from folding the mesh."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.geometry.intersections import self_intersections
from img_core.geometry.mesh_ops import mesh_edges
from img_core.reference import geodesic_icosphere
from img_core.steps.fine.safeguard import intersecting_pairs, limit_strain, untangle


def test_coherent_displacements_pass_unchanged():
    v, f = geodesic_icosphere(6)
    shifted = v + np.array([0.3, -0.1, 0.2])
    assert np.allclose(limit_strain(v, shifted, f, 0.5), shifted)
    grown = v * 1.2  # every edge 20 % longer: within a 0.5 strain limit
    assert np.allclose(limit_strain(v, grown, f, 0.5), grown)
    assert np.array_equal(limit_strain(v, v * 3, f, np.inf), v * 3)


def test_noisy_displacements_are_limited_and_unfolded():
    rng = np.random.default_rng(0)
    v, f = geodesic_icosphere(8)
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    noisy = v + rng.normal(0, 1.5 * edge, v.shape)
    assert self_intersections(noisy, f) > 50
    out = limit_strain(v, noisy, f, 0.5, iterations=200)
    e = mesh_edges(f)
    change = np.linalg.norm((out - v)[e[:, 0]] - (out - v)[e[:, 1]], axis=1)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    assert np.quantile(change / length, 0.99) <= 0.5 * 1.05
    assert self_intersections(out, f) == 0


def test_untangle_removes_every_new_intersection_and_keeps_the_rest():
    rng = np.random.default_rng(1)
    v, f = geodesic_icosphere(8)
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    moved = v * 1.05  # a coherent, valid correction ...
    cap = v[:, 2] > 0.8  # ... crumpled on one cap
    moved[cap] += rng.normal(0, 1.0 * edge, (int(cap.sum()), 3))
    assert self_intersections(moved, f) > 10
    out, touched = untangle(v, moved, f)
    assert self_intersections(out, f) == 0
    assert len(intersecting_pairs(out, f)) == 0
    far = v[:, 2] < 0.2
    assert np.allclose(out[far], moved[far])  # untouched away from the crumple
    assert 0 < touched < len(v)


def test_bad_strain_inputs_raise():
    v, f = geodesic_icosphere(2)
    with pytest.raises(InputError, match="max_strain must be positive"):
        limit_strain(v, v, f, 0.0)
    with pytest.raises(InputError, match="two \\(V, 3\\) arrays"):
        limit_strain(v, v[:-1], f, 0.5)


def test_candidate_pairs_of_changed_faces_match_brute_force_with_stretched_triangles():
    """The local broad phase of untangling finds every box-overlapping, non-adjacent pair of the
    queried faces, also those with a few huge triangles (one stretched vertex)."""
    from img_core.steps.fine.safeguard import _pairs_of

    rng = np.random.default_rng(3)
    v, f = geodesic_icosphere(10)
    v = v + rng.normal(0, 0.01, v.shape)
    v[[5, 77]] *= 4.0  # two spikes: their triangles' boxes span much of the mesh
    tri = v[f]
    queried = np.sort(rng.choice(len(f), 60, replace=False))
    got = _pairs_of(queried, tri, f)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    want = set()
    for i in queried:
        overlap = np.all((lo[i] <= hi) & (lo <= hi[i]), axis=1)
        shares = (f[i][None, :, None] == f[:, None, :]).any(axis=(1, 2))
        for j in np.flatnonzero(overlap & ~shares):
            want.add((min(i, j), max(i, j)))
    assert set(map(tuple, got.tolist())) == want
