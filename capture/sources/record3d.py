"""Record3D ``.r3d`` exports (iPhone LiDAR / TrueDepth), replayed by path.

An ``.r3d`` file is a zip holding:

* ``metadata``: JSON with ``w``, ``h`` (RGB size), ``dw``, ``dh`` (depth size), ``K`` (the
  3x3 RGB camera matrix, column-major, at RGB resolution), ``fps``, ``poses`` (one
  ``[qx, qy, qz, qw, tx, ty, tz]`` ARKit camera-to-world pose per frame) and, in newer
  versions, ``frameTimestamps`` (s).
* ``rgbd/N.depth``: LZFSE-compressed float32 depth in metres (dh x dw; NaN where unknown),
  ``rgbd/N.conf``: LZFSE-compressed uint8 confidence 0-2, ``rgbd/N.jpg``: the colour image.

Pixels whose confidence is below ``SourceOptions.min_confidence`` become NaN. Poses are
converted to our OpenCV-style camera convention (see :mod:`capture.sources.arkit`).
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from capture.errors import RecordingError
from capture.frames import DepthFrame, Intrinsics
from capture.sources.arkit import ARKIT_TO_OPENCV, pose_matrix
from capture.sources.base import FrameSource, SourceOptions, register_source

_FRAME = re.compile(r"^rgbd/(\d+)\.depth$")


def _lzfse() -> Any:
    try:
        import lzfse
    except ImportError as exc:
        raise RecordingError(
            "reading .r3d needs an LZFSE decoder; install it with: pip install lzfse"
        ) from exc
    return lzfse


def _check_metadata(meta: object, name: str) -> dict[str, Any]:
    if not isinstance(meta, dict):
        raise RecordingError(f"{name}: metadata is not a JSON object")
    missing = [k for k in ("w", "h", "dw", "dh", "K") if k not in meta]
    if missing:
        raise RecordingError(f"{name}: metadata lacks {', '.join(missing)}")
    for key in ("w", "h", "dw", "dh"):
        if not isinstance(meta[key], int) or meta[key] <= 0:
            raise RecordingError(f"{name}: metadata {key} must be a positive integer")
    k = np.asarray(meta["K"], dtype=np.float64)
    if k.size != 9 or not np.all(np.isfinite(k)):
        raise RecordingError(f"{name}: metadata K must be 9 finite numbers")
    return meta


def intrinsics_from_metadata(meta: dict[str, Any]) -> Intrinsics:
    """The depth image's intrinsics: ``K`` (column-major, RGB size) scaled to ``dw`` x ``dh``."""
    k = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3).T
    fx, fy, cx, cy = (float(v) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
    rgb = Intrinsics(int(meta["w"]), int(meta["h"]), fx, fy, cx, cy)
    return rgb.scaled(int(meta["dw"]), int(meta["dh"]))


def _decode(lzfse: Any, data: bytes, dtype: type, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        raw = lzfse.decompress(data)
    except Exception as exc:  # lzfse.error: a corrupt or non-LZFSE member
        raise RecordingError(f"{what}: not LZFSE data ({exc})") from exc
    n = shape[0] * shape[1] * np.dtype(dtype).itemsize
    if len(raw) != n:
        raise RecordingError(f"{what}: {len(raw)} bytes, expected {n} for {shape[1]}x{shape[0]}")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


@register_source
class Record3DSource(FrameSource):
    """A Record3D ``.r3d`` export: depth, confidence, colour and ARKit poses."""

    suffixes: ClassVar[tuple[str, ...]] = (".r3d",)
    name: ClassVar[str] = "record3d"

    def __init__(self, location: str | Path, options: SourceOptions | None = None) -> None:
        super().__init__(location, options)
        self._zip: zipfile.ZipFile | None = None
        self._meta: dict[str, Any] = {}
        self._ids: list[int] = []
        self._poses: np.ndarray | None = None
        self._intrinsics: Intrinsics | None = None

    def open(self) -> None:
        path = Path(self.location)
        if not path.is_file():
            raise RecordingError(f"recording not found: {path}")
        try:
            self._zip = zipfile.ZipFile(path)
            meta = json.loads(self._zip.read("metadata"))
        except zipfile.BadZipFile as exc:
            raise RecordingError(f"{path.name} is not a Record3D export (not a zip)") from exc
        except KeyError as exc:
            raise RecordingError(f"{path.name} has no metadata member") from exc
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RecordingError(f"{path.name}: metadata is not JSON ({exc})") from exc
        self._meta = _check_metadata(meta, path.name)
        self._intrinsics = intrinsics_from_metadata(self._meta)
        found = (_FRAME.match(n) for n in self._zip.namelist())
        self._ids = sorted(int(m.group(1)) for m in found if m)
        if not self._ids:
            raise RecordingError(f"{path.name} holds no rgbd/N.depth frames")
        poses = self._meta.get("poses")
        if poses:
            p = np.asarray(poses, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 7:
                raise RecordingError(f"{path.name}: poses must be [qx,qy,qz,qw,tx,ty,tz] rows")
            if len(p) <= max(self._ids):
                raise RecordingError(
                    f"{path.name}: {len(p)} poses for frames up to {max(self._ids)}"
                )
            self._poses = pose_matrix(p[:, :4], p[:, 4:]) @ ARKIT_TO_OPENCV

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    def __len__(self) -> int:
        cap = self.options.max_frames
        return min(len(self._ids), cap) if cap is not None else len(self._ids)

    def describe(self) -> dict[str, object]:
        m = self._meta
        return {
            **super().describe(),
            "format": "Record3D r3d",
            "frames": len(self),
            "depth_size": [m.get("dw"), m.get("dh")],
            "rgb_size": [m.get("w"), m.get("h")],
            "poses": self._poses is not None,
            "min_confidence": self.options.min_confidence,
        }

    def _timestamp(self, n: int) -> float:
        stamps = self._meta.get("frameTimestamps")
        if isinstance(stamps, list) and len(stamps) > n:
            return float(stamps[n]) - float(stamps[0])
        fps = float(self._meta.get("fps") or 30.0)
        return n / fps

    def frames(self) -> Iterator[DepthFrame]:
        if self._zip is None:
            self.open()
        zf, k = self._zip, self._intrinsics
        if zf is None or k is None:
            raise RecordingError(f"{self.location} could not be opened")
        lzfse = _lzfse()
        shape = (int(self._meta["dh"]), int(self._meta["dw"]))
        names = set(zf.namelist())
        cap = self.options.max_frames
        for count, n in enumerate(self._ids):
            if cap is not None and count >= cap:
                return
            what = f"{Path(self.location).name} frame {n}"
            depth = _decode(lzfse, zf.read(f"rgbd/{n}.depth"), np.float32, shape, what)
            depth = depth.copy()
            if f"rgbd/{n}.conf" in names:
                conf = _decode(lzfse, zf.read(f"rgbd/{n}.conf"), np.uint8, shape, what)
                depth[conf < self.options.min_confidence] = np.nan
            color = None
            if f"rgbd/{n}.jpg" in names:
                color = _color(zf.read(f"rgbd/{n}.jpg"), shape)
            pose = self._poses[n] if self._poses is not None else None
            yield DepthFrame(
                depth=depth,
                intrinsics=k,
                timestamp=self._timestamp(n),
                index=count,
                color=color,
                pose=pose,
                meta={"source": "record3d", "frame": n},
            )


def _color(jpg: bytes, shape: tuple[int, int]) -> np.ndarray | None:
    """The colour image resized to the depth size (same camera, so then registered)."""
    from PIL import Image

    # Pillow sets Image.BILINEAR by setattr, invisible to mypy; pillow 9.0 has no Resampling
    bilinear = Image.BILINEAR  # type: ignore[attr-defined]
    try:
        with Image.open(io.BytesIO(jpg)) as im:
            return np.asarray(im.convert("RGB").resize((shape[1], shape[0]), bilinear))
    except OSError:
        return None  # a broken preview image never stops a scan: colour is optional
