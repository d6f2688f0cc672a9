"""Keep freed heap memory in the process instead of giving it back to the kernel after every frame.

glibc's malloc serves large blocks (a decoded frame, the sampler's per-frame maps and index
arrays) with mmap, or from the top of the heap, and hands them back to the kernel when they
are freed; the next frame's arrays are then faulted in again page by page, each page zeroed
by the kernel. A replay of the 960x540 bench drive (bench/throughput.py) took 1.07 million
minor page faults in 1800 frames, ~590 a frame, and 10% of its CPU time was the kernel's.
Served from the heap, with the heap trimmed only beyond 256 MB of free space, it took 44
thousand and the kernel's share fell to 2%. The per-frame working set is the same from frame
to frame, so memory stays flat (bench/throughput.py measures it over 10 minutes of drive).

Set once per process: every executor does it when it is made, and so does the tracker child.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1  # mallopt parameter numbers (malloc.h)
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 << 20  # blocks below this come from the heap (glibc's ceiling on 64-bit)
TRIM_THRESHOLD = 256 << 20  # free space at the top of the heap kept before it is given back
TOP_PAD = 16 << 20  # the heap grows by this much more than asked (untouched pages cost no memory)

_applied = False


def keep_freed_memory() -> bool:
    """Apply the settings above to glibc's malloc; True once they are (elsewhere: nothing, False)."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _applied = all(mallopt(param, value) == 1 for param, value in (
        (_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_TOP_PAD, TOP_PAD)))
    return _applied
