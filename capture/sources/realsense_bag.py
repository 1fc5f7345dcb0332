"""ROS1 ``.bag`` recordings: Intel RealSense (librealsense's recorder) and generic ROS1 bags."""

from __future__ import annotations

from pathlib import Path

from capture.errors import RecordingError
from capture.sources.bagbase import BagReader, BagSource
from capture.sources.base import register_source

ROS1_MAGIC = b"#ROSBAG V2.0\n"


@register_source
class RealSenseBagSource(BagSource):
    """A ROS1 bag: librealsense's layout (``/device_0/sensor_0/Depth_0/...``, also pre- and
    post-2.49 image messages) or any bag with a 16UC1/mono16/32FC1 depth Image or compressedDepth
    topic and a CameraInfo beside it. Also any file that starts like a ROS1 bag, whatever its
    name: librealsense before 2.58 writes ROS1 even into a file named ``.db3``.
    """

    suffixes = (".bag",)
    name = "ros1-bag"
    format_name = "ROS1 bag"
    ros2 = False

    @classmethod
    def accepts(cls, location: str | Path) -> bool:
        if super().accepts(location):
            return True
        path = Path(location)
        if "://" in str(location) or not path.is_file():
            return False
        try:
            with path.open("rb") as f:
                return f.read(len(ROS1_MAGIC)) == ROS1_MAGIC
        except OSError:
            return False

    def _check_file(self, path: Path) -> None:
        if path.is_dir():
            raise RecordingError(f"not a ROS1 bag: {path} is a folder")
        with path.open("rb") as f:
            head = f.read(len(ROS1_MAGIC))
        if head != ROS1_MAGIC:
            raise RecordingError(f"not a ROS1 bag: {path} does not start with '#ROSBAG V2.0'")

    def _make_reader(self, path: Path) -> BagReader:
        from rosbags.rosbag1 import Reader

        return Reader(path)
