"""ROS2 bags: ``.db3`` (sqlite3) and ``.mcap`` files, or a bag folder with ``metadata.yaml``."""

from __future__ import annotations

from pathlib import Path

from capture.errors import RecordingError
from capture.sources.bagbase import BagReader, BagSource
from capture.sources.base import register_source

_MAGIC = {".db3": b"SQLite format 3\0", ".mcap": b"\x89MCAP0\r\n"}


@register_source
class Ros2BagSource(BagSource):
    """A ROS2 bag as librealsense >= 2.56 or ``ros2 bag record`` write it: depth as
    sensor_msgs/Image, compressedDepth CompressedImage or librealsense's raw frames; intrinsics
    as CameraInfo or librealsense's ``width=..;fx=..`` strings.
    """

    suffixes = (".db3", ".mcap")
    name = "ros2-bag"
    format_name = "ROS2 bag"
    ros2 = True

    @classmethod
    def accepts(cls, location: str | Path) -> bool:
        text = str(location)
        if "://" not in text and (Path(text) / "metadata.yaml").is_file():
            return True
        return super().accepts(location)

    def _check_file(self, path: Path) -> None:
        if path.is_dir():
            if not (path / "metadata.yaml").is_file():
                raise RecordingError(f"not a ROS2 bag: folder {path} has no metadata.yaml")
            return
        magic = _MAGIC.get(path.suffix.lower())
        if magic is None:
            raise RecordingError(f"not a ROS2 bag: {path} (expected .db3, .mcap or a bag folder)")
        with path.open("rb") as f:
            head = f.read(len(magic))
        if head != magic:
            kind = "sqlite3 (.db3)" if path.suffix.lower() == ".db3" else "MCAP"
            raise RecordingError(f"not a ROS2 bag: {path} is not an {kind} file")

    def _make_reader(self, path: Path) -> BagReader:
        from rosbags.rosbag2 import Reader

        return Reader(path)
