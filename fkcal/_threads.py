"""One BLAS thread by default, set before numpy is imported.

No fkcal matrix is large enough to gain from a second BLAS thread, and on a loaded
machine a second one makes dense work 1.3-20x slower (docs/benchmarks.md). A user's
explicit ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS`` wins:
if any is set, none is changed. This module must not import numpy.
"""

from __future__ import annotations

import os

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads(n: int = 1, environ: dict[str, str] | None = None) -> bool:
    """Set the BLAS thread variables to ``n`` unless the user set one of them.

    Args:
        n: Threads per BLAS call.
        environ: The environment to change (default ``os.environ``).

    Returns:
        True if the variables were set here, False if the user's setting was kept.
    """
    env = os.environ if environ is None else environ
    if any(v in env for v in THREAD_VARIABLES):
        return False
    for v in THREAD_VARIABLES:
        env[v] = str(n)
    return True
