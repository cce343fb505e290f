"""Keep the recorder's large message buffers out of glibc's heap, so its RSS does not creep.

Why: glibc maps an allocation of at least M_MMAP_THRESHOLD bytes on its own (unmapped
again on free) only when the heap has no free block for it, and by default it *raises* that
threshold to the size of any mapped block that is freed (up to 32 MiB). After the first
freed MCAP chunk buffer (~2-4 MiB), every 310 KiB strain message (25,800 gauges), its rmw
copy and every chunk buffer came from the heap instead, and the heap kept growing by
~2.8 MiB steps that stayed free inside it: in a 150 s soak, bag_recorder's RSS grew
22 MB, all of it free space in the heap (mallinfo2: in use flat at ~21 MiB, free 15 ->
36 MiB). With the threshold set explicitly (which turns the dynamic raise off) at glibc's
own starting value of 128 KiB, those buffers are mapped and unmapped each time: the same
soak grew 1.4 MB (the heap 0.3 MiB), at about the same CPU (19.1 % vs 18.2 % of a core).

It must be set at process start, before the heap has large free blocks to serve them from.
No-op where the C library has no `mallopt` (not glibc) or refuses the setting.
"""
from __future__ import annotations

import ctypes
import ctypes.util

#: mallopt parameter (glibc malloc.h)
M_MMAP_THRESHOLD = -3
#: glibc's starting value of the dynamic threshold
LARGE_BUFFER_BYTES = 128 * 1024


def keep_large_buffers_mapped(threshold_bytes: int = LARGE_BUFFER_BYTES) -> bool:
    """Fix glibc's mmap threshold at `threshold_bytes` for this process; True if it took."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt(M_MMAP_THRESHOLD, int(threshold_bytes)) == 1
