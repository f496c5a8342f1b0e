"""calib.chisquare against scipy.special (chdtrc, chdtri), which it stands in for."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import chdtrc, chdtri

from calib.chisquare import chi2_isf, chi2_sf


@pytest.mark.parametrize("dof", [1, 2, 3, 5, 6, 7.5, 30, 243 * 3 - 34, 12_000, 600_000])
def test_the_upper_tail_is_scipy_s(dof):
    """Around the mean (where the local-minimum test looks) and far into both tails."""
    sd = np.sqrt(2.0 * dof)
    for x in np.concatenate([dof + sd * np.linspace(-4, 12, 41), [1e-300, 1e-20, 1e-6, 0.5 * dof, 3.0 * dof + 50]]):
        if x <= 0:
            continue
        ours, theirs = chi2_sf(float(x), float(dof)), float(chdtrc(dof, x))
        if theirs > 1e-290:
            assert ours == pytest.approx(theirs, rel=1e-11, abs=0), (dof, x)
        else:
            assert ours < 1e-280
    assert chi2_sf(0.0, dof) == 1.0


@pytest.mark.parametrize("dof", [1, 3, 5, 6, 20])
@pytest.mark.parametrize("p", [0.5, 0.05, 0.01, 1e-3, 1e-9])
def test_the_quantile_is_scipy_s(dof, p):
    x = chi2_isf(p, dof)
    assert x == pytest.approx(float(chdtri(dof, p)), rel=1e-11)
    assert chi2_sf(x, dof) == pytest.approx(p, rel=1e-10)


def test_bad_arguments_are_errors():
    for args in ((1.0, 0.0), (float("nan"), 3.0), (1.0, -2.0)):
        with pytest.raises(ValueError, match="chi-square tail"):
            chi2_sf(*args)
    for p in (0.0, 1.0, 2.0):
        with pytest.raises(ValueError, match="chi-square quantile"):
            chi2_isf(p, 3.0)
