"""Evaluation metrics on closed-form cases (spheres, shifted grids, hand-made triangles)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from img_core.errors import InputError
from img_core.geometry.intersections import self_intersections
from img_core.geometry.metrics import (
    PMDistance,
    chamfer,
    is_isomorphic,
    pm_distance,
    point_to_mesh,
)


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=4)


def test_point_to_mesh_closed_form() -> None:
    tri_v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    tri_f = np.array([[0, 1, 2]])
    points = np.array([[0.2, 0.2, 0.5], [2.0, 0.0, 0.0], [-1.0, -1.0, 0.0]])
    d = point_to_mesh(points, tri_v, tri_f)
    np.testing.assert_allclose(d, [0.5, 1.0, np.sqrt(2.0)], atol=1e-6)


def test_point_to_mesh_far_from_origin_keeps_precision(sphere: trimesh.Trimesh) -> None:
    offset = np.array([1.0e4, -2.0e4, 5.0e3])
    points = np.array([[0.0, 0.0, 1.05], [0.0, 1.2, 0.0]])
    near = point_to_mesh(points, sphere.vertices, sphere.faces)
    far = point_to_mesh(points + offset, sphere.vertices + offset, sphere.faces)
    np.testing.assert_allclose(far, near, atol=1e-5)


def test_pm_distance_concentric_spheres(sphere: trimesh.Trimesh) -> None:
    result = pm_distance(sphere.vertices * 1.1, sphere.faces, sphere.vertices, sphere.faces)
    assert isinstance(result, PMDistance)
    # Facets lie inside the sphere: vertices of the big sphere are a bit more than 0.1 from the
    # small mesh, and the small sphere's vertices a bit less than 0.1 from the big mesh.
    assert result.mesh_to_truth > 0.1 > result.truth_to_mesh
    assert result.value == pytest.approx(0.1, abs=3e-3)
    assert result.value == pytest.approx(0.5 * (result.mesh_to_truth + result.truth_to_mesh))


def test_pm_distance_identical_meshes_is_zero(sphere: trimesh.Trimesh) -> None:
    result = pm_distance(sphere.vertices, sphere.faces, sphere.vertices, sphere.faces)
    assert result.value == pytest.approx(0.0, abs=1e-6)


def test_chamfer_known_offset() -> None:
    grid = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert chamfer(grid, grid) == 0.0
    assert chamfer(grid, grid + np.array([0.0, 0.0, 0.1])) == pytest.approx(0.1)
    # One extra far point: only the b -> a mean sees it.
    extra = np.vstack([grid, [[10.0, 0.0, 0.0]]])
    assert chamfer(grid, extra) == pytest.approx(0.5 * 6.0 / len(extra))


def test_is_isomorphic(sphere: trimesh.Trimesh) -> None:
    faces = sphere.faces
    n = len(sphere.vertices)
    rng = np.random.default_rng(1)
    shuffled = np.roll(faces[rng.permutation(len(faces))], 1, axis=1)  # same triangles
    assert is_isomorphic(shuffled, faces, n, n)
    assert not is_isomorphic(faces, faces, n, n + 1)
    flipped = faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert not is_isomorphic(flipped, faces, n, n)
    assert not is_isomorphic(faces[:-1], faces, n, n)


def test_sphere_has_no_self_intersections() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=4)
    assert self_intersections(mesh.vertices, mesh.faces) == 0


def test_two_crossing_triangles_count_one() -> None:
    vertices = np.array([
        [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
        [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5],
    ])
    assert self_intersections(vertices, np.array([[0, 1, 2], [3, 4, 5]])) == 1
    # Moved away along z: the same two triangles no longer meet.
    apart = vertices.copy()
    apart[3:, 2] += 2.0
    assert self_intersections(apart, np.array([[0, 1, 2], [3, 4, 5]])) == 0


def test_adjacent_triangles_sharing_an_edge_count_zero() -> None:
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.3]])
    assert self_intersections(vertices, np.array([[0, 1, 2], [1, 3, 2]])) == 0


def test_pushed_through_vertex_counts() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=3)
    vertices = mesh.vertices.copy()
    vertices[0] *= -1.3  # through the centre and out of the far side
    assert self_intersections(vertices, mesh.faces) > 0


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: point_to_mesh(np.zeros((2, 2)), np.eye(3), [[0, 1, 2]]), "points must have"),
        (lambda: point_to_mesh(np.zeros((2, 3)), np.eye(3), [[0, 1, 3]]), "faces indexes"),
        (lambda: chamfer(np.zeros((0, 3)), np.zeros((1, 3))), "a is empty"),
        (lambda: chamfer(np.zeros((1, 3)), np.full((1, 3), np.nan)), "b contains NaN"),
        (lambda: self_intersections(np.eye(3), np.array([[0.0, 1.0, 2.0]])), "integer vertex"),
    ],
)
def test_invalid_inputs_raise(call, message: str) -> None:
    with pytest.raises(InputError, match=message):
        call()


def test_box_overlaps_match_brute_force_with_a_few_huge_boxes():
    from img_core.geometry.intersections import overlapping_boxes

    rng = np.random.default_rng(5)
    lo = rng.uniform(0, 10, (600, 3))
    size = rng.uniform(0.05, 0.4, (600, 1)) * np.ones(3)
    size[:4] = 6.0  # stretched triangles: their boxes span much of the scene
    hi = lo + size
    found = {tuple(p) for p in overlapping_boxes(lo, hi).tolist()}
    hit = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    i, j = np.nonzero(np.triu(hit, 1))
    assert found == set(zip(i.tolist(), j.tolist()))
    queried = {tuple(p) for p in overlapping_boxes(lo, hi, np.array([3, 17, 17, 250])).tolist()}
    assert queried == {p for p in found if {3, 17, 250} & set(p)}


def test_box_overlaps_of_a_mesh_with_triangles_of_many_sizes_match_brute_force():
    """Sizes spread over several 2x levels, degenerate boxes (points) and shared corners."""
    from img_core.geometry.intersections import overlapping_boxes

    rng = np.random.default_rng(8)
    lo = rng.uniform(0, 4, (700, 3))
    size = np.exp(rng.uniform(np.log(0.01), np.log(3.0), (700, 1))) * rng.uniform(0.2, 1, (700, 3))
    size[:20] = 0.0
    hi = lo + size
    lo[20:30], hi[20:30] = hi[40:50], hi[40:50] + 0.1  # touching corners count as overlapping
    found = {tuple(p) for p in overlapping_boxes(lo, hi).tolist()}
    hit = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    i, j = np.nonzero(np.triu(hit, 1))
    assert found == set(zip(i.tolist(), j.tolist()))
    assert len(overlapping_boxes(np.zeros((0, 3)), np.zeros((0, 3)))) == 0
