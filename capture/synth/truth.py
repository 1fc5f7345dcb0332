"""Ground truth kept beside a synthetic recording: ``scan.truth.ply`` and ``scan.poses.json``.

``scan.truth.ply``: the mesh in the object (= turntable) frame, metres, z up along the turntable
axis, origin at the centre of the disc's top face (see :mod:`capture.synth.render`).

``scan.poses.json``::

    {"unit": "m", "frame": "...", "views": N,
     "turntable": {"axis": [0, 0, 1], "centre": [0, 0, 0],          # object frame
                   "axis_in_camera": [...], "centre_in_camera": [...]},  # tripod camera frame
     "camera_to_stand": 4x4, "intrinsics": {...}, "scene": {...},
     "frames": [{"index": i, "timestamp": s, "turntable_deg": a, "camera_to_object": 4x4}, ...]}

``camera_to_object`` maps camera coordinates (OpenCV: x right, y down, z forward) into the
object frame; it is what :class:`~capture.frames.DepthFrame` ``pose`` holds for rendered frames.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from capture.errors import RecordingError
from capture.synth.render import (
    TurntableScene,
    camera_to_stand,
    scene_intrinsics,
    true_poses,
    turntable_angles,
)

FRAME_NOTE = (
    "object frame = turntable frame rotating with the disc: z up along the axis, origin at the "
    "centre of the disc top; camera frame: OpenCV (x right, y down, z forward)"
)


@dataclass(frozen=True)
class TurntableTruth:
    """The true geometry of a synthetic scan."""

    vertices: np.ndarray
    """(V, 3) float64 mesh vertices in the object frame (m)."""
    faces: np.ndarray
    """(F, 3) int64 triangles."""
    camera_to_object: np.ndarray
    """(N, 4, 4) float64 per-frame camera-to-object transforms."""
    turntable_deg: np.ndarray
    """(N,) float64 turntable angle per frame."""
    camera_to_stand: np.ndarray
    """(4, 4) float64 the fixed tripod camera in the (non-rotating) turntable frame."""


def truth_paths(recording: str | Path) -> tuple[Path, Path]:
    """``scan.bag`` -> (``scan.truth.ply``, ``scan.poses.json``) beside it."""
    rec = Path(recording)
    stem = rec.name[: -len(rec.suffix)] if rec.suffix else rec.name
    return rec.with_name(f"{stem}.truth.ply"), rec.with_name(f"{stem}.poses.json")


def poses_document(scene: TurntableScene, camera_to_object: np.ndarray | None = None
                   ) -> dict[str, object]:  # fmt: skip
    """The JSON-ready pose description of ``scene`` (see the module docstring).

    camera_to_object: (N, 4, 4) the frames' true poses when the object did not simply turn with
    the disc (it was moved on it between views); None: :func:`true_poses` of ``scene``.
    """
    poses = true_poses(scene) if camera_to_object is None else np.asarray(camera_to_object)
    cam = camera_to_stand(scene)
    stand_to_cam = np.linalg.inv(cam)
    k = scene_intrinsics(scene)
    return {
        "unit": "m",
        "frame": FRAME_NOTE,
        "views": scene.views,
        "turntable": {
            "axis": [0.0, 0.0, 1.0],
            "centre": [0.0, 0.0, 0.0],
            "axis_in_camera": (stand_to_cam[:3, :3] @ [0.0, 0.0, 1.0]).tolist(),
            "centre_in_camera": stand_to_cam[:3, 3].tolist(),
            "direction": "counter-clockwise seen from above (+z)",
        },
        "camera_to_stand": cam.tolist(),
        "intrinsics": asdict(k),
        "scene": asdict(scene),
        "frames": [
            {
                "index": i,
                "timestamp": i * scene.seconds_per_view,
                "turntable_deg": float(a),
                "camera_to_object": pose.tolist(),
            }
            for i, (a, pose) in enumerate(zip(turntable_angles(scene), poses))
        ],
    }


def write_truth(
    recording: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    scene: TurntableScene,
    camera_to_object: np.ndarray | None = None,
) -> tuple[Path, Path]:
    """Write the truth mesh (object frame, as placed by the renderer) and the poses JSON.

    vertices: (V, 3) already in the object frame (:func:`~capture.synth.render.place_on_disc`);
    camera_to_object: as for :func:`poses_document`.
    """
    import trimesh

    ply, poses = truth_paths(recording)
    trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False).export(ply)
    poses.write_text(json.dumps(poses_document(scene, camera_to_object), indent=1))
    return ply, poses


def load_truth(recording: str | Path) -> TurntableTruth | None:
    """The truth beside ``recording``, or None when there is none (a real recording)."""
    import trimesh

    ply, poses = truth_paths(recording)
    if not (ply.exists() and poses.exists()):
        return None
    try:
        doc = json.loads(poses.read_text())
        mesh = trimesh.load(ply, force="mesh", process=False)
        if not isinstance(mesh, trimesh.Trimesh):
            raise RecordingError(f"ground truth {ply} beside {recording} is not a mesh")
        frames = doc["frames"]
        return TurntableTruth(
            vertices=np.asarray(mesh.vertices, dtype=np.float64),
            faces=np.asarray(mesh.faces, dtype=np.int64),
            camera_to_object=np.asarray([f["camera_to_object"] for f in frames], dtype=np.float64),
            turntable_deg=np.asarray([f["turntable_deg"] for f in frames], dtype=np.float64),
            camera_to_stand=np.asarray(doc["camera_to_stand"], dtype=np.float64),
        )
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RecordingError(f"unreadable ground truth beside {recording}: {err}") from None
