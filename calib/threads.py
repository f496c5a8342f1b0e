"""BLAS thread count: one thread by default, the user's explicit setting wins.

No fkcal matrix is large enough to gain from a second BLAS thread, and on a loaded
machine OpenBLAS' spinning threads make small products 1.3-20x slower (issue 14,
docs/benchmarks.md). The thread pools read their size from the environment when the
BLAS library is loaded, i.e. when numpy is first imported, so :func:`limit_blas_threads`
must run before that; this module therefore imports nothing heavy (no numpy).

Entry points call it first thing::

    from calib.threads import limit_blas_threads
    limit_blas_threads()

``calib/__init__`` imports nothing eagerly, so ``import calib.threads`` loads no numpy;
if numpy is already loaded, the function also limits the running pools through
``threadpoolctl``.

At run time (numpy already loaded) use :func:`blas_threads`, a ``threadpoolctl`` context.
"""

from __future__ import annotations

import functools
import os
import sys
import threading
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from contextlib import contextmanager
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")

# The variables the common BLAS / OpenMP runtimes read at load time.
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
DEFAULT_THREADS = "1"


def limit_blas_threads(environ: MutableMapping[str, str] | None = None, threads: str = DEFAULT_THREADS) -> dict:
    """Pin BLAS/OpenMP to ``threads`` threads unless the user chose a count.

    If any of :data:`THREAD_VARIABLES` is set (to a non-empty value) the user has made
    a choice and nothing is changed, so ``OMP_NUM_THREADS=2 fkcal ...`` keeps 2 threads
    for OpenBLAS too, as OpenBLAS itself would read it. Otherwise all three are set.

    Best called before numpy is imported: the pools then start with one thread. If
    numpy (and so its BLAS) is already loaded -- ``import calib`` loads it -- the limit
    is also applied to the running pools with ``threadpoolctl`` (for the rest of the
    process), so calling it late is still correct, only a little slower.

    Args:
        environ: The environment to edit (default ``os.environ``). When given, only
            that mapping is edited and the running pools are left alone.
        threads: The thread count to set, as a string of a positive integer (default "1").

    Returns:
        The variables this call set, name -> value (empty when the user's choice was kept).
    """
    env = os.environ if environ is None else environ
    if any(env.get(name, "").strip() for name in THREAD_VARIABLES):
        return {}
    changed = {name: threads for name in THREAD_VARIABLES}
    env.update(changed)
    if environ is None and numpy_loaded():
        global _RUNTIME_LIMIT
        from threadpoolctl import threadpool_limits

        _RUNTIME_LIMIT = threadpool_limits(limits=int(threads), user_api="blas")  # kept: lasts for the process
    return changed


_RUNTIME_LIMIT = None


def numpy_loaded(modules: Mapping[str, object] | None = None) -> bool:
    """Whether numpy has been imported already (then :func:`limit_blas_threads` is late)."""
    return "numpy" in (sys.modules if modules is None else modules)


@contextmanager
def blas_threads(threads: int | None) -> Iterator[None]:
    """Run a block with ``threads`` BLAS threads (``threadpoolctl.threadpool_limits``).

    Args:
        threads: Thread count for the block; None leaves the pools as they are (e.g.
            to time "the default" next to a pinned run).

    Yields:
        Nothing; the previous limits are restored on exit.
    """
    if threads is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=int(threads), user_api="blas"):
        yield


def one_blas_thread(fn: Callable[P, R]) -> Callable[P, R]:
    """Decorate a function to run with one BLAS thread whatever the caller set: for results that
    follow rounding (an SLSQP path through the design space took other poses with 2 OpenBLAS
    threads than with 1: the output-safety audit), so the same seed gives the same bytes.

    The pools' size is the process's, so calls overlapping in threads share one limit: the first
    to enter sets it, the last to leave restores the caller's. Each restoring its own had left the
    pools at the caller's count under a call still running, and at one thread after both (the
    library audit).
    """

    @functools.wraps(fn)
    def pinned(*args: P.args, **kwargs: P.kwargs) -> R:
        _pin_one_thread()
        try:
            return fn(*args, **kwargs)
        finally:
            _unpin_one_thread()

    return pinned


_PIN_LOCK = threading.Lock()
_pins = 0  # pinned calls running, in any thread
_pin_limit = None  # their shared threadpoolctl limit while any runs


def _pin_one_thread() -> None:
    global _pins, _pin_limit
    with _PIN_LOCK:
        if _pins == 0:
            from threadpoolctl import threadpool_limits

            _release_blas_control()
            _pin_limit = threadpool_limits(limits=1, user_api="blas")
            _release_blas_control()
        _pins += 1


def _unpin_one_thread() -> None:
    global _pins, _pin_limit
    with _PIN_LOCK:
        _pins -= 1
        if _pins == 0 and _pin_limit is not None:
            _release_blas_control()
            _pin_limit.restore_original_limits()
            _release_blas_control()
            _pin_limit = None


def _release_blas_control() -> None:
    """Let any thread set the pools' size next.

    threadpoolctl (3.6 and later) lets only one thread change a process-wide OpenBLAS pool: the
    first to try, until it lets go, which ``threadpool_limits`` outside a ``with`` block never
    does; other threads' calls are silently ignored. A pinned call in the main thread thus left
    one in a worker at the caller's count, and the last of overlapping calls to leave could not
    restore it. The pinned calls above change the pools under their own lock, so none contends.
    """
    from threadpoolctl import OpenBLASController

    clear = getattr(OpenBLASController, "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)


def blas_info() -> list[dict]:
    """The loaded BLAS pools (``threadpoolctl.threadpool_info``), for reports."""
    from threadpoolctl import threadpool_info

    return [p for p in threadpool_info() if p.get("user_api") == "blas"]
