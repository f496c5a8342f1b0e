"""The OCT as a PZ device: precision test (7.1.1), accuracy against the truth over the
IRISS cube, and the CLI (IRISS calibrated end to end from scans: test_oct_calibration.py)."""

import json
import math

import numpy as np
import pytest

from calib.errors import CalibError
from calib.metrics import angle_between
from calib.oct import localize, save_volume
from fkcal.cli import main
from sim.devices.oct import OCTDevice
from sim.devices.oct_render import tool_pose
from sim.studies.precision import precision_test
from sim.studies.simulate import SimulateOptions


def test_precision_test_meets_the_thesis_figures():
    out = precision_test(n=12, seed=3, phi_deg=67.0)
    assert out["n"] == 12 and out["tip_model"] == "hemisphere"
    assert out["tip_scatter_rms_m"] <= 15e-6  # thesis 7.1.1: 15 um
    assert out["axis_scatter_rms_rad"] <= math.radians(0.035)
    assert out["tip_bias_m"] < 10e-6
    assert out["axis_bias_rad"] < math.radians(0.05)
    # The thesis' own step 4 on the same scans lands far behind the rounded apex.
    thesis = out["other_tip_model"]
    assert thesis["tip_model"] == "thesis" and thesis["tip_bias_along_axis_m"] < -50e-6


def test_accuracy_over_the_cube_and_worse_below_phi_th():
    rng = np.random.default_rng(4)
    device = OCTDevice()
    center = np.array(device.settings.center_m)

    def errors(phi_range, n):
        tip_err, axis_err, missed = [], [], 0
        for _ in range(n):
            T = tool_pose(center + rng.uniform(-2e-3, 2e-3, 3), math.radians(rng.uniform(*phi_range)),
                          psi_rad=rng.uniform(0, 2 * np.pi), roll_rad=rng.uniform(-0.5, 0.5))
            loc = localize(device.scan(T, rng), device.localization)
            if not loc.detected or loc.poor:
                missed += 1
                continue
            tip_err.append(np.linalg.norm(loc.tip_m - T[:3, 3]))
            axis_err.append(angle_between(loc.axis_m, T[:3, 2]))
        return np.array(tip_err), np.array(axis_err), missed

    tip, axis, missed = errors((60.0, 85.0), 10)
    assert np.sqrt(np.mean(tip**2)) <= 20e-6 and np.sqrt(np.mean(axis**2)) <= math.radians(0.05)
    tip_low, axis_low, missed_low = errors((15.0, 30.0), 10)
    # Near the lens axis: sparse clouds, more scans lost, larger errors in those kept.
    worse = missed_low > missed or (tip_low.size and np.sqrt(np.mean(tip_low**2)) > np.sqrt(np.mean(tip**2)))
    assert worse


def test_localize_cli(tmp_path, capsys):
    from calib.oct import LocalizationOptions
    from sim.devices.oct_tool import TIPS

    device = OCTDevice()
    T = tool_pose(np.array(device.settings.center_m), math.radians(70.0))
    vol = device.scan(T, np.random.default_rng(0))
    path = tmp_path / "scan.npz"
    save_volume(path, vol)
    assert main(["localize", str(path), "--png", str(tmp_path / "b.png"), "--json", str(tmp_path / "l.json"),
                 "--tip-model", "hemisphere"]) == 0
    out = capsys.readouterr().out
    assert "tip [" in out and (tmp_path / "b.png").stat().st_size > 1000
    assert f"wrote {tmp_path / 'l.json'}" in out  # --json says where it wrote
    loc = json.loads((tmp_path / "l.json").read_text())
    assert np.linalg.norm(np.array(loc["tip_m"]) - T[:3, 3]) < 20e-6
    # `simulate --keep-volumes` localizes each scan with its tool's cap length and radius; the CLI
    # had no way to say them, so a kept scan landed 0.19-1.2 um off its CSV row (the OCT audit).
    tip = TIPS[device.tool]
    row = localize(vol, device.localization)
    assert np.array(loc["tip_m"]).tolist() != row.tip_m.tolist()  # without them: a hemisphere of the fitted radius
    assert main(["localize", str(path), "--tip-model", "hemisphere", "--json", str(tmp_path / "k.json"),
                 "--cap-length", repr(tip.cap_length_m), "--tool-radius", repr(tip.radius_m)]) == 0
    again = json.loads((tmp_path / "k.json").read_text())
    assert again["tip_m"] == row.tip_m.tolist() and again["axis_m"] == row.axis_m.tolist()
    assert (again["tip_model"], again["cap_length_m"], again["tool_radius_m"]) == ("hemisphere", tip.cap_length_m,
                                                                                  tip.radius_m)
    assert (loc["tip_model"], loc["cap_length_m"], loc["tool_radius_m"]) == ("hemisphere", None, None)
    capsys.readouterr()
    assert main(["localize", str(path), "--cap-length", "0.00045"]) == 2
    assert "--cap-length: only with --tip-model hemisphere" in capsys.readouterr().err
    for option, value in (("--cap-length", "0.45"), ("--cap-length", "1e-9"), ("--tool-radius", "0.45")):
        assert main(["localize", str(path), "--tip-model", "hemisphere", option, value]) == 2  # mm as m, a nanometre
        err = capsys.readouterr().err
        assert f"{option} {float(value):g}: expected a length in metres between the scan's voxel (" in err, err
    assert LocalizationOptions().radius_tolerance_m == 25e-6  # what --tool-radius's help and README say
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert main(["localize", str(tmp_path / "bad.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.npz" in err[0]


def test_tip_model_needs_the_oct():
    with pytest.raises(CalibError, match="--tip-model is for --cmm oct"):
        SimulateOptions("iriss", tip_model="thesis")


def test_localize_png_to_standard_output_is_refused(tmp_path, capsys, monkeypatch):
    """--png - wrote a file named '-' in the working folder (while --png - --json - was refused as one file)."""
    monkeypatch.chdir(tmp_path)
    assert main(["localize", str(tmp_path / "scan.npz"), "--png", "-"]) == 2
    err = capsys.readouterr().err
    assert "--png: expected a file path" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "-").exists()


def test_the_png_draws_the_surface_the_localization_used(tmp_path):
    """With a fixed-pattern line corrected (bright depth rows), the picture's own surface pass ran on
    the raw volume, found nothing above its raised threshold and drew no surface point."""
    import cv2

    from calib.oct import OCTVolume

    device = OCTDevice()
    T = tool_pose(np.array(device.settings.center_m), math.radians(70.0))
    vol = device.scan(T, np.random.default_rng(0))
    data = vol.volume.astype(np.int16)
    data[:, :, :3] += 120  # a fixed-pattern artefact: the same bright depth rows in every A-line
    vol = OCTVolume(np.clip(data, 0, 255).astype(np.uint8), vol.spacing_m, vol.origin_m, vol.axes)
    save_volume(tmp_path / "scan.npz", vol)
    assert main(["localize", str(tmp_path / "scan.npz"), "--png", str(tmp_path / "b.png"),
                 "--json", str(tmp_path / "l.json")]) == 0
    loc = json.loads((tmp_path / "l.json").read_text())
    assert loc["n_fixed_pattern_rows"] >= 3
    img = cv2.imread(str(tmp_path / "b.png"))
    assert np.all(img == [0, 200, 0], axis=-1).sum() > 50  # the tool's surface points, green
