"""glibc malloc thresholds for the pipeline's large temporaries (processes bevclassic owns).

Each query allocates and frees many arrays of a few MB to a few tens of MB (FFT canvases, rotated template
stacks, map spectra). glibc serves an allocation above its mmap threshold (128 KiB at start, raised on the fly
only by freeing a larger mmapped block, at most to 32 MiB) with a fresh ``mmap`` and returns it on ``free``: the
next query's buffer is new memory again, and every page of it is faulted in. Which buffers stayed on the heap
thus depended on what the process happened to free first: decoding a map's bitmask by one allocation less
made ``fast`` 1.3x slower per query (t100, 20 queries: 3.3 against 2.5 s of CPU), and a 3 km town's eval took
337 against 218 ms a query, for 3 % more peak memory at the fixed threshold below.

:func:`keep_large_buffers` fixes the thresholds (which also ends glibc's adjusting them): buffers up to
:data:`MMAP_THRESHOLD_BYTES` come from the heap and are reused; up to :data:`TRIM_THRESHOLD_BYTES` of free heap
top are kept. It is called where bevclassic owns the process (the command line, eval's pool and Dask workers),
never on import: a Python program that uses the library keeps its own allocator settings. The environment's
``MALLOC_*_`` variables, where set, stand instead (glibc reads them at start).
"""
from __future__ import annotations

import os
import sys

__all__ = ["keep_large_buffers", "MMAP_THRESHOLD_BYTES", "TRIM_THRESHOLD_BYTES"]

#: the largest allocation served from the heap (glibc's own ceiling of its adjusted threshold)
MMAP_THRESHOLD_BYTES = 32 << 20
#: free memory at the heap's top kept for the next query rather than returned to the system
TRIM_THRESHOLD_BYTES = 128 << 20
# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")
_set = False


def keep_large_buffers() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (see the module); True when they are set (now or
    before), False where there is no glibc ``mallopt`` or the environment sets them."""
    global _set
    if _set:
        return True
    if not sys.platform.startswith("linux") or any(k in os.environ for k in _ENV):
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # another C library (musl): its allocator is left as it is
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _set = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                    TRIM_THRESHOLD_BYTES))
    return _set
