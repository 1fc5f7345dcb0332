"""Process settings that make CPU training faster: glibc's allocator keeps freed tensors.

A training step allocates its activations and gradients afresh (tens of MB in coarse mapping).
glibc serves blocks above its mmap threshold with fresh ``mmap`` pages and returns them to the
kernel when freed, and trims the top of its heap whenever more than twice that threshold lies
free there, so each step touches new zero pages: one page fault per 4 KiB written.
:func:`retain_freed_memory` raises both thresholds so that freed blocks are reused in place;
measured in docs/benchmark-history.md.

It changes only where memory comes from, never a value: the same seed gives the same mesh.
The cost is that the process keeps up to ``trim_threshold`` of freed memory mapped.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

log = logging.getLogger(__name__)

MMAP_THRESHOLD = 32 * 1024 * 1024
"""Blocks below this come from the heap, never from their own ``mmap`` (glibc's maximum)."""
TRIM_THRESHOLD = 1024 * 1024 * 1024
"""Free memory at the top of the heap kept mapped rather than returned to the kernel."""

_M_TRIM_THRESHOLD = -1  # mallopt parameter numbers, from glibc's malloc.h
_M_MMAP_THRESHOLD = -3


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        libc.gnu_get_libc_version  # noqa: B018 - glibc only (musl has no mallopt knobs)
        return libc
    except (OSError, AttributeError):
        return None


def retain_freed_memory(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> bool:
    """Make glibc reuse freed blocks of up to ``mmap_threshold`` bytes instead of unmapping them.

    Process-wide and idempotent; call it once at start-up (``img-capture`` and the benchmarks
    do). Returns True when applied, False where the C library is not glibc (nothing changes).
    """
    libc = _libc()
    if libc is None:
        log.debug("retain_freed_memory: not glibc; allocator left as it is")
        return False
    ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)))
    ok = bool(libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold))) and ok
    if not ok:
        log.debug("retain_freed_memory: mallopt refused %d / %d", mmap_threshold, trim_threshold)
    return ok
