"""glibc's allocator told to keep freed memory for reuse, in the ``fkcal`` command.

A large calibration allocates and frees arrays of hundreds of MB again and again (the
stacked Jacobian of 200,000 P rows is 600,000 x 36 floats, 173 MB, built six times in the
solve and again after it; an OCT volume is 64 MB). glibc serves each block above its mmap
threshold (at most 32 MB) with a fresh ``mmap`` and unmaps it when freed, so the next one
faults its pages in from the kernel again: on this project's VM 430,000 page faults and
6-13 s of system time in a 17-30 s calibration of 200,000 rows. With the mmap threshold
raised to 1 GiB and trimming off, freed blocks stay in the heap and are reused: 226,000
faults (each page of the peak once), 1-2 s of system time, peak RSS 853 -> 921 MB, the
results bit for bit the same (docs/benchmarks.md, "Issue 14, fourth pass").

This is the application's policy, as the BLAS thread count is: :mod:`calib` leaves a
library user's process alone. A user's own glibc malloc settings (``MALLOC_*`` variables
or ``GLIBC_TUNABLES``) win; where there is no glibc ``mallopt`` (macOS, Windows) nothing is
done, and on a libc whose ``mallopt`` refuses a setting (musl) the rest are not tried.
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Mapping

# mallopt parameters (glibc's malloc.h).
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3

# Blocks up to 1 GiB come from the heap (a larger one is mmapped as before), freed memory
# is never returned to the kernel, and the heap grows 64 MiB beyond each request.
SETTINGS = ((M_MMAP_THRESHOLD, 1 << 30), (M_TRIM_THRESHOLD, (1 << 31) - 1), (M_TOP_PAD, 64 << 20))


def user_chose_malloc_settings(environ: Mapping[str, str]) -> bool:
    """Whether the environment sets glibc malloc parameters (then they are left as they are)."""
    return any(k.startswith("MALLOC_") for k in environ) or "glibc.malloc" in environ.get("GLIBC_TUNABLES", "")


def keep_freed_memory(environ: Mapping[str, str] | None = None) -> bool:
    """Apply :data:`SETTINGS` to this process's glibc allocator (see the module).

    Args:
        environ: The environment to consult (default ``os.environ``).

    Returns:
        True when every setting was applied; False when the user's settings were kept or
        the C library has no (working) ``mallopt``.
    """
    if user_chose_malloc_settings(os.environ if environ is None else environ):
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in SETTINGS)
