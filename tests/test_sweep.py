"""fkcal sweep: the regression baseline, resuming a killed sweep, and the same bytes from Dask."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

import sim.studies.sweep as sweep
from calib.io import json_text
from sim.studies.regression import BASELINE, BASELINE_OPTIONS, regressions
from sim.studies.sweep import SweepOptions, read_results, run_sweep, summarize


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline")
    summary = run_sweep(BASELINE_OPTIONS, out)
    return out, summary


def test_the_committed_baseline_holds(baseline_run):
    """Rerun the committed baseline sweep; fails when a design's median leaves its band or a
    significant paired comparison changes sign. To record an intended change, run the
    command in the file's "update" key (fkcal sweep ... --update-baseline) and commit it."""
    _, summary = baseline_run
    baseline = json.loads(BASELINE.read_text())
    assert baseline["options"] == summary["options"], "the baseline was made with other options"
    assert regressions(summary, baseline) == []
    # The baseline's finding itself: the D-optimal design beats random at small N. Pooled over
    # N = 6 and 10 it wins 11 of the 16 (seed, N) pairs, median ratios 0.89 at both: a design
    # without gain (wins ~ binomial(16, 1/2)) passes ">= 11" with probability 0.105. These 8 seeds
    # no longer show the gain at 5 %: they won 14 of 16 while the re-analysis at the estimate freed
    # parameters on noise, which hurt the 6-point random calibrations most (seed 0: 215 -> 130 um
    # once fixed); over 32 seeds at N = 6 it is clear (median ratio 0.73, 26 of 28 pairs of converged
    # calibrations better, Wilcoxon p 2.5e-7, README). Not an 8-seed median ratio alone: over 8-seed
    # subsets of a 32-seed sweep that median is >= 0.9 in about a fifth of them.
    paired = summary["paired"]["d-optimal"]
    assert paired["6"]["wins"] + paired["10"]["wins"] >= 11, paired
    assert paired["6"]["median_ratio"] < 1.0 and paired["10"]["median_ratio"] < 1.0, paired
    assert paired["6"]["n_pairs"] + paired["10"]["n_pairs"] == 16


def test_a_worse_design_fails_the_baseline(baseline_run, monkeypatch):
    """Substitute a design that repeats one pose: the check must catch it."""
    out, summary = baseline_run
    real_sequence = sweep._sequence

    def one_pose(options, seed, design, cell, robot, prior_options):
        seq = real_sequence(options, seed, "random", cell, robot, prior_options)
        q = np.repeat(np.array(seq.q[:1]), max(options.ns), axis=0)
        return cell.measure_poses(design, q, np.zeros(len(q), dtype=int))

    monkeypatch.setattr(sweep, "_sequence", one_pose)
    bad_rows = []
    for seed in range(BASELINE_OPTIONS.seeds):
        bad_rows += sweep.run_task(BASELINE_OPTIONS, seed, "d-optimal", BASELINE_OPTIONS.ns)
    rows = [r for r in read_results(out / "results.csv") if r["design"] == "random"] + bad_rows
    problems = regressions(summarize(rows, BASELINE_OPTIONS), json.loads(BASELINE.read_text()))
    assert any(p.startswith("d-optimal") for p in problems), problems


def _without_time(text: str) -> list[list[str]]:
    """The rows without the wall-clock time_s column (the one column no rerun can reproduce)."""
    k = sweep.COLUMNS.index("time_s")
    return [line.split(",")[:k] + line.split(",")[k + 1:] for line in text.splitlines()]


SMALL = SweepOptions(designs=("random", "d-optimal"), ns=(6, 10), seeds=2, unmodeled="none", n_validation=10,
                     workers=1)


@pytest.fixture(scope="module")
def small_pool_run(tmp_path_factory):
    """SMALL on the local process pool: the reference of the Dask test and the finished
    sweep the resume test kills (one run for both)."""
    out = tmp_path_factory.mktemp("small_pool")
    run_sweep(replace(SMALL, workers=2), out)
    return out


