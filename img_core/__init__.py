"""iMG: isomorphic mesh generation from point clouds with MLPs (Miyauchi et al.).

Data flow: points -> normalise -> global mapping (R1) -> coarse local mapping (R2) -> fine local
mapping (R3), every mesh sharing the reference mesh's triangles.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from img_core.api import Generation, StageResult, generate
    from img_core.config import ImgConfig
    from img_core.reference import ReferenceMesh, icosphere_reference, mesh_reference

# Loaded on first use (PEP 562), so that ``import img_core.errors`` (the CLI's ``--help`` path)
# does not import torch.
_LAZY = {
    "Generation": "img_core.api",
    "StageResult": "img_core.api",
    "generate": "img_core.api",
    "ImgConfig": "img_core.config",
    "ReferenceMesh": "img_core.reference",
    "icosphere_reference": "img_core.reference",
    "mesh_reference": "img_core.reference",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'img_core' has no attribute {name!r}")


__all__ = [
    "Generation",
    "ImgConfig",
    "ReferenceMesh",
    "StageResult",
    "generate",
    "icosphere_reference",
    "mesh_reference",
]
