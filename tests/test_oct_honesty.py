"""What the OCT localization must not pass as good: two tools in one scan, a steep view under either
tip model, and POOR readings inside the precision test's figures (the OCT audit of 2026-12-25)."""

from __future__ import annotations

import json
import math

import numpy as np

from calib.oct import OCTVolume, localize_each
from fkcal.cli import main
from sim.devices.oct import OCTDevice
from sim.devices.oct_render import tool_pose

DEVICE = OCTDevice()
CENTER = np.array(DEVICE.settings.center_m)


def test_two_tools_in_view_are_poor():
    """The bounding box cut the cloud in half and one of the two tools came back unflagged (thesis model:
    3505 of 7381 points kept, the tip 89 um from tool 2's)."""
    T1 = tool_pose(CENTER + [0, -1.5e-3, 0], math.radians(67), math.radians(30))
    T2 = tool_pose(CENTER + [0.5e-3, 1.5e-3, 0.3e-3], math.radians(70), math.radians(150))
    v1, v2 = DEVICE.scan(T1, np.random.default_rng(1)), DEVICE.scan(T2, np.random.default_rng(101))
    both = OCTVolume(np.maximum(v1.volume, v2.volume), v1.spacing_m, v1.origin_m, v1.axes)
    for model, loc in localize_each(both, DEVICE.localization, ("thesis", "hemisphere")).items():
        assert loc.poor and "another object in view" in loc.reason, (model, loc.reason)
    one = localize_each(v1, DEVICE.localization, ("thesis", "hemisphere"))
    assert not any("another object" in loc.reason for loc in one.values())


def test_a_steep_view_is_poor_under_the_thesis_model_too():
    """At 20 deg to the lens axis the thesis' step 4 lands ~380 um behind the apex, unflagged (the
    hemisphere model said "steep view" of the same scan)."""
    T = tool_pose(CENTER, math.radians(20), math.radians(30))
    locs = localize_each(DEVICE.scan(T, np.random.default_rng(2)), DEVICE.localization, ("thesis", "hemisphere"))
    assert locs["thesis"].detected and np.linalg.norm(locs["thesis"].tip_m - T[:3, 3]) > 200e-6
    for loc in locs.values():
        assert loc.poor and "steep view" in loc.reason


def test_oct_precision_leaves_poor_scans_out_and_counts_them(tmp_path, capsys):
    """At 20 deg every hemisphere scan is POOR ("steep view"), which the device drops, yet the figures
    counted them: "4/4 scans ... bias 11.4 um", no POOR count in the JSON."""
    assert main(["oct-precision", "--n", "2", "--seed", "1", "--phi-deg", "20", "--json",
                 str(tmp_path / "p.json")]) == 0
    doc = json.loads((tmp_path / "p.json").read_text())
    for res in (doc, doc["other_tip_model"]):
        assert res["n"] + res["n_poor"] <= res["n_scans"] == 2
    assert doc["tip_model"] == "hemisphere" and doc["n_poor"] == 2 and doc["n"] == 0 and doc["tip_bias_m"] is None
    assert "POOR" in capsys.readouterr().out


def test_oct_precision_at_the_bench_s_view_keeps_every_scan(tmp_path):
    assert main(["oct-precision", "--n", "2", "--json", str(tmp_path / "p.json")]) == 0
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["n"] == 2 and doc["n_poor"] == 0
    assert doc["tip_bias_m"] < 5e-6  # the hemisphere on the device's own tool values (cap length, radius)
