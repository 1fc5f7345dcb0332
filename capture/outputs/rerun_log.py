"""``--rerun``: a run logged to a Rerun recording (a ``.rrd`` file) or to a spawned viewer.

Entities, in the fused cloud's output frame (+z up the turntable axis):
``world/camera`` (pinhole, and the pose registration found) with ``world/camera/depth`` on the
``frame`` timeline, one step per frame read (on ``capture`` during ``--live``, as frames
arrive); ``world/views/NNN`` each view's registered points; ``world/cloud``;
``world/turntable/axis`` and ``/disc``; ``world/mesh/<step>`` each iMG step's mesh on the
``stage`` timeline; ``world/mesh/growing`` global mapping's mesh every few training steps on
the ``global_step`` timeline. ``rerun-sdk`` is an optional extra, imported only here.

A file is written beside its target and moved into place when the run completes, so that a
failed or interrupted run leaves nothing, as its outputs do.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import CaptureError
from capture.frames import DepthFrame

log = logging.getLogger(__name__)

GROW_EVERY = 20
"""Global mapping training steps between two logged meshes of ``world/mesh/growing``."""
INSTALL_HINT = "--rerun needs the rerun extra: pip install img-capture[rerun]"


def _rerun() -> Any:
    try:
        import rerun
    except ImportError:
        raise CaptureError(INSTALL_HINT) from None
    return rerun


def check_target(target: str | None) -> Path | None:
    """Refuse, before any work, a ``--rerun`` file that cannot be written; None or "" (a
    spawned viewer) passes. Returns the file's path."""
    if not target:
        return None
    path = Path(target)
    if path.suffix != ".rrd":
        raise CaptureError(f"--rerun file must end in .rrd, got {target}")
    if path.is_dir():
        raise CaptureError(f"--rerun file {path} is an existing folder")
    parent = path.parent
    if not parent.is_dir():
        raise CaptureError(f"--rerun file {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CaptureError(f"cannot write --rerun file {path}: permission denied")
    return path


class RerunLog:
    """One run's Rerun recording; every method logs, nothing here changes the run."""

    def __init__(self, target: str | None) -> None:
        """Open the recording: ``target`` a ``.rrd`` path, or None / "" to spawn a viewer."""
        self.rr = _rerun()
        self.path = check_target(target)
        self.rec = self.rr.RecordingStream("img-capture")
        self.partial: Path | None = None
        if self.path is None:
            try:
                self.rec.spawn()
            except Exception as exc:  # the SDK raises plain errors when no viewer starts
                raise CaptureError(f"--rerun could not spawn a viewer: {exc}") from None
        else:
            self.partial = self.path.with_name(f".{self.path.name}.partial-{os.getpid()}")
            self.rec.save(self.partial)
        self.rec.log("world", self.rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _at(self, timeline: str, sequence: int) -> None:
        """Log what follows at ``sequence`` on ``timeline`` only (Rerun's times are sticky:
        a replayed frame must not also sit at the last ``capture`` step)."""
        self.rec.reset_time()
        self.rec.set_time(timeline, sequence=sequence)

    def close(self, completed: bool) -> None:
        """Flush; move the file into place when ``completed``, else remove it."""
        self.rec.flush()
        self.rec.disconnect()
        if self.partial is None:
            return
        if completed:
            try:
                self.partial.replace(self.path)  # type: ignore[arg-type]
            except OSError as exc:
                raise CaptureError(f"cannot write --rerun file {self.path}: {exc}") from None
        else:
            self.partial.unlink(missing_ok=True)

    def frame(self, position: int, frame: DepthFrame, timeline: str = "frame") -> None:
        """Log one depth frame with its pinhole camera at ``position`` on ``timeline``."""
        rr, k = self.rr, frame.intrinsics
        self._at(timeline, sequence=position)
        self.rec.log("world/camera", rr.Pinhole(image_from_camera=k.matrix,
                                                width=k.width, height=k.height))
        depth = np.nan_to_num(np.asarray(frame.depth, dtype=np.float32), nan=0.0)
        self.rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0))

    def captured(self, position: int, frame: DepthFrame) -> None:
        """Log a view as ``--live`` takes it, on the ``capture`` timeline."""
        self.frame(position, frame, timeline="capture")

    def frames(self, frames: Iterable[DepthFrame]) -> Iterable[DepthFrame]:
        """``frames`` unchanged (sized when they are), each logged by :meth:`frame` as read."""
        return _SizedLogged(frames, self) if hasattr(frames, "__len__") else _Logged(frames, self)

    def fused(self, cloud: Any) -> None:
        """Log a :class:`~capture.fusion.FusedCloud`: poses, views' points, cloud, turntable."""
        rr = self.rr
        for g in cloud.glimpses:
            self._at("frame", sequence=g.position)
            pose = np.asarray(g.camera_to_output)
            self.rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3],
                                                        mat3x3=pose[:3, :3]))
            self.rec.log(f"world/views/{g.position:03d}", rr.Points3D(g.points, radii=0.0008),
                         static=True)
        pts = np.asarray(cloud.points)
        self.rec.log("world/cloud", rr.Points3D(pts, radii=0.001, colors=[40, 110, 220]),
                     static=True)
        top = float(pts[:, 2].max()) if len(pts) else 0.1
        radius = 1.2 * float(np.linalg.norm(pts[:, :2], axis=1).max()) if len(pts) else 0.1
        self.rec.log("world/turntable/axis", rr.LineStrips3D([[[0, 0, -0.1 * top],
                                                                [0, 0, 1.2 * top]]],
                                                              colors=[220, 60, 40]), static=True)
        a = np.linspace(0.0, 2.0 * np.pi, 73)
        circle = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], axis=1)
        self.rec.log("world/turntable/disc", rr.LineStrips3D([circle], colors=[120, 120, 120]),
                     static=True)

    def observer(self, faces: np.ndarray, every: int = GROW_EVERY) -> Any:
        """An :class:`img_core.api.MeshObserver` logging ``world/mesh/growing``."""
        from img_core.api import MeshObserver

        self.rec.log("world/mesh/growing",
                     self.rr.Mesh3D.from_fields(triangle_indices=np.asarray(faces, np.uint32)),
                     static=True)

        def look(stage: str, step: int, vertices: np.ndarray) -> None:
            self._at(f"{stage}_step", sequence=step)
            self.rec.log("world/mesh/growing",
                         self.rr.Mesh3D.from_fields(vertex_positions=vertices))

        return MeshObserver(look, every)

    def stages(self, generation: Any, cloud: np.ndarray) -> None:
        """Log each step's mesh of a :class:`img_core.api.Generation`, coloured by its
        distance to ``cloud`` (N, 3) as on the preview sheet."""
        from capture.outputs.preview import PreviewInputs, distances
        from capture.outputs.render import colour_map
        from img_core.geometry.mesh_ops import vertex_normals

        faces = np.asarray(generation.faces)
        for k, s in enumerate(generation.stages):
            to_cloud, _, vmax = distances(PreviewInputs(s.name, s.vertices, faces, cloud))
            self._at("stage", sequence=k)
            self.rec.log(f"world/mesh/{s.name}", self.rr.Mesh3D(
                vertex_positions=s.vertices, triangle_indices=faces.astype(np.uint32),
                vertex_normals=vertex_normals(s.vertices, faces),
                vertex_colors=(colour_map(to_cloud, vmax) * 255).astype(np.uint8)))


class _Logged:
    """Frames passed through, each logged on the way."""

    def __init__(self, frames: Iterable[DepthFrame], log_to: RerunLog) -> None:
        self.inner, self.log_to = frames, log_to

    def __iter__(self) -> Iterator[DepthFrame]:
        for position, frame in enumerate(self.inner):
            self.log_to.frame(position, frame)
            yield frame


class _SizedLogged(_Logged):
    """:class:`_Logged` over sized frames: fusion's progress bar keeps its total."""

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]


@contextlib.contextmanager
def rerun_log(target: str | None, enabled: bool) -> Iterator[RerunLog | None]:
    """A :class:`RerunLog` for the run (None when not ``enabled``), closed when the run ends:
    the file kept when it completes, removed when it fails."""
    if not enabled:
        yield None
        return
    recording = RerunLog(target)
    try:
        yield recording
    except BaseException:
        recording.close(completed=False)
        raise
    recording.close(completed=True)
