"""Fusion: turntable depth views -> one upright, turntable-centred point cloud (Open3D, numpy).

``backproject`` turns depth images into points, ``turntable`` finds the disc plane, the object
and the axis, ``register`` / ``posegraph`` align the views, ``merge`` makes one cloud of them,
``fuse`` runs the stage.
"""

from __future__ import annotations

from capture.fusion.config import FusionConfig
from capture.fusion.fuse import FusedCloud, ViewRegistration, fuse

__all__ = ["FusedCloud", "FusionConfig", "ViewRegistration", "fuse"]
