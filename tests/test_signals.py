"""Signals and output safety: SIGTERM takes Ctrl-C's way out (exit 143, no temporary file or staging
folder left), a set whose new folder is in place is not interrupted while the old one is removed, and
outputs that cannot be written are refused before any work, naming the option (the output-safety
audit of 2026-12-24)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import sim.studies.output as output
from fkcal.cli import main
from fkcal.cli.common import UsageError, check_outputs
from sim.studies.output import OutputError, check_folder_path, staged_folder

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def ctrl_c_raises():
    """SIGINT as a terminal's Python has it (KeyboardInterrupt), whatever the test runner set (pytest-xdist's
    workers ignore it); restored afterwards."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def test_sigterm_is_the_terminated_exit_and_the_handler_is_restored(monkeypatch, capsys):
    import fkcal.cli as cli

    def terminated():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises in here
        pytest.fail("SIGTERM did not interrupt")

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(cli, "build_parser", terminated)
    assert main(["--help"]) == 143
    assert capsys.readouterr().err == "fkcal: terminated\n"
    assert signal.getsignal(signal.SIGTERM) is before


def test_sigterm_during_simulate_leaves_no_staging_folder(tmp_path):
    """`timeout -s TERM 2 fkcal simulate ar607 --out Y` exited 143 silently and left `.Y.<rand>.partial`."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "fkcal", "simulate", "iriss", "--out", "Y"], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".Y.*.partial")):  # the work has begun
        assert proc.poll() is None and time.monotonic() < deadline, "simulate ended before its staging folder"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "fkcal: terminated"
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_ctrl_c_while_the_old_folder_is_removed_does_not_interrupt_a_finished_set(tmp_path, monkeypatch,
                                                                                       ctrl_c_raises):
    """Ctrl-C while --force removed the old folder said "interrupted" (exit 130) of a run whose new folder
    was in place, and left a half-deleted `.OUT.<rand>.old`."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text("{}")
    real_rmtree = output.shutil.rmtree

    def interrupted_rmtree(path, *args, **kwargs):
        if str(path).endswith(".old"):
            os.kill(os.getpid(), signal.SIGINT)  # ignored while the set is put in place
            time.sleep(0.2)
        return real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(output.shutil, "rmtree", interrupted_rmtree)
    with staged_folder(out, force=True) as stage:
        (stage / "manifest.json").write_text('{"new": 1}')
    assert (out / "manifest.json").read_text() == '{"new": 1}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_folder_that_cannot_be_made_names_the_output_not_the_staging_folder():
    with pytest.raises(OutputError, match=r"^--out /proc/fkcal-x: cannot create a folder in /proc \("):
        with staged_folder("/proc/fkcal-x"):
            pytest.fail("no staging folder can exist under /proc")


def test_outputs_under_a_dangling_link_or_naming_a_folder_are_refused_before_any_work(tmp_path, monkeypatch):
    """`--out dl/result.json` with dl a link to nothing passed the check, ran the whole calibration, then
    failed with "File exists"; `--out out/` wrote a plain file named out."""
    monkeypatch.chdir(tmp_path)
    os.symlink("missing_dir", "dl")
    with pytest.raises(UsageError, match=r"^--out dl/result.json: dl is a symbolic link to missing_dir, which does "
                                         r"not exist$"):
        check_outputs({"--out": "dl/result.json"}, [])
    with pytest.raises(OutputError, match=r"^--out dl/x: dl is a symbolic link to missing_dir, which does not exist"):
        check_folder_path("dl/x")
    with pytest.raises(UsageError, match=r"^--json rep/: names a folder \(a trailing / or \.\); --json expects a file "
                                         r"name"):
        check_outputs({"--json": "rep/"}, [])
    with pytest.raises(UsageError, match=r"^--out ndA/\.: names a folder"):  # pathlib made it ndA: a plain file
        check_outputs({"--out": "ndA/."}, [])
    check_outputs({"--out": "new/result.json", "--json": "-"}, [])  # a folder to be made is fine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dl"]


def _child_sigint_handler(queue) -> None:
    queue.put(repr(signal.getsignal(signal.SIGINT)))


def test_sweep_workers_start_ignoring_ctrl_c_and_then_end_on_it_silently(ctrl_c_raises):
    """A Ctrl-C (to the whole process group) during the sweep workers' start-up printed 26-92 lines of
    tracebacks from multiprocessing's spawn bootstrap: they are spawned ignoring SIGINT, and their
    initializer makes SIGINT end them without a word."""
    import multiprocessing

    from sim.studies.output import signals_ignored

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    with signals_ignored(signal.SIGINT):
        child = ctx.Process(target=_child_sigint_handler, args=(queue,))
        child.start()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert queue.get(timeout=60) == repr(signal.SIG_IGN)
    child.join(60)
    code = ("import os, signal, time\nfrom sim.studies.sweep import _worker_start\n_worker_start(os.getppid())\n"
            "os.kill(os.getpid(), signal.SIGINT)\ntime.sleep(5)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == -signal.SIGINT and done.stderr == ""
