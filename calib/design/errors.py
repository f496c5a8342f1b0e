"""Errors of the experiment-design package (docs/design.md)."""

from __future__ import annotations

from calib.errors import CalibError


class DesignError(CalibError):
    """Bad design input: a malformed design.toml, pool, prior or option."""


class SingularDesignError(DesignError):
    """The design's Fisher information is singular: too few points (N < N_min, 4.10)
    or poses that cannot determine the free parameters."""
