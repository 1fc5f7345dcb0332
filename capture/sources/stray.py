"""Stray Scanner exports (iPhone LiDAR): a folder replayed by path.

Layout read (``rgb.mp4`` and ``imu.csv`` are ignored):

* ``depth/NNNNNN.png``: 16-bit depth in millimetres (256 x 192 on current iPhones);
* ``confidence/NNNNNN.png``: 8-bit confidence 0-2 (optional);
* ``camera_matrix.csv``: the 3x3 camera matrix of the RGB video (1920 x 1440), scaled here
  to the depth size;
* ``odometry.csv``: ``timestamp, frame, x, y, z, qx, qy, qz, qw`` per frame (older exports:
  only the last seven columns, one row per depth frame). Stray writes these poses already in
  the OpenCV camera convention (see :mod:`capture.sources.arkit`), so they are used as they are.

Pixels whose confidence is below ``SourceOptions.min_confidence`` are dropped. The RGB size is
``SourceOptions.extra["rgb_size"]`` when given, else the ARKit video size whose centre is
nearest the principal point (else twice the principal point).
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from capture.errors import RecordingError
from capture.frames import DepthFrame, Intrinsics
from capture.sources.arkit import pose_matrix
from capture.sources.base import FrameSource, SourceOptions, register_source

log = logging.getLogger(__name__)

DEPTH_UNIT = 0.001
ARKIT_VIDEO_SIZES = ((1920, 1440), (1440, 1080), (1280, 960), (640, 480), (3840, 2880))
"""4:3 video sizes ARKit records, for finding the size camera_matrix.csv refers to."""


@dataclass(frozen=True)
class StrayRow:
    """One odometry.csv row: ``pose`` (4, 4) camera-to-world, OpenCV camera convention."""

    timestamp: float
    frame: int
    pose: np.ndarray


def read_camera_matrix(path: Path) -> np.ndarray:
    """The 3x3 matrix of ``camera_matrix.csv`` (float64)."""
    try:
        rows = [r for r in csv.reader(path.read_text().splitlines()) if r]
        k = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise RecordingError(f"cannot read {path.name}: {exc}") from exc
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise RecordingError(f"{path.name} must hold a 3x3 camera matrix, got shape {k.shape}")
    return k


def read_odometry(path: Path) -> list[StrayRow]:
    """The rows of ``odometry.csv`` (with or without the header / timestamp and frame columns)."""
    try:
        lines = [r for r in csv.reader(path.read_text().splitlines()) if r]
    except OSError as exc:
        raise RecordingError(f"cannot read {path.name}: {exc}") from exc
    if lines and not _is_number(lines[0][0]):
        header = [c.strip().lower() for c in lines[0]]
        lines = lines[1:]
    else:
        header = []
    rows: list[list[float]] = []
    for n, line in enumerate(lines):
        try:
            rows.append([float(v) for v in line])
        except ValueError:
            raise RecordingError(f"{path.name} line {n + 2}: not numbers: {line}") from None
    if not rows:
        raise RecordingError(f"{path.name} holds no poses")
    width = {len(r) for r in rows}
    if width not in ({9}, {7}):
        raise RecordingError(f"{path.name}: expected 9 (or 7) columns per row, got {sorted(width)}")
    a = np.asarray(rows)
    if a.shape[1] == 9:
        names = (
            header
            if len(header) == 9
            else ["timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw"]
        )
        col = {name: i for i, name in enumerate(names)}
        try:
            ts, fr = a[:, col["timestamp"]], a[:, col["frame"]]
            xyz = a[:, [col["x"], col["y"], col["z"]]]
            quat = a[:, [col["qx"], col["qy"], col["qz"], col["qw"]]]
        except KeyError as exc:
            raise RecordingError(f"{path.name}: header lacks column {exc}") from None
    else:
        fr = np.arange(len(a), dtype=np.float64)
        ts = fr / 60.0  # old exports have no timestamps; ARKit runs at 60 Hz
        xyz, quat = a[:, 0:3], a[:, 3:7]
    poses = pose_matrix(quat, xyz)
    return [StrayRow(float(t), round(float(f)), p) for t, f, p in zip(ts, fr, poses)]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def rgb_size_for(k: np.ndarray, options: SourceOptions) -> tuple[int, int]:
    """The RGB image size ``k`` refers to (``extra["rgb_size"]`` or the nearest ARKit size)."""
    given: Any = options.extra.get("rgb_size")  # anything: checked by the except below
    if given is not None:
        try:
            w, h = (int(v) for v in given)
        except (TypeError, ValueError):
            raise RecordingError(f"rgb_size must be (width, height), got {given!r}") from None
        if w <= 0 or h <= 0:
            raise RecordingError(f"rgb_size must be positive, got {given!r}")
        return w, h
    cx, cy = k[0, 2], k[1, 2]
    best = min(ARKIT_VIDEO_SIZES, key=lambda s: abs(2 * cx - s[0]) + abs(2 * cy - s[1]))
    if abs(2 * cx - best[0]) > 0.1 * best[0] or abs(2 * cy - best[1]) > 0.1 * best[1]:
        # Not an ARKit video size: assume the principal point is at the image centre.
        guess = (round(2 * cx + 1), round(2 * cy + 1))
        log.warning(
            "camera_matrix.csv fits no ARKit video size; assuming %dx%d (set rgb_size if wrong)",
            *guess,
        )
        return guess
    return best


def _png(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im)
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from exc


@register_source
class StraySource(FrameSource):
    """A Stray Scanner export folder (depth, confidence, camera matrix, odometry)."""

    name: ClassVar[str] = "stray"

    @classmethod
    def accepts(cls, location: str | Path) -> bool:
        text = str(location)
        if "://" in text:
            return False
        p = Path(text)
        return p.is_dir() and (p / "odometry.csv").is_file() and (p / "depth").is_dir()

    def __init__(self, location: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(location, options)
        self._rows: list[StrayRow] = []
        self._k: np.ndarray | None = None
        self._intrinsics: Intrinsics | None = None

    def open(self) -> None:
        root = Path(self.location)
        if not root.is_dir():
            raise RecordingError(f"not a Stray Scanner folder: {root}")
        for name in ("camera_matrix.csv", "odometry.csv", "depth"):
            if not (root / name).exists():
                raise RecordingError(f"Stray Scanner folder {root.name} lacks {name}")
        self._k = read_camera_matrix(root / "camera_matrix.csv")
        self._rows = read_odometry(root / "odometry.csv")

    def __len__(self) -> int:
        cap = self.options.max_frames
        return min(len(self._rows), cap) if cap is not None else len(self._rows)

    def describe(self) -> dict[str, object]:
        k = self._intrinsics
        return {
            **super().describe(),
            "format": "Stray Scanner",
            "frames": len(self),
            "depth_size": [k.width, k.height] if k else None,
            "min_confidence": self.options.min_confidence,
        }

    def _depth_intrinsics(self, width: int, height: int) -> Intrinsics:
        k = self._intrinsics
        if k is None or (k.width, k.height) != (width, height):
            m = self._k if self._k is not None else np.eye(3)
            w, h = rgb_size_for(m, self.options)
            fx, fy, cx, cy = (float(v) for v in (m[0, 0], m[1, 1], m[0, 2], m[1, 2]))
            k = Intrinsics(w, h, fx, fy, cx, cy).scaled(width, height)
            self._intrinsics = k
        return k

    def frames(self) -> Iterator[DepthFrame]:
        if not self._rows:
            self.open()
        root = Path(self.location)
        cap = self.options.max_frames
        t0 = self._rows[0].timestamp
        for count, row in enumerate(self._rows):
            if cap is not None and count >= cap:
                return
            name = f"{row.frame:06d}.png"
            path = root / "depth" / name
            if not path.is_file():
                raise RecordingError(f"Stray Scanner folder {root.name} lacks depth/{name}")
            raw = _png(path)
            if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32):
                raise RecordingError(f"depth/{name} is not a 16-bit depth image ({raw.dtype})")
            raw = raw.astype(np.uint16)
            depth = raw.astype(np.float32) * np.float32(DEPTH_UNIT)
            conf_path = root / "confidence" / name
            if conf_path.is_file():
                conf = _png(conf_path)
                if conf.shape != depth.shape:
                    raise RecordingError(f"confidence/{name} is {conf.shape}, depth {depth.shape}")
                depth[conf < self.options.min_confidence] = np.nan
            h, w = depth.shape
            yield DepthFrame(
                depth=depth,
                intrinsics=self._depth_intrinsics(w, h),
                timestamp=row.timestamp - t0,
                index=count,
                pose=row.pose,
                meta={"source": "stray", "frame": row.frame, "depth_unit": DEPTH_UNIT},
            )
