"""vehicle_nlos.heap: freed per-frame arrays are reused, not faulted in again page by page."""

from __future__ import annotations

import subprocess
import sys

import pytest

from vehicle_nlos.heap import keep_freed_memory

# a moving camera's frames: the crop box, and with it the maps and index arrays, change size every frame
# (that defeats glibc's adaptive mmap threshold: each new size is mapped and faulted in afresh)
SIZES_MB = (1.25, 2.25, 3.5, 5.5, 1.75, 4.5, 2.75, 0.75)
CYCLE = f"""
import resource, sys
import numpy as np
from vehicle_nlos.heap import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else False
sizes = [int(mb * (1 << 20)) for mb in {SIZES_MB!r}]
def frame(i):
    arrays = [np.ones(sizes[(i + j) % len(sizes)], np.uint8) for j in range(4)]
    return sum(int(a[-1]) for a in arrays)
frame(0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(50):
    frame(i)
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
FRAMES = 50


def _faults(mode: str) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", CYCLE, mode], capture_output=True, text=True, check=True).stdout
    applied, faults = out.split()
    return applied == "True", int(faults)


def test_freed_frames_are_not_faulted_in_again():
    if not keep_freed_memory():
        pytest.skip("not glibc's malloc: nothing to set")
    applied, kept = _faults("keep")
    _, default = _faults("default")
    assert applied
    pages = FRAMES * 4 * sum(SIZES_MB) / len(SIZES_MB) * 256  # pages written by the frames
    assert kept < 0.02 * pages  # the kept heap: the pages are there already
    assert default > 0.3 * pages  # glibc's defaults: most of them were mapped and faulted in afresh


def test_setting_it_twice_is_harmless():
    first = keep_freed_memory()
    assert keep_freed_memory() == first