def test_a_killed_sweep_resumes_and_a_finished_one_computes_nothing(small_pool_run, tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    shutil.copytree(small_pool_run, out)  # a finished sweep (the workers count is not a fixed setting)
    full = (out / "results.csv").read_text()
    lines = full.splitlines(keepends=True)
    assert len(lines) == 1 + 2 * 2 * 2
    # Killed while a task's rows were being appended: the last rows lost, one line torn.
    (out / "results.csv").write_text("".join(lines[:-3]) + lines[-3][:17])
    run_sweep(SMALL, out)
    resumed = (out / "results.csv").read_text()
    assert _without_time(resumed) == _without_time(full)  # no duplicate, no missing row
    assert resumed.splitlines()[:-3] == full.splitlines()[:-3]  # the finished rows untouched
    monkeypatch.setattr(sweep, "run_task", lambda *a: pytest.fail("a finished sweep must not compute"))
    run_sweep(SMALL, out)
    assert (out / "results.csv").read_text() == resumed
    # Other fixed settings into the same folder are refused, not mixed.
    with pytest.raises(sweep.SweepError, match="holds a sweep with settings"):
        run_sweep(replace(SMALL, unmodeled="default"), out)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, timeout_s: float = 30.0) -> None:
    """Until the scheduler listens (instead of a fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    pytest.fail(f"no Dask scheduler on port {port} after {timeout_s} s")


def test_dask_cluster_gives_the_same_results_as_the_process_pool(small_pool_run, tmp_path):
    pytest.importorskip("distributed")
    local = small_pool_run
    port = _free_port()
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    procs = [subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait_for_port(port)
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}",
                                       "--nworkers", "2", "--nthreads", "1", "--no-dashboard"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path))
        remote = tmp_path / "dask"
        run_sweep(replace(SMALL, scheduler=f"tcp://127.0.0.1:{port}"), remote)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    assert _without_time((remote / "results.csv").read_text()) == _without_time((local / "results.csv").read_text())


def test_summary_and_report(baseline_run):
    out, summary = baseline_run
    doc = json.loads((out / "summary.json").read_text())
    assert doc["format"] == "fkcal.sweep/1"
    for key in ("statistics", "paired", "options", "device_note"):
        assert key in doc
    stats = doc["statistics"]["random"]["6"]["weighted_error_m"]
    assert stats["q1"] <= stats["median"] <= stats["q3"] and stats["n"] == BASELINE_OPTIONS.seeds
    assert "crossover_n" in doc["paired"]["d-optimal"]
    html = (out / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and "data:image/png;base64," in html
    assert json_text("x", {}) and shutil.which  # imported helpers exist


def test_bad_options_are_named():
    with pytest.raises(sweep.SweepError, match="--design: unknown method 'best'"):
        SweepOptions(designs=("best",))
    with pytest.raises(sweep.SweepError, match="scene 'ar607' is not supported"):
        SweepOptions(scene="ar607")
    with pytest.raises(sweep.SweepError, match="--n: expected whole numbers >= 1"):
        SweepOptions(ns=(0, 6))
    with pytest.raises(sweep.SweepError, match="d-optimal-held: only with --calibration partial"):
        SweepOptions(designs=("random", "d-optimal-held"))
    from fkcal.cli.sweep import DESIGNS
    from sim.studies.simulate import UNMODELED

    assert DESIGNS == sweep.DESIGNS and UNMODELED == sweep.UNMODELED


def test_a_sweep_folder_is_its_own_and_its_rows_count_once(small_pool_run, tmp_path, monkeypatch):
    """The simulation-bench audit: two sweeps at once on one folder duplicated every row and
    the statistics counted them (n_pairs 4 of 2 seeds); a folder without sweep.json (or any
    other folder, a scenario's) was written into with the new settings; an unknown design in
    results.csv was an internal error."""
    import fcntl

    monkeypatch.setattr(sweep, "run_task", lambda *a: pytest.fail("nothing to compute here"))
    reference = run_sweep(SMALL, _copy(small_pool_run, tmp_path / "ref"))
    doubled = _copy(small_pool_run, tmp_path / "doubled")
    lines = (doubled / "results.csv").read_text().splitlines(keepends=True)
    (doubled / "results.csv").write_text("".join(lines + lines[1:]))  # a second run appended the same rows
    summary = run_sweep(SMALL, doubled)
    assert summary["n_rows"] == reference["n_rows"] == 8
    assert summary["paired"] == reference["paired"]
    locked = _copy(small_pool_run, tmp_path / "locked")
    with open(locked / ".lock", "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # another sweep runs there
        with pytest.raises(sweep.SweepError, match="another fkcal sweep is writing this folder"):
            run_sweep(SMALL, locked)
    bad = _copy(small_pool_run, tmp_path / "bad")
    with open(bad / "results.csv", "a") as fh:
        fh.write("0,foo" + lines[1][lines[1].index(",", 2):])
    with pytest.raises(sweep.SweepError, match=r"results\.csv, row 10: not a sweep result"):
        run_sweep(SMALL, bad)
    orphan = _copy(small_pool_run, tmp_path / "orphan")
    (orphan / "sweep.json").unlink()
    with pytest.raises(sweep.SweepError, match="not a sweep folder"):
        run_sweep(replace(SMALL, n_validation=30), orphan)
    other = tmp_path / "scenario"
    other.mkdir()
    (other / "summary.json").write_text('{"format": "fkcal.summary/1"}')
    with pytest.raises(sweep.SweepError, match="not a sweep folder"):
        run_sweep(SMALL, other)
    assert sorted(p.name for p in other.iterdir()) == ["summary.json"]


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_a_sweep_refused_for_too_few_points_binds_nothing_and_n_is_ascending(tmp_path, monkeypatch):
    """--n 2 (below the d-optimal design's N_min) ran the random task first, bound the folder to
    n_max 2, then failed: the corrected --n 6 was refused. --n 20,10,6 gave another crossover_n
    than 6,10,20 (the statistics read N ascending)."""
    assert SweepOptions(ns=(20, 10, 6)).ns == (6, 10, 20)
    order = []
    real = sweep.run_task

    def spy(options, seed, design, ns):
        order.append(design)
        return real(options, seed, design, ns)

    monkeypatch.setattr(sweep, "run_task", spy)
    out = tmp_path / "s"
    with pytest.raises(sweep.SweepError, match="max\\(N\\) = 2 is too few for the d-optimal design"):
        run_sweep(SweepOptions(designs=("random", "d-optimal"), ns=(2,), seeds=1, n_validation=10, workers=1), out)
    assert order == ["d-optimal"]  # the design first: no random rows spent on a sweep that fails
    order.clear()
    assert not out.exists()  # not bound, no rows: the folder it made is gone (its .lock was left: audit W)
    out.mkdir()
    with pytest.raises(sweep.SweepError, match="too few"):  # a folder that was there stays, empty
        run_sweep(SweepOptions(designs=("d-optimal",), ns=(2,), seeds=1, n_validation=10, workers=1), out)
    assert sorted(p.name for p in out.iterdir()) == [".lock"]
    order.clear()
    monkeypatch.setattr(sweep, "run_task", lambda options, seed, design, ns: [])  # the corrected run is accepted
    run_sweep(SweepOptions(designs=("random", "d-optimal"), ns=(6,), seeds=1, n_validation=10, workers=1), out)
    assert json.loads((out / "sweep.json").read_text())["settings"]["n_max"] == 6


def test_a_sweep_refused_for_too_few_points_binds_nothing_whichever_task_finishes_first(tmp_path, monkeypatch):
    """With two workers the random task finished before the design's, its row bound the folder to
    n_max 3, and the corrected --n 6 was refused ("designs first" orders the submission only:
    audit G). The tasks are run here in the order a pool may finish them, random first."""
    def random_first(options, tasks):
        for t in sorted(tasks, key=lambda t: t[1] != "random"):
            yield sweep.run_task(options, *t)

    monkeypatch.setattr(sweep, "_execute", random_first)
    out = tmp_path / "s"
    with pytest.raises(sweep.SweepError, match="max\\(N\\) = 3 is too few for the d-optimal design"):
        run_sweep(SweepOptions(designs=("random", "d-optimal"), ns=(3,), seeds=1, n_validation=10, workers=2), out)
    assert not (out / "sweep.json").exists() and not (out / "results.csv").exists()
    monkeypatch.setattr(sweep, "_execute", lambda options, tasks: iter([]))  # the corrected run is accepted
    run_sweep(SweepOptions(designs=("random", "d-optimal"), ns=(6,), seeds=1, n_validation=10, workers=2), out)
    assert json.loads((out / "sweep.json").read_text())["settings"]["n_max"] == 6


def test_an_in_process_sweep_refused_says_one_line(tmp_path, capsys):
    """--workers 1: the task's world printed its phase lines ("registration: 8/8 poses", ...) before
    the one-line error (audit G); a sweep's workers were already quiet."""
    from fkcal.cli import main

    assert main(["sweep", "iriss", "--out", str(tmp_path / "s"), "--n", "3", "--seeds", "1", "--workers", "1",
                 "--n-validation", "10"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "max(N) = 3 is too few" in err[0]


def test_a_worker_dying_in_a_first_run_keeps_the_finished_rows(tmp_path, monkeypatch):
    """A first run whose worker died (the OOM killer) printed "the finished rows are kept: rerun the
    same command to resume" and deleted results.csv and sweep.json (the rollback for bad input took
    the worker's death for one: the bench audit of 2026-12-24)."""
    nan = float("nan")

    def row(seed, design, n):
        return {"seed": seed, "design": design, "n": n, "n_measured": n, **dict.fromkeys(sweep.COLUMNS[4:10], nan),
                "iterations": 3, "converged": True, "time_s": 0.0}

    def dies_after_one(options, tasks):
        seed, design, ns = tasks[0]
        yield [row(seed, design, n) for n in ns]
        raise sweep.SweepError("a sweep worker process died (killed, or out of memory?); the finished rows are kept: "
                               "rerun the same command to resume")

    monkeypatch.setattr(sweep, "_execute", dies_after_one)
    out = tmp_path / "s"
    options = SweepOptions(designs=("random",), ns=(6, 10), seeds=2, n_validation=10, workers=2)
    with pytest.raises(sweep.SweepError, match="the finished rows are kept"):
        run_sweep(options, out)
    kept = read_results(out / "results.csv")
    assert [(r["seed"], r["design"], r["n"]) for r in kept] == [(0, "random", 6), (0, "random", 10)]
    assert json.loads((out / "sweep.json").read_text())["settings"] == options.fixed_settings
    resumed = []
    monkeypatch.setattr(sweep, "_execute", lambda options, tasks: (resumed.extend(tasks), iter([]))[1])
    run_sweep(options, out)
    assert resumed == [(1, "random", (6, 10))]  # only the rows the death lost


def test_a_sweep_is_bound_to_its_world_and_says_which_it_was(tmp_path, monkeypatch):
    """A resume with --scenes on a copy whose device noise was doubled was accepted and pooled its rows
    with the installed world's; sweep.json did not record the world, and the summary's device note
    said "15 um, 0.035 deg" whatever the world's noise (the bench audit of 2026-12-24)."""
    from scenes import SCENES_ENV, scene_digest, scenes_dir

    monkeypatch.setattr(sweep, "_execute", lambda options, tasks: iter([]))
    options = SweepOptions(designs=("random",), ns=(6,), seeds=1, n_validation=10, workers=1)
    out = tmp_path / "s"
    first = run_sweep(options, out)
    assert first["scene_edited"] is False and first["world_sha256"] == scene_digest("iriss")
    assert ("15 um per axis, 0.035 deg per axis component (the sigma_p, sigma_z of the thesis' noise model, 7.1.3, "
            "which takes 7.1.1's rms precision figures as per-axis sigmas; a 3D rms of 26 um and an angular rms of "
            "0.049 deg)") in first["device_note"]  # oct-precision's figures are rms: the report audit
    copy = tmp_path / "noisy"
    shutil.copytree(scenes_dir() / "iriss", copy / "iriss")
    world = copy / "iriss" / "world.toml"
    world.write_text(world.read_text().replace("sigma_p = 1.5e-5 ", "sigma_p = 3.0e-5 ", 1))
    monkeypatch.setenv(SCENES_ENV, str(copy))
    with pytest.raises(sweep.SweepError, match="they differ in world_sha256"):
        run_sweep(replace(options, seeds=2), out)
    edited = run_sweep(options, tmp_path / "e")
    assert edited["scene_edited"] is True and "30 um" in edited["device_note"] and "not the thesis'" in \
        edited["device_note"]
    assert "**Edited scene**" in (tmp_path / "e" / "report.md").read_text()
    # A folder bound before the world was recorded resumes on the installed scene, and only there.
    settings = json.loads((out / "sweep.json").read_text())
    del settings["settings"]["world_sha256"]
    (out / "sweep.json").write_text(json.dumps(settings))
    with pytest.raises(sweep.SweepError, match="world_sha256"):
        run_sweep(options, out)
    monkeypatch.delenv(SCENES_ENV)
    run_sweep(options, out)


def test_a_sweep_worker_leaves_when_the_sweep_process_is_gone():
    """After a SIGKILL of the sweep process its spawn workers waited on its queue for ever (the bench
    audit of 2026-12-24); their initializer now watches the parent."""
    code = ("import os, time\nfrom sim.studies.sweep import _worker_start\n"
            "_worker_start(os.getppid() + 10**6)\ntime.sleep(30)\n")  # a parent that is not ours: gone
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], timeout=25, capture_output=True, text=True)
    assert done.returncode == 1 and done.stderr == "" and time.monotonic() - start < 20, done.stderr


def _row(seed: int, design: str, e_w: float, converged: bool = True, n_measured: int = 6, iterations: int = 9):
    row = dict.fromkeys(sweep.COLUMNS, 0.0) | {"seed": seed, "design": design, "n": 6, "n_measured": n_measured,
                                                 "iterations": iterations, "converged": converged}
    for m in sweep.METRICS:
        row[m] = e_w
    return row


def test_calibrations_that_did_not_converge_are_left_out_of_the_statistics_and_named():
    """A row at the iteration limit went into the medians and the paired test unsaid (the report
    audit: seed 2 random N = 6, 200 iterations, 131 um, in "3/3 seeds better"); it is left out of
    both, and summary.json, the report and stdout name it with why."""
    options = SweepOptions(designs=("random", "d-optimal"), ns=(6,), seeds=4, cmm="oct")
    rows = [_row(0, "random", 30e-6), _row(1, "random", 40e-6), _row(2, "random", 131e-6, converged=False,
                                                                        iterations=200),
            _row(3, "random", float("nan"), converged=False, n_measured=5, iterations=0),
            _row(0, "d-optimal", 20e-6), _row(1, "d-optimal", 50e-6), _row(2, "d-optimal", 25e-6),
            _row(3, "d-optimal", float("nan"), converged=False, iterations=0)]
    s = summarize(rows, options)
    st = s["statistics"]["random"]["6"]["weighted_error_m"]
    assert st["n"] == 2 and st["median"] == pytest.approx(35e-6)  # 40 um with the unconverged 131 um
    assert s["statistics"]["random"]["6"]["converged"] == 2 and s["statistics"]["random"]["6"]["seeds"] == 4
    p = s["paired"]["d-optimal"]["6"]
    assert p["n_pairs"] == 2 and p["wins"] == 1  # seed 2's pair is gone with its random row
    assert s["left_out"] == [
        {"seed": 2, "design": "random", "n": 6, "reason": "the calibration did not converge (200 iterations)"},
        {"seed": 3, "design": "random", "n": 6, "reason": "the device measured 5 of the 6 designed poses"},
        {"seed": 3, "design": "d-optimal", "n": 6, "reason": "the calibration failed"}]
    text = sweep.sweep_markdown(s, dict.fromkeys(sweep.FIGURES, "f.png"))
    assert "Left out of the medians and the paired tests: 3 of 8 calibrations (seed 2 random N = 6: the " \
           "calibration did not converge (200 iterations);" in text
    assert "Left out" not in sweep.sweep_markdown(summarize(rows[:2] + rows[4:6], options),
                                                  dict.fromkeys(sweep.FIGURES, "f.png"))


def test_the_error_figures_label_their_axes_in_the_plotted_unit():
    """The y labels read "weighted error m [um]" and "validation direction rms rad [deg]"."""
    assert [sweep.axis_label(m, u) for m, _, u in sweep.FIGURES.values()] == [
        "weighted error [um]", "validation position rms [um]", "validation direction rms [deg]",
        "true position rms [um]"]
