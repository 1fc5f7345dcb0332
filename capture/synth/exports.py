"""Write frames as iPhone app exports (Record3D ``.r3d``, Stray Scanner folders).

For tests and demos: a synthetic turntable scan written here replays through the same readers
as a real phone export (:mod:`capture.sources.record3d`, :mod:`capture.sources.stray`). Frames
need a ``pose`` (camera-to-world, OpenCV convention), as the apps always store one.

Invalid pixels get confidence 0 and, to prove the reader drops them, a bogus depth
(``junk_depth``) instead of NaN/0.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from capture.errors import CaptureError
from capture.frames import DepthFrame
from capture.sources.arkit import ARKIT_TO_OPENCV, pose_parts

STRAY_RGB_SIZE = (1920, 1440)


def _check_frame(frame: DepthFrame, n: int, first: DepthFrame) -> np.ndarray:
    if frame.pose is None:
        raise CaptureError(f"frame {n} has no pose: phone exports always carry one")
    if frame.depth.shape != first.depth.shape or frame.intrinsics != first.intrinsics:
        raise CaptureError(f"frame {n} differs in size or intrinsics from frame 0")
    return np.asarray(frame.pose, dtype=np.float64)


def _jpeg(rgb: np.ndarray, size: tuple[int, int]) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    # Image.BILINEAR: Pillow sets these aliases by setattr, invisible to mypy; we support
    # pillow 9.0, which has no Image.Resampling.
    bilinear = Image.BILINEAR  # type: ignore[attr-defined]
    Image.fromarray(rgb).resize(size, bilinear).save(buf, format="JPEG", quality=85)
    return buf.getvalue()


def write_r3d(
    frames: Iterable[DepthFrame],
    path: str | Path,
    rgb_scale: float = 4.0,
    fps: float = 30.0,
    junk_depth: float = 3.0,
) -> Path:
    """Write a Record3D ``.r3d`` zip; returns ``path``.

    ``rgb_scale``: RGB size = depth size x this (K is stored at RGB size, as Record3D does).
    Poses are stored in ARKit convention, depth/confidence LZFSE-compressed.
    """
    import lzfse

    path = Path(path)
    items = list(frames)
    if not items:
        raise CaptureError("no frames to write")
    first = items[0]
    dh, dw = first.depth.shape
    w, h = round(dw * rgb_scale), round(dh * rgb_scale)
    k = first.intrinsics.scaled(w, h)
    poses = []
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for n, frame in enumerate(items):
            pose = _check_frame(frame, n, first) @ ARKIT_TO_OPENCV
            q, t = pose_parts(pose)
            poses.append([*q[0].tolist(), *t[0].tolist()])
            valid = frame.valid_mask
            depth = np.where(valid, frame.depth, np.float32(junk_depth)).astype(np.float32)
            conf = np.where(valid, 2, 0).astype(np.uint8)
            zf.writestr(f"rgbd/{n}.depth", lzfse.compress(depth.tobytes()))
            zf.writestr(f"rgbd/{n}.conf", lzfse.compress(conf.tobytes()))
            if frame.color is not None:
                zf.writestr(f"rgbd/{n}.jpg", _jpeg(frame.color, (w, h)))
        meta = {
            "w": w,
            "h": h,
            "dw": dw,
            "dh": dh,
            "fps": fps,
            "K": [k.fx, 0.0, 0.0, 0.0, k.fy, 0.0, k.cx, k.cy, 1.0],  # column-major
            "poses": poses,
            "frameTimestamps": [float(f.timestamp) for f in items],
            "cameraType": 0,
        }
        zf.writestr("metadata", json.dumps(meta))
    return path


def write_stray(
    frames: Iterable[DepthFrame],
    folder: str | Path,
    rgb_size: tuple[int, int] = STRAY_RGB_SIZE,
    junk_depth: float = 3.0,
) -> Path:
    """Write a Stray Scanner export folder (depth/confidence PNGs, camera matrix, odometry).

    ``rgb_size``: the video size ``camera_matrix.csv`` refers to. No ``rgb.mp4`` is written
    (the reader ignores it). Returns ``folder``.
    """
    from PIL import Image

    root = Path(folder)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    (root / "confidence").mkdir(exist_ok=True)
    lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    first: DepthFrame | None = None
    for n, frame in enumerate(frames):
        first = first or frame
        pose = _check_frame(frame, n, first)  # Stray stores OpenCV-convention poses
        q, t = pose_parts(pose)
        valid = frame.valid_mask
        mm = np.clip(np.rint(np.nan_to_num(frame.depth, nan=0.0) * 1000.0), 0, 65535)
        mm = np.where(valid, mm, round(junk_depth * 1000)).astype(np.uint16)
        Image.fromarray(mm).save(root / "depth" / f"{n:06d}.png")
        Image.fromarray(np.where(valid, 2, 0).astype(np.uint8)).save(
            root / "confidence" / f"{n:06d}.png"
        )
        nums = [*t[0].tolist(), *q[0].tolist()]
        lines.append(f"{frame.timestamp!r}, {n:06d}, " + ", ".join(repr(v) for v in nums))
    if first is None:
        raise CaptureError("no frames to write")
    k = first.intrinsics.scaled(*rgb_size).matrix
    (root / "camera_matrix.csv").write_text(
        "\n".join(",".join(repr(float(v)) for v in row) for row in k) + "\n"
    )
    (root / "odometry.csv").write_text("\n".join(lines) + "\n")
    return root
