"""Audit of ``fkcal localize`` (the volume file contract, docs/oct-volume-format.md) and of
``fkcal simulate`` / ``fkcal scenario``: inputs a user may give that once crashed.

Every bad input is exit 2 with one line on stderr; a volume the pipeline cannot use is a
reported non-detection, never a traceback.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_cli import run

from calib.oct import OCTVolume, load_volume, localize, save_volume

SPACING = np.array([25e-6, 25e-6, 5e-6])


def _noise_volume(shape=(16, 16, 64), seed=0) -> np.ndarray:
    return np.clip(np.random.default_rng(seed).normal(30, 8, shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("dz", [1e-300, 5e-324])
def test_a_tiny_depth_spacing_is_a_non_detection(tmp_path, capsys, dz):
    # The peak window (80 um) in samples overflowed: OverflowError, an internal error
    # (at 5e-12 m: a 57 GB index array).
    path = tmp_path / "scan.npz"
    save_volume(path, OCTVolume(_noise_volume(), np.array([25e-6, 25e-6, dz]), np.zeros(3)))
    loc = localize(load_volume(path))
    assert not loc.detected and loc.reason
    code, out, lines = run(["localize", path], capsys)
    assert code == 0 and lines == [] and "no tool detected" in out
