"""A synthetic turntable scan at phone depth size, and how well a fused cloud matches it.

Cached per test process so the Record3D, Stray and live tests render and fuse the baseline once.
"""

from __future__ import annotations

import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import open3d as o3d

from capture.frames import DepthFrame
from capture.fusion import FusedCloud, fuse
from capture.sources import open_source
from capture.synth import TurntableScene, render_turntable
from capture.synth.render import place_on_disc
from capture.synth.shapes import superquadric
from capture.synth.writers import write_recording

SCENE = TurntableScene(views=18, width=256, height=192, hfov_deg=55.0, camera_distance=0.45)


@lru_cache(maxsize=1)
def _scan() -> tuple[tuple[DepthFrame, ...], np.ndarray, np.ndarray]:
    v, f = superquadric(subdivisions=4)
    frames = tuple(render_turntable(v, f, SCENE))
    return frames, place_on_disc(np.asarray(v, dtype=np.float64), SCENE.object_size), f


def scan_frames() -> list[DepthFrame]:
    """18 views, 256x192, with true ``pose`` and ``turntable_deg``."""
    return list(_scan()[0])


def true_poses() -> list[np.ndarray]:
    return [f.pose for f in _scan()[0]]


def surface_error(cloud: FusedCloud) -> float:
    """Mean distance (m) from the fused points to the true surface, in the cloud's frame."""
    frames, verts, faces = _scan()
    # cloud.transform: first frame's camera -> output frame; pose: camera -> object frame.
    m = cloud.transform @ np.linalg.inv(frames[0].pose)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor((verts @ m[:3, :3].T + m[:3, 3]).astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, dtype=np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    d = scene.compute_distance(o3d.core.Tensor(cloud.points.astype(np.float32))).numpy()
    return float(np.mean(d))


@lru_cache(maxsize=1)
def bag_baseline() -> tuple[float, float]:
    """(surface error m, mean rotation error deg) of fusing the scan replayed from a .bag."""
    with tempfile.TemporaryDirectory() as tmp:
        path = write_recording(Path(tmp) / "scan.bag", scan_frames())
        with open_source(path) as src:
            cloud = fuse(src.frames(), true_poses=true_poses())
    return surface_error(cloud), float(cloud.figures["rotation_error_mean_deg"])
