"""fkcal: forward-kinematics calibration of serial robots (Wu, UCLA 2023), with a MuJoCo bench.

``import fkcal`` gives the calibration library's public face (:mod:`calib`) and
``__version__``; the command line is :mod:`fkcal.cli` (``fkcal`` or ``python -m fkcal``).
The library is imported on first use, so ``fkcal --version`` and ``--help`` stay fast.
"""

from __future__ import annotations

from typing import Any

from calib.threads import limit_blas_threads

limit_blas_threads()  # before numpy is imported anywhere below (calib's __init__ is lazy)


def _version() -> str:
    # importlib.metadata pulls in email and socket (0.1 s): read on first use, inside the command
    # line's Ctrl-C handler (an interrupt here was a traceback: the file-contracts audit).
    from importlib import metadata

    try:
        return metadata.version("fkcal")
    except metadata.PackageNotFoundError:  # running from a source tree that was not installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        version = _version()
        globals()["__version__"] = version
        return version
    import calib

    if name in calib.__all__:
        return getattr(calib, name)
    raise AttributeError(f"module 'fkcal' has no attribute {name!r}")


def __dir__() -> list[str]:
    import calib

    return sorted([*calib.__all__, "__version__"])
