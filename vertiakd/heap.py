"""Keep the memory a computation frees for its next round (glibc's malloc).

A prior allocates tens of MB of short-lived tensors (the terrain encoders' maps of 2 x 600 patches), an
MPPI plan a few MB per rollout step. glibc handed those back to the kernel after each round, so the
next round took them again as fresh pages: about 6000 page faults (24 MB zeroed) per
``POST /v1/priors`` and about 5400 per MPPI plan at K = 256. Two servers side by side computed a prior
in 36.6 ms with the heap returned and 23.0 ms with it kept. Fixing the mmap threshold at its maximum and
raising the trim threshold keeps freed blocks in the heap, where the next round reuses them: the page
faults went to 0 in both. The cost is that a process keeps its peak heap (what its largest round
needed) instead of returning it between rounds. The server applies it at start-up
(``VERTIAKD_RETAIN_HEAP``), and so do the commands that drive or evaluate (``vertiakd.cli.use_cores``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

MiB = 1 << 20
# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc refuses a larger mmap threshold on 64-bit (HEAP_MAX_SIZE / 2): blocks above it are still
# mapped per allocation and returned on free, which bounds what a rare huge request leaves behind.
MAX_MMAP_THRESHOLD = 32 * MiB


def retain_heap(mmap_threshold: int = MAX_MMAP_THRESHOLD, trim_threshold: int = 1024 * MiB) -> bool:
    """Serve allocations up to ``mmap_threshold`` bytes from the heap and return free heap to the kernel
    only beyond ``trim_threshold`` bytes; process-wide. True if applied, False where malloc is not
    glibc's (the call is then a no-op)."""
    if not 0 < mmap_threshold <= MAX_MMAP_THRESHOLD:
        raise ValueError(f"mmap_threshold must be in (0, {MAX_MMAP_THRESHOLD}] bytes, got {mmap_threshold}")
    if trim_threshold <= 0:
        raise ValueError(f"trim_threshold must be positive, got {trim_threshold}")
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(
        libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold) and libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold)
    )
