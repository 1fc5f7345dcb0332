"""Reference mesh: vertex counts, anchors, local-mesh coverage and weights."""

from __future__ import annotations

import numpy as np
import pytest

from img_core.errors import InputError
from img_core.reference import (
    anchor_directions,
    coarse_local_meshes,
    frequency_for_vertices,
    geodesic_icosphere,
    icosphere_reference,
    mesh_reference,
)


@pytest.mark.parametrize("n", [1, 2, 5, 16])
def test_icosphere_counts_and_topology(n: int) -> None:
    v, f = geodesic_icosphere(n)
    assert v.shape == (10 * n * n + 2, 3)
    assert f.shape == (20 * n * n, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()  # closed manifold
    assert len(v) - len(uniq) + len(f) == 2  # genus 0
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (np.einsum("ij,ij->i", normal, tri.mean(axis=1)) > 0).all()  # outward


def test_paper_sizes() -> None:
    assert frequency_for_vertices(2562) == 16
    assert frequency_for_vertices(36002) == 60
    with pytest.raises(InputError, match="10\\*n\\^2\\+2"):
        frequency_for_vertices(2500)


def test_anchors_are_corners_and_face_centres() -> None:
    ref = icosphere_reference(642)
    a = ref.anchors
    assert a.shape == (32,) and len(set(a.tolist())) == 32
    np.testing.assert_array_equal(a[:12], np.arange(12))
    cos = np.sum(ref.vertices[a] * anchor_directions(), axis=1)
    # Each anchor is the vertex closest to its ray: no other vertex is closer.
    best = (ref.vertices @ anchor_directions().T).max(axis=0)
    np.testing.assert_allclose(cos, best)


def test_local_meshes_cover_every_vertex_with_weights() -> None:
    ref = icosphere_reference(2562)
    lm = ref.coarse
    assert len(lm) == 32
    covered = np.zeros(ref.n_vertices, dtype=bool)
    for i, (m, w) in enumerate(zip(lm.members, lm.weights)):
        covered[m] = True
        assert ((w > 0) & (w <= 1)).all()
        assert w[np.searchsorted(m, lm.centres[i])] == pytest.approx(1.0)
        faces = lm.faces_of(i, ref.faces)
        assert faces.max() < len(m)
    assert covered.all()


def test_too_small_tau_a_is_rejected() -> None:
    v, _ = geodesic_icosphere(8)
    with pytest.raises(InputError, match="outside every local mesh"):
        coarse_local_meshes(v, tau_a=0.2)


def test_user_reference_mesh() -> None:
    v, f = geodesic_icosphere(4)
    ref = mesh_reference(v * np.array([1.2, 1.0, 0.9]) + 5.0, f)
    assert np.linalg.norm(ref.vertices, axis=1).max() == pytest.approx(1.0)
    assert len(ref.coarse) == 32
    with pytest.raises(InputError, match="genus-0"):
        mesh_reference(v, f[:-2])
    with pytest.raises(InputError, match="outside every local mesh"):
        mesh_reference(v * np.array([4.0, 1.0, 1.0]), f)
