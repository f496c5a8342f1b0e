"""Audit of ``fkcal localize`` (the volume file contract, docs/oct-volume-format.md) and of
``fkcal simulate`` / ``fkcal scenario``: inputs a user may give that once crashed.

Every bad input is exit 2 with one line on stderr; a volume the pipeline cannot use is a
reported non-detection, never a traceback.
"""

from __future__ import annotations

import json
import struct
import zipfile

import numpy as np
import pytest
from test_cli import assert_bad_input, run

from calib.oct import OCTVolume, VolumeError, load_volume, localize, save_volume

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


@pytest.mark.parametrize(
    "key, value",
    [("spacing_m", [1e300, 1e300, 1e300]), ("spacing_m", [25e-6, 25e-6, 1e7]), ("origin_m", [0.0, 1e12, 0.0])],
)
def test_an_implausible_spacing_or_origin_is_a_volume_error(tmp_path, capsys, key, value):
    # Spacing 1e200 m made the cloud's covariance overflow (LinAlgError, an internal
    # error); an origin of 1e12 m left the tool below float64's resolution.
    arrays = dict(volume=_noise_volume(), spacing_m=SPACING, origin_m=np.zeros(3), axes=np.array([1, 0, 2]))
    arrays[key] = np.array(value)
    path = tmp_path / "scan.npz"
    np.savez_compressed(path, **arrays)
    with pytest.raises(VolumeError, match=rf"{key} is not a plausible length.*\|x\| <= 1e\+06 m"):
        load_volume(path)
    assert_bad_input(*run(["localize", path], capsys)[::2], str(path), key)


@pytest.mark.parametrize("shape", [(0, 5, 5), (5, 0, 5), (5, 5, 0)])
def test_png_of_a_volume_without_samples_is_exit_2(tmp_path, capsys, shape):
    # localize reports "empty volume"; --png then failed in OpenCV (an internal error)
    path = tmp_path / "scan.npz"
    save_volume(path, OCTVolume(np.zeros(shape, np.uint8), SPACING, np.zeros(3)))
    png = tmp_path / "b.png"
    assert_bad_input(*run(["localize", path, "--png", png, "--json", tmp_path / "l.json"], capsys)[::2],
                     "--png", str(path), "no samples")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.npz"]


def test_simulate_json_files_start_with_their_format(tmp_path, capsys):
    # manifest.json and truth.json are written with sorted keys: "T_cmm_base" sorted
    # before "format", against the README's "every JSON starts with format"
    out = tmp_path / "sim"
    code, _, lines = run(["simulate", "iriss", "--out", out], capsys)
    assert code == 0, lines
    for name, kind in (("manifest.json", "manifest"), ("truth.json", "truth")):
        doc = json.loads((out / name).read_text())
        assert list(doc)[0] == "format" and doc["format"] == f"fkcal.{kind}/1"
        assert list(doc)[1:] == sorted(list(doc)[1:])  # still sorted after it


def test_poses_the_world_rejects_all_are_exit_2(tmp_path, capsys):
    # A calibration set of no poses was written as a 1-D q array: IndexError in the CSV
    # writer, an internal error after the whole run.
    poses = tmp_path / "poses.csv"
    poses.write_text("q1,q2,q3,q4,tool\n0.1,0.1,0.01,0,0\n")  # a pose in collision
    out = tmp_path / "sim"
    code, _, lines = run(["simulate", "iriss", "--poses", poses, "--out", out], capsys)
    assert code == 2 and lines, lines
    assert lines[-1].startswith(f"fkcal: error: --poses {poses}: none of its poses could be measured (collision: 1)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv"]  # no folder, no .partial


@pytest.mark.parametrize("command", [["simulate", "iriss"], ["scenario", "ar607", "--quick"]])
def test_out_under_a_file_names_the_file(tmp_path, capsys, command):
    # mkdir's "File exists" (simulate, scenario): the option and the cause were unnamed
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "afile" / "sub"
    assert_bad_input(*run([*command, "--out", out], capsys)[::2],
                     f"^fkcal: error: --out {out}: {tmp_path / 'afile'} is a file, not a folder$")


@pytest.mark.parametrize("option", ["--json", "--png"])
def test_localize_output_under_a_file_is_refused_before_any_work(tmp_path, capsys, option):
    # It localized, printed the result, then failed on writing ("Not a directory")
    path = tmp_path / "scan.npz"
    save_volume(path, OCTVolume(_noise_volume(), SPACING, np.zeros(3)))
    code, out, lines = run(["localize", path, option, path / "x"], capsys)
    assert_bad_input(code, lines, f"^fkcal: error: {option} {path / 'x'}: {path} is a file, not a folder$")
    assert out == ""


def test_a_folder_as_the_scan_says_so(tmp_path, capsys):
    # It said "no such file" of a folder that exists
    folder = tmp_path / "scan.npz"
    folder.mkdir()
    assert_bad_input(*run(["localize", folder], capsys)[::2], f"{folder}: is a folder; expected a volume .npz file")


def test_crb_of_a_nearly_dependent_but_identifiable_set_is_finite(rng, monkeypatch):
    # scenario ar607 --quick --seed 1: a set whose scaled Jacobian passes the nullity test
    # (smallest singular value 6e-9 of the largest, above TOL_SINGULAR) squared to a
    # numerically singular J^T J: np.linalg.inv raised LinAlgError there (an internal
    # error) and gives a negative CRB (and a sqrt warning) on this one.
    from conftest import random_robot
    from test_identifiability import make_model

    import calib.identifiability as ident

    model = make_model(random_robot(rng), rng, n=20)
    free = list(model.layout.names)[:6]
    J = rng.normal(size=(60, len(model.layout.names)))
    J[:, 1] = J[:, 0] + 5e-9 * np.linalg.norm(J[:, 0]) * rng.normal(size=60) / np.sqrt(60)
    monkeypatch.setattr(ident, "whitened_jacobian", lambda *a, **k: J)
    report = ident.analyze(model, np.zeros(len(model.layout.names)), free)
    assert report.dependent == () and set(report.scaled_crb) == set(free)
    assert all(np.isfinite(v) and v > 0 for v in report.scaled_crb.values())
    assert report.scaled_crb[free[0]] > 1e14  # the near dependency shows as a huge CRB


def _zip_with_patched_headers(path, flag: int = 0, method: int | None = None):
    """A volume zip (stored) whose members claim general-purpose ``flag`` bits and ``method``."""
    arrays = dict(volume=_noise_volume(), spacing_m=SPACING, origin_m=np.zeros(3), axes=np.array([1, 0, 2]))
    with zipfile.ZipFile(path, "w") as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w") as fh:
                np.lib.format.write_array(fh, value)
    data = bytearray(path.read_bytes())
    for magic, at in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):  # local headers, central directory
        k = data.find(magic)
        while k >= 0:
            data[k + at : k + at + 2] = struct.pack("<H", struct.unpack("<H", data[k + at : k + at + 2])[0] | flag)
            if method is not None:
                data[k + at + 2 : k + at + 4] = struct.pack("<H", method)
            k = data.find(magic, k + 4)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("flag, method, message", [(1, None, "encrypted"), (0, 9, "compression method")])
def test_an_encrypted_or_deflate64_npz_is_exit_2(tmp_path, capsys, flag, method, message):
    # zipfile's RuntimeError / NotImplementedError escaped as internal errors
    path = _zip_with_patched_headers(tmp_path / "scan.npz", flag, method)
    assert_bad_input(*run(["localize", path], capsys)[::2], f"{path}: cannot read the npz archive", message)
