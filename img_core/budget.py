"""Memory a reference size needs to train, estimated before anything is built, and the check
that refuses a size this machine cannot hold (instead of being killed by the kernel later)."""

from __future__ import annotations

import contextlib
import os
import resource
from pathlib import Path

from img_core.errors import InputError

BASE_BYTES = 1.2e9
"""Resident memory of a run before the reference matters (torch, Open3D, a 2,500-point cloud)."""

BYTES_PER_VERTEX = 24e3
"""Per reference vertex, twice what was measured (peak resident memory grew about 11 KB a
vertex from 10,242 to 40,962 vertices): room for the long tail of a larger mesh."""


def training_bytes(n_vertices: int) -> float:
    """Estimated peak memory (bytes) of a run with a reference of ``n_vertices``."""
    return BASE_BYTES + BYTES_PER_VERTEX * n_vertices


def available_bytes() -> float | None:
    """Memory this process may still use: MemAvailable, capped by an address-space limit;
    None where neither is known."""
    known = []
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                known.append(float(line.split()[1]) * 1024)
    limit = resource.getrlimit(resource.RLIMIT_AS)[0]
    if limit != resource.RLIM_INFINITY:
        known.append(float(limit))
    if not known and hasattr(os, "sysconf"):
        with contextlib.suppress(ValueError, OSError):
            known.append(float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")))
    return min(known) if known else None


def largest_icosphere(budget: float) -> int:
    """The largest icosphere size 10 n^2 + 2 whose estimate fits ``budget`` bytes (0: none)."""
    n = 1
    while training_bytes(10 * (n + 1) ** 2 + 2) <= budget:
        n += 1
    return 10 * n * n + 2 if training_bytes(10 * n * n + 2) <= budget else 0


def check_reference_budget(n_vertices: int, available: float | None = None) -> None:
    """Refuse a reference of ``n_vertices`` whose estimated training memory exceeds what this
    machine has available, saying how much it needs and the largest icosphere that fits."""
    have = available_bytes() if available is None else available
    need = training_bytes(n_vertices)
    if have is None or need <= have:
        return
    largest = largest_icosphere(have)
    fits = f"at most {largest:,} vertices fit here" if largest else "no reference fits"
    raise InputError(
        f"a {n_vertices:,}-vertex reference needs about {need / 1e9:.1f} GB to train (an "
        f"estimate: {BYTES_PER_VERTEX / 1e3:.0f} KB a vertex); this machine has "
        f"{have / 1e9:.1f} GB available: {fits}")
