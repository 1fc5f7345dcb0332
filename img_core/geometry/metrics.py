"""Evaluation metrics of an isomorphic mesh: PM distance (paper eq. PM), Chamfer distance and
the isomorphism check. Not used in training: the PM distance is measured with Open3D (imported
here only, when a distance is asked for), an implementation independent of the steps' own
closest-point query (:mod:`img_core.geometry.closest`). Self-intersections:
:mod:`img_core.geometry.intersections`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from img_core.geometry.mesh_ops import as_faces, as_points


@dataclass(frozen=True)
class PMDistance:
    """Point-mesh distance between a mesh R and its ground truth G (paper eq. PM)."""

    mesh_to_truth: float
    """Mean distance of R's vertices to G's surface."""
    truth_to_mesh: float
    """Mean distance of G's vertices to R's surface."""
    value: float
    """Half the sum of the two means: the PM distance."""


def point_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact distance of each point to the nearest triangle of a mesh.

    Args:
        points: (N, 3) query points. vertices: (V, 3), faces: (F, 3) int the mesh.

    Returns:
        (N,) float64 distances. Open3D computes in float32, so both are first centred on the
        mesh's bounding-box centre (keeps float32 precision for meshes far from the origin).
    """
    points = as_points("points", points)
    vertices = as_points("vertices", vertices)
    faces = as_faces("faces", faces, vertices.shape[0])
    return _Open3DSurface(vertices, faces).distance(points)


def pm_distance(
    vertices: np.ndarray, faces: np.ndarray, truth_vertices: np.ndarray, truth_faces: np.ndarray
) -> PMDistance:
    """PM distance between a mesh (vertices (V, 3), faces (F, 3)) and the ground-truth mesh."""
    to_truth = float(point_to_mesh(vertices, truth_vertices, truth_faces).mean())
    to_mesh = float(point_to_mesh(truth_vertices, vertices, faces).mean())
    return PMDistance(mesh_to_truth=to_truth, truth_to_mesh=to_mesh,
                      value=0.5 * (to_truth + to_mesh))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: the mean of the two nearest-neighbour mean distances.

    Args:
        a: (N, 3), b: (M, 3) point sets.
    """
    a = as_points("a", a)
    b = as_points("b", b)
    a_to_b, _ = cKDTree(b).query(a)
    b_to_a, _ = cKDTree(a).query(b)
    return 0.5 * (float(a_to_b.mean()) + float(b_to_a.mean()))


def _canonical_faces(faces: np.ndarray) -> np.ndarray:
    """Faces rotated (orientation kept) to start at their smallest index, then sorted."""
    start = faces.argmin(1)
    rolled = np.stack([faces[np.arange(len(faces)), (start + k) % 3] for k in range(3)], 1)
    return rolled[np.lexsort(rolled.T[::-1])]


def is_isomorphic(
    faces: np.ndarray, reference_faces: np.ndarray, n_vertices: int, n_reference_vertices: int
) -> bool:
    """True when a mesh has the reference mesh's vertex count and exactly its triangles.

    Vertex i of one mesh corresponds to vertex i of the other (iMG keeps the indices), so
    this compares the face sets, each face up to a rotation that keeps its orientation.
    """
    if n_vertices != n_reference_vertices:
        return False
    faces = as_faces("faces", faces, n_vertices)
    reference_faces = as_faces("reference_faces", reference_faces, n_reference_vertices)
    if faces.shape != reference_faces.shape:
        return False
    return bool(np.array_equal(_canonical_faces(faces), _canonical_faces(reference_faces)))


class _Open3DSurface:
    """Distances to a fixed triangle surface by Open3D's ray-casting scene (float32): the
    evaluation's reference implementation, independent of the steps' own query.

    Coordinates are centred on the surface's bounding-box centre first, which keeps float32
    precise for surfaces far from the origin.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        import open3d as o3d

        self._o3d = o3d
        v = np.asarray(vertices, np.float64)
        self._centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor((v - self._centre).astype(np.float32)),  # type: ignore[call-overload]
            o3d.core.Tensor(np.asarray(faces).astype(np.uint32)),  # type: ignore[call-overload]
        )

    def _query(self, points: np.ndarray):
        return self._o3d.core.Tensor(  # type: ignore[call-overload]
            (np.asarray(points) - self._centre).astype(np.float32))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64: the distance of each of ``points: (N, 3)`` to the surface."""
        return self._scene.compute_distance(self._query(points)).numpy().astype(np.float64)
