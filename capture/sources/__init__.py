"""Recording and device readers, one module per format, all yielding :class:`DepthFrame`.

Importing this package registers every built-in source.
"""

from __future__ import annotations

# Built-in sources register themselves on import (order = priority in open_source).
from capture.sources import oak, realsense_bag, record3d, ros2_bag, stray  # noqa: F401
from capture.sources.base import SOURCES, FrameSource, SourceOptions, open_source, register_source

__all__ = ["SOURCES", "FrameSource", "SourceOptions", "open_source", "register_source"]
