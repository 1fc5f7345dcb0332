"""retain_freed_memory: glibc keeps a freed 20 MB block in its heap instead of unmapping it."""

import json
import subprocess
import sys

import pytest

from img_core.training.runtime import _libc

PROBE = r"""
import ctypes, json, sys
from img_core.training.runtime import _libc, retain_freed_memory

class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = _libc()
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
applied = retain_freed_memory() if sys.argv[1] == "retain" else None
size = 20 * 1024 * 1024
before = libc.mallinfo2()
block = libc.malloc(size)
ctypes.memset(block, 1, size)
held = libc.mallinfo2()
libc.free(block)
after = libc.mallinfo2()
print(json.dumps({"applied": applied, "mapped_for_it": held.hblkhd - before.hblkhd,
                  "free_in_heap_after": after.fordblks}))
"""


def _probe(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(_libc() is None, reason="needs glibc")
def test_a_freed_large_block_stays_in_the_heap_once_retained():
    size = 20 * 1024 * 1024
    default = _probe("default")
    assert default["mapped_for_it"] >= size  # its own mmap, unmapped on free
    assert default["free_in_heap_after"] < size
    retained = _probe("retain")
    assert retained["applied"] is True
    assert retained["mapped_for_it"] == 0  # served from the heap...
    assert retained["free_in_heap_after"] >= size  # ...and kept there for the next step
