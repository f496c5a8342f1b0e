"""fkcal: forward-kinematics calibration of serial robots (Wu, UCLA 2023), with a MuJoCo bench.

``import fkcal`` gives the calibration library's public face (:mod:`calib`) and
``__version__``; the command line is :mod:`fkcal.cli` (``fkcal`` or ``python -m fkcal``).
The library is imported on first use, so ``fkcal --version`` and ``--help`` stay fast.
"""

from __future__ import annotations

from importlib import metadata
from typing import Any

from calib.threads import limit_blas_threads

limit_blas_threads()  # before numpy is imported anywhere below (calib's __init__ is lazy)

try:
    __version__ = metadata.version("fkcal")
except metadata.PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0+unknown"


def __getattr__(name: str) -> Any:
    import calib

    if name in calib.__all__:
        return getattr(calib, name)
    raise AttributeError(f"module 'fkcal' has no attribute {name!r}")


def __dir__() -> list[str]:
    import calib

    return sorted([*calib.__all__, "__version__"])
