"""Fusion: turntable depth views -> one upright, turntable-centred point cloud (Open3D, numpy).

In data-flow order: ``backproject`` turns depth images into points; ``scene`` finds the
turntable as the plane the object stands on, and the object on it (``turntable`` holds the
plane, footprint and axis geometry); ``visibility`` keeps what each camera saw, to score
placements by free space; ``register`` / ``posegraph`` align the views by turns about the axis,
``refine`` refines them jointly, ``free`` registers without a turntable model (the object alone
in view, or moved on the disc); ``confidence`` judges the result; ``merge`` makes one cloud;
``fuse`` runs the stage.
"""

from __future__ import annotations

from capture.fusion.config import FusionConfig
from capture.fusion.fuse import FusedCloud, ViewRegistration, fuse

__all__ = ["FusedCloud", "FusionConfig", "ViewRegistration", "fuse"]
