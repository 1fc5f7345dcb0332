"""iMG: isomorphic mesh generation from point clouds with MLPs (Miyauchi et al.).

Data flow: points -> normalise -> global mapping (R1) -> coarse local mapping (R2) -> fine local
mapping (R3), every mesh sharing the reference mesh's triangles.
"""

from __future__ import annotations

from img_core.api import Generation, StageResult, generate
from img_core.config import ImgConfig
from img_core.reference import ReferenceMesh, icosphere_reference, mesh_reference

__all__ = [
    "Generation",
    "ImgConfig",
    "ReferenceMesh",
    "StageResult",
    "generate",
    "icosphere_reference",
    "mesh_reference",
]
