"""Output folders of the bench's commands (the simulation-bench audit of 2026-12-24): what
--force may replace, and the names that are no folder."""

from __future__ import annotations

import pytest

from fkcal.cli import main


def _simulate(out, *extra):
    return main(["simulate", "iriss", "--out", str(out), "--seed", "0", *extra])


def test_force_replaces_only_a_folder_fkcal_wrote(tmp_path, capsys):
    """--force replaced any folder: a copy of an installed scene (its world.toml, design.toml,
    README) was deleted, rc 0."""
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "world.toml").write_text("format = 1\n")
    assert _simulate(scene, "--force") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a folder fkcal wrote (no manifest.json or summary.json)" in err[0], err
    assert (scene / "world.toml").read_text() == "format = 1\n"


def test_force_never_deletes_an_input_inside_the_folder(tmp_path, capsys):
    """`simulate --poses out/poses.csv --out out --force` deleted poses.csv with the folder."""
    out = tmp_path / "out"
    assert _simulate(out) == 0
    poses = out / "poses.csv"
    poses.write_text("q1,q2,q3,q4\n0,0,0.01,0\n")
    capsys.readouterr()
    assert _simulate(out, "--force", "--poses", str(poses)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"holds the input {poses}, which --force would delete" in err[0], err
    assert poses.exists() and (out / "manifest.json").exists()


@pytest.mark.parametrize("name", ["", "-", ".", "sub/.."])
def test_a_name_that_is_no_new_folder_is_refused_before_the_work(tmp_path, monkeypatch, capsys, name):
    """'.', '' and 'x/..' ran the whole simulation and then failed ("Device or resource busy"),
    leaving a '..<random>.old' folder; '-' made a folder named '-'."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    assert main(["simulate", "iriss", "--out", name, "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fkcal: error: --out {name if name in ('.', 'sub/..') else repr(name)}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub"]


def test_oct_precision_checks_its_json_before_the_scans(tmp_path, monkeypatch, capsys):
    """`--json /tmp` ran every scan, then failed with "/tmp: Is a directory"; `--json ''` was ignored."""
    import sim.studies.precision as precision

    monkeypatch.setattr(precision, "precision_test", lambda **kw: pytest.fail("scanned before checking --json"))
    for bad, words in ((str(tmp_path), "is a folder; --json expects a file name"), ("", "--json '': expected")):
        assert main(["oct-precision", "--n", "2", "--json", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err


def test_update_baseline_records_only_the_baseline_sweep(tmp_path, monkeypatch, capsys):
    """It wrote tests/regression/iriss_full.json from whatever sweep it ran."""
    import sim.studies.sweep as sweep

    monkeypatch.setattr(sweep, "run_sweep", lambda *a, **k: pytest.fail("ran before checking"))
    assert main(["sweep", "iriss", "--out", str(tmp_path / "s"), "--seeds", "2", "--update-baseline"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--update-baseline: the baseline is one sweep" in err[0] and "differs in" in err[0]


@pytest.mark.parametrize("argv, words", [
    (["sweep", "iriss", "--out", "X", "--seeds", "1000000000"], "--seeds: 1000000000 seeds is not a plausible run"),
    (["sweep", "iriss", "--out", "X", "--n", "6,100000"], "--n: 100000 calibration points is not a plausible run"),
    (["sweep", "iriss", "--out", "X", "--n-validation", "1000000000"], "not a plausible run; at most 10000"),
    (["oct-precision", "--n", "100000000000"], "--n: expected 2 to 10,000 scans"),
    (["bench", "--repeats", "100000000"], "--repeats: 100000000 repeats is not a plausible run"),
    # the file-contracts audit: these ran on (design --n 1e20 and compensate --starts 1e20 still at 60 s)
    (["design", "--robot", "r.toml", "--constraints", "d.toml", "--out", "p.csv", "--n", "99999999999999999999"],
     "--n: 99999999999999999999 poses is not a plausible run; at most 10000"),
    (["compensate", "--model", "m.toml", "--nominal", "n.toml", "--targets", "t.csv", "--out", "j.csv",
      "--starts", "99999999999999999999"], "--starts: 99999999999999999999 starts is not a plausible run"),
    (["scenario", "iriss", "--out", "X", "--sweep-seeds", "99999999999999999999"], "seeds is not a plausible run"),
    (["scenario", "iriss", "--out", "X", "--workers", "99999999999999999999"], "workers is not a plausible run"),
    (["sweep", "iriss", "--out", "X", "--workers", "99999999999999999999"], "workers is not a plausible run"),
])
def test_absurd_run_sizes_are_refused(tmp_path, monkeypatch, capsys, argv, words):
    """1e9 seeds took 1.4 GB and no output after 20 s; --n-validation 1e9, oct-precision --n 1e11
    and bench --repeats 1e8 ran on (the simulation-bench audit)."""
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)  # a value the command checks
    except SystemExit as stop:  # an option type argparse checks
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err
    assert words in err, err


def test_the_disk_estimate_follows_the_folder_check(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert main(["simulate", "iriss", "--cmm", "oct", "--keep-volumes", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--keep-volumes: at least" not in err and "the folder is not empty" in err


def test_a_dead_worker_is_a_clear_error(monkeypatch):
    """A worker killed (the OOM killer) was an internal error, BrokenProcessPool, exit 1."""
    import concurrent.futures
    from concurrent.futures.process import BrokenProcessPool

    import sim.studies.sweep as sweep

    def broken(futures):
        raise BrokenProcessPool("a child process terminated abruptly")
        yield  # a generator, as as_completed

    monkeypatch.setattr(concurrent.futures, "as_completed", broken)
    options = sweep.SweepOptions(designs=("random",), ns=(6,), seeds=2, n_validation=5, workers=2)
    with pytest.raises(sweep.SweepError, match="a sweep worker process died"):
        list(sweep._execute(options, [(0, "random", (6,)), (1, "random", (6,))]))


@pytest.mark.parametrize("option", ["--sweep-seeds", "--workers"])
def test_scenario_ar607_refuses_the_iriss_sweep_options(tmp_path, capsys, option):
    """They were ignored silently (while --cmm was refused)."""
    assert main(["scenario", "ar607", "--quick", "--out", str(tmp_path / "s"), option, "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{option}: scenario ar607 runs no sweep" in err[0], err
    assert not (tmp_path / "s").exists()


def test_oct_precision_json_has_every_figure_when_nothing_is_detected():
    """--phi-deg 0 (the tool along the lens axis) detects nothing: the figures the README lists
    were missing from the JSON (the OCT audit); they are null now, with n = 0."""
    import numpy as np

    from sim.studies.precision import _scatter

    T = np.eye(4)
    found = [(np.array([0.0, 0.0, 1e-5 * k]), np.array([0.0, 0.0, 1.0])) for k in range(3)]
    some, none = _scatter(found, T, 3, 30.0), _scatter([], T, 3, 30.0)
    assert set(none) == set(some)
    assert none["n"] == 0 and all(none[k] is None for k in set(some) - {"n", "n_scans", "phi_deg"})
