"""All iMG hyperparameters, one dataclass per stage, composed into :class:`ImgConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from img_core.errors import InputError
from img_core.geometry.holes import HoleConfig
from img_core.reference import TAU_A
from img_core.steps.coarse_map import CoarseConfig
from img_core.steps.fine.config import FineConfig
from img_core.steps.global_map import GlobalConfig
from img_core.transport.sinkhorn import SinkhornConfig

STAGES = ("global", "coarse", "fine")
"""The iMG steps, in the order they run."""


@dataclass(frozen=True)
class ImgConfig:
    """Every option of iMG; the defaults work without per-object tuning."""

    global_map: GlobalConfig = field(default_factory=GlobalConfig)
    """Step 1 (global mapping)."""
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    """Step 2 (coarse local mapping)."""
    fine: FineConfig = field(default_factory=FineConfig)
    """Step 3 (fine local mapping)."""
    sinkhorn: SinkhornConfig = field(default_factory=SinkhornConfig)
    """Correspondence solver shared by all steps."""
    holes: HoleConfig = field(default_factory=HoleConfig)
    """Fill of the vertices that no point supports, after every step
    (:mod:`img_core.geometry.holes`)."""
    tau_a: float = TAU_A
    """Angular radius (rad) of the 32 coarse local meshes."""
    precision: str = "auto"
    """Arithmetic of the MLPs' hidden layers in training steps: ``float32``, ``bfloat16``, or
    ``auto`` (bfloat16 on a CPU with AMX tiles, float32 otherwise; see
    :func:`img_core.api.resolve_precision`). Parameters, optimiser state, the last layer and
    every evaluation that produces a mesh stay float32."""


def scaled_epochs(config: ImgConfig, factor: float) -> ImgConfig:
    """``config`` with every ``*epochs*`` field of every stage multiplied by ``factor``.

    Scaled counts stay at least 1, and a count of 0 (a pass that is off) stays 0."""
    if factor <= 0:
        raise InputError(f"epochs scale must be > 0, got {factor}")
    if factor == 1:
        return config
    changes = {}
    for part in fields(config):
        sub = getattr(config, part.name)
        if not hasattr(sub, "__dataclass_fields__"):
            continue
        changes[part.name] = replace(sub, **{
            f.name: max(1, round(getattr(sub, f.name) * factor)) if getattr(sub, f.name) > 0 else 0
            for f in fields(sub)
            if "epochs" in f.name and isinstance(getattr(sub, f.name), int)
        })
    return replace(config, **changes)


__all__ = [
    "STAGES",
    "CoarseConfig",
    "FineConfig",
    "GlobalConfig",
    "HoleConfig",
    "ImgConfig",
    "SinkhornConfig",
    "scaled_epochs",
]
