"""Camera poses of iPhone (ARKit) exports, in our convention.

ARKit's camera frame looks down -z with +y up and +x right (OpenGL style). Our
:class:`~capture.frames.DepthFrame` camera frame is OpenCV style: +z forward, +y down, +x right.
The two differ by a half turn about x: ``T_world_cv = T_world_arkit @ diag(1, -1, -1, 1)``.

* Record3D stores ARKit poses as they are: convert with :data:`ARKIT_TO_OPENCV`.
* Stray Scanner already multiplies ARKit's rotation by that half turn before writing
  ``odometry.csv`` (its quaternion is ``q_WA * (1, 0, 0, 0)``): its poses are OpenCV style.
"""

from __future__ import annotations

import numpy as np

from capture.errors import RecordingError

ARKIT_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiply an ARKit camera-to-world pose by this for an OpenCV-style one (self-inverse)."""


def pose_matrix(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 poses from quaternions and translations.

    q: (N, 4) float as (qx, qy, qz, qw), normalised here; t: (N, 3) metres.
    Returns (N, 4, 4) float64.
    """
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    if len(q) != len(t):
        raise RecordingError(f"{len(q)} pose rotations but {len(t)} translations")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise RecordingError("camera poses hold non-finite numbers")
    if np.any(np.linalg.norm(q, axis=1) < 1e-9):
        raise RecordingError("a camera pose quaternion is all zeros")
    out = np.zeros((len(q), 4, 4))
    out[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
    return out


def pose_parts(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(qx, qy, qz, qw) (N, 4) and translations (N, 3) of (N, 4, 4) rigid poses."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return Rotation.from_matrix(poses[:, :3, :3]).as_quat(), poses[:, :3, 3].copy()
