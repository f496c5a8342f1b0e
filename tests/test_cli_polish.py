"""Issue 15 item 5: progress a log can read, --keep-volumes' disk estimate, help defaults."""

from __future__ import annotations

import io
import re

import pytest

from fkcal.cli import main
from sim.studies.progress import LineProgress, progress
from sim.studies.simulate import SimulateOptions, simulate

LINE = re.compile(r"^(?P<desc>[\w ]+): (?P<n>\d+)/(?P<total>\d+) \w+(: .+)? \((?P<s>\d+\.\d) s\)$")


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_line_progress_writes_one_line_per_step_and_one_at_the_end():
    out = io.StringIO()
    with progress(3, "scenario ar607", "step", every_s=0.0, file=out) as steps:
        assert isinstance(steps, LineProgress)  # not a terminal: lines, not a bar
        for what in ("simulated", "analysed", "calibrated"):
            steps.update(what=what)
    lines = out.getvalue().splitlines()
    assert [LINE.match(x)["n"] for x in lines] == ["1", "2", "3"], lines
    assert lines[0].startswith("scenario ar607: 1/3 steps: simulated (")
    # Fine-grained counts: nothing in between (every_s large), always the completing line.
    out = io.StringIO()
    bar = progress(500, "validation", "pose", every_s=1e9, file=out)
    for _ in range(500):
        bar.update()
    bar.update()  # past the end: no second final line
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and LINE.match(lines[0]) and lines[0].startswith("validation: 500/500 poses ("), lines


def test_on_a_terminal_progress_is_a_tqdm_bar():
    out = _Tty()
    bar = progress(2, "calibration", "pose", file=out)
    assert not isinstance(bar, LineProgress)
    bar.update(what="one")
    bar.update()
    bar.close()
    assert "calibration" in out.getvalue() and "\r" in out.getvalue()  # redrawn in place


def test_simulate_in_a_log_prints_each_phase_with_its_time(tmp_path, capsys):
    simulate(SimulateOptions("ar607", seed=1, unmodeled="none"), tmp_path / "s",
             experiment_overrides={"n_registration": 3, "n_calibration_configs": 1, "n_validation_configs": 1})
    lines = capsys.readouterr().err.splitlines()
    phases = [LINE.match(x)["desc"] for x in lines if LINE.match(x)]
    assert phases == ["registration", "calibration", "validation"], lines
    assert lines[0].startswith("registration: 3/3 poses (")


def test_keep_volumes_states_the_disk_it_will_use_before_it_starts(tmp_path, capsys, monkeypatch):
    import sim.studies.simulate as sim_module
    from fkcal.cli.simulate import SCAN_BYTES_ON_DISK, keep_volumes_estimate

    n, size = keep_volumes_estimate(SimulateOptions("iriss", cmm="oct", keep_volumes=True))
    assert n == 8 + 60 + 60  # registration, calibration, validation scans of scenes/iriss/world.toml
    assert size == pytest.approx(n * SCAN_BYTES_ON_DISK)

    def stop(*args, **kwargs):
        raise KeyboardInterrupt  # the statement must come before any simulation

    monkeypatch.setattr(sim_module, "simulate", stop)
    assert main(["simulate", "iriss", "--cmm", "oct", "--keep-volumes", "--out", str(tmp_path / "v")]) == 130
    err = capsys.readouterr().err
    assert f"--keep-volumes: at least {n} scans of ~{SCAN_BYTES_ON_DISK / 1e6:.0f} MB each, " \
           f"~{size / 1e9:.1f} GB in {tmp_path / 'v'}/volumes/" in err, err
    assert err.index("--keep-volumes") < err.index("interrupted")


def test_readme_examples_never_simulate_into_a_folder_twice():
    """The README's examples run in order in one fresh directory: a second `simulate` or
    `scenario` into the same --out (non-empty, no --force) is exit 2 (the partial-calibration
    example reused runs/iriss-exchanged)."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    commands = " ".join(re.findall(r"```bash\n(.*?)```", text, re.S)).replace("\\\n", " ")
    folders = re.findall(r"fkcal (?:simulate|scenario) \w+ --out (\S+)(?![^\n]*--force)", commands)
    assert len(folders) >= 8, folders
    assert len(folders) == len(set(folders)), sorted(f for f in folders if folders.count(f) > 1)


def test_ctrl_c_while_the_parser_is_built_is_the_interrupted_exit(monkeypatch, capsys):
    """A Ctrl-C before a command runs (building the parser, importing its modules) printed a traceback."""
    import fkcal.cli as cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["--help"]) == 130
    assert capsys.readouterr().err == "fkcal: interrupted\n"
