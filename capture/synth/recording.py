"""Make a synthetic recording on disk: render, write the bag, keep the truth beside it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from capture.errors import CaptureError
from capture.synth import shapes
from capture.synth.render import TurntableScene, place_on_disc, render_turntable
from capture.synth.truth import write_truth
from capture.synth.writers import WriteOptions, write_recording

Progress = Callable[[str, int, int], None]

BUILTIN_SHAPES: dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]] = {
    "blob": shapes.blob,
    "rounded-box": lambda: shapes.superquadric(exponent=6.0, axes=(1.0, 0.8, 0.7)),
    "superquadric": shapes.superquadric,
}
"""Procedural objects by name, so that no mesh file is needed."""


@dataclass(frozen=True)
class SynthRecording:
    """The files of a synthetic recording."""

    recording: Path
    truth_mesh: Path
    poses: Path


def load_mesh(spec: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A builtin shape name (see :data:`BUILTIN_SHAPES`) or a mesh file trimesh reads.

    Returns vertices (V, 3) float64 and faces (F, 3) int64.
    """
    if str(spec) in BUILTIN_SHAPES:
        return BUILTIN_SHAPES[str(spec)]()
    path = Path(spec)
    if not path.is_file():
        names = ", ".join(BUILTIN_SHAPES)
        raise CaptureError(f"mesh not found: {spec} (a mesh file or one of: {names})")
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many types for unreadable files
        raise CaptureError(f"cannot read mesh {path}: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise CaptureError(f"mesh {path} has no triangles")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def synthesize(
    vertices: np.ndarray,
    faces: np.ndarray,
    out: str | Path,
    scene: TurntableScene | None = None,
    options: WriteOptions | None = None,
    progress: Progress | None = None,
    angles: bool = True,
) -> SynthRecording:
    """Render a turntable scan of the mesh and write it to ``out`` with its truth files.

    ``out``: ``.bag`` (ROS1), ``.db3`` / ``.mcap`` (ROS2) or a folder name (ROS2 bag folder).
    ``angles``: record the turntable angles (False: a camera-only recording; the truth files
    keep them). Frames stream from the renderer to the writer; nothing holds the whole recording.
    """
    scene = scene or TurntableScene()
    frames = render_turntable(vertices, faces, scene, progress=progress)
    if not angles:
        frames = (replace(f, turntable_deg=None) for f in frames)
    path = write_recording(out, frames, options, total=scene.views)
    ply, poses = write_truth(path, place_on_disc(vertices, scene.object_size), faces, scene)
    return SynthRecording(path, ply, poses)
