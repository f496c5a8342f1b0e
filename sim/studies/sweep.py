"""``fkcal sweep``: optimal against random design over many seeds (thesis 7.1, 7.2; Figures
7.7-7.9, 7.14-7.16), as distributions with paired statistics, resumable and parallel.

One task is one (seed, design): a simulated world for the seed (the same world and the
same validation set for every design of that seed), the design's sequence of poses
(optimal: one point-by-point design of ``max(n)`` points; random: one random sequence),
measured in MuJoCo; then a calibration from each prefix of N points. Each (seed, design,
n) row is appended to ``results.csv`` as its task finishes, so a killed sweep resumes
where it stopped and a finished one returns at once; at the end the file is rewritten
sorted, so that any executor (process pool, Dask cluster) gives the same bytes.
"""

from __future__ import annotations

import csv
import io
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from calib.errors import CalibError
from calib.io import atomic_write_bytes, atomic_write_text, json_text
from scenes import scene_dir, scene_provenance
from sim.studies.iriss import PARTIAL_FREE, check_partial_robot
from sim.studies.output import check_folder_path, missing_folders, remove_empty_folders, signals_ignored

UNMODELED = ("default", "none", "thesis-like")  # sim.studies.simulate.UNMODELED (a test checks)
DESIGNS = ("random", "d-optimal", "a-optimal", "e-optimal", "pool-d", "d-optimal-held")
CRITERION = {"d-optimal": "D", "a-optimal": "A", "e-optimal": "E", "pool-d": "D", "d-optimal-held": "D"}
# d-optimal-held (partial calibration only): D on the freed parameters' total covariance, the full
# calibration's uncertainty of the held ones propagated (calib.design, held_prior; docs/design.md, 10).
CALIBRATIONS = ("full", "partial")
DEFAULT_N = (6, 8, 10, 15, 20, 30, 45, 60)
N_FULL_PRIOR = 60  # random points of the full calibration a partial one starts from
COLUMNS = (
    "seed", "design", "n", "n_measured", "validation_position_rms_m", "validation_direction_rms_rad",
    "weighted_error_m", "true_position_rms_m", "true_direction_rms_rad", "log_det", "iterations", "converged",
    "time_s",
)
METRICS = ("weighted_error_m", "validation_position_rms_m", "validation_direction_rms_rad", "true_position_rms_m",
           "true_direction_rms_rad")


class SweepError(CalibError):
    """Sweep options or an output folder that cannot be used."""


class SweepInputError(SweepError):
    """Bad input a task finds (max(N) below a design's N_min): the run's rows are undone."""


@dataclass(frozen=True)
class SweepOptions:
    """What a sweep runs (everything but ``designs``, ``ns``, ``seeds`` and ``workers`` is
    fixed for an output folder: a resumed sweep must not mix settings).

    Attributes:
        scene: "iriss" (the thesis' design studies are chapter 7's).
        designs: Design methods, from :data:`DESIGNS`.
        ns: Numbers of calibration points N.
        seeds: Number of seeds (0..seeds-1).
        calibration: "full" (7.1) or "partial" (7.2: the exchanged cartridge, links 3-4
            from the full calibration of the same seed).
        cmm: "ideal-pz" (default: the OCT's precision figures as Gaussian noise, so a
            sweep costs calibrations, not renders) or "oct".
        unmodeled: "default", "none" or "thesis-like" (scene README: the error budgets).
        n_validation: Validation points per seed (shared by every design of the seed).
        workers: Local processes.
        scheduler: Address of a Dask distributed scheduler (``tcp://host:8786``), or None.
    """

    scene: str = "iriss"
    designs: tuple[str, ...] = ("random", "d-optimal")
    ns: tuple[int, ...] = DEFAULT_N
    seeds: int = 20
    calibration: str = "full"
    cmm: str = "ideal-pz"
    unmodeled: str = "default"
    n_validation: int = 60
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    scheduler: str | None = None

    def __post_init__(self):
        if self.scene != "iriss":
            raise SweepError(f"sweep: scene {self.scene!r} is not supported; the design studies are IRISS's (iriss)")
        bad = [d for d in self.designs if d not in DESIGNS]
        if bad or not self.designs:
            raise SweepError(f"--design: unknown method {bad[0] if bad else '(none)'!r}; choose from "
                             f"{', '.join(DESIGNS)}")
        if len(set(self.designs)) != len(self.designs):
            raise SweepError("--design: a method is listed twice")
        if not self.ns or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in self.ns):
            raise SweepError(f"--n: expected whole numbers >= 1, got {list(self.ns)}")
        twice = sorted({n for n in self.ns if self.ns.count(n) > 1})
        if twice:
            raise SweepError(f"--n: {twice[0]} is listed twice")
        object.__setattr__(self, "ns", tuple(sorted(self.ns)))  # the statistics (crossover_n) read N ascending
        for name in ("seeds", "n_validation", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise SweepError(f"--{name.replace('_', '-')}: expected a whole number >= 1, got {v!r}")
        if self.calibration not in CALIBRATIONS:
            raise SweepError(f"--calibration: expected full or partial, got {self.calibration!r}")
        if "d-optimal-held" in self.designs and self.calibration != "partial":
            raise SweepError("--design d-optimal-held: only with --calibration partial (a full calibration holds no "
                             "parameter at a prior)")
        if self.cmm not in ("ideal-pz", "oct"):
            raise SweepError(f"--cmm: the IRISS sweep measures with ideal-pz or oct, not {self.cmm!r}")
        if self.unmodeled not in UNMODELED:
            raise SweepError(f"--unmodeled: expected one of {', '.join(UNMODELED)}, got {self.unmodeled!r}")

    @property
    def fixed_settings(self) -> dict:
        """The settings a results folder is bound to."""
        from scenes import scene_digest

        return {"scene": self.scene, "calibration": self.calibration, "cmm": self.cmm, "unmodeled": self.unmodeled,
                "n_validation": self.n_validation, "n_max": max(self.ns), "world_sha256": scene_digest(self.scene)}


# ----------------------------------------------------------------------------- one task


def run_task(options: SweepOptions, seed: int, design: str, ns: tuple[int, ...]) -> list[dict]:
    """One (seed, design): its world, its pose sequence, a calibration per N (a plain,
    picklable function: the same arguments give the same rows on any worker).

    Returns:
        One row per N (:data:`COLUMNS`).
    """
    from calib.identify import CalibrationOptions

    cell, world_robot = _world(options, seed)
    val = cell.random_points("validation", options.n_validation)
    prior_options = _prior_options(options, seed, cell) if options.calibration == "partial" else None
    seq = _sequence(options, seed, design, cell, world_robot, prior_options)
    rows = []
    for n in sorted(ns):
        cal_options = prior_options or CalibrationOptions()
        rows.append(_row(world_robot, seq, val, n, cal_options, seed, design))
    return rows


def _world(options: SweepOptions, seed: int):
    """The seed's cell (registered), on the exchanged cartridge for a partial sweep."""
    from sim.studies.experiment import CubeCell, cube_settings
    from sim.studies.simulate import SimulateOptions, load_scene
    from sim.world import Simulator

    sim_options = SimulateOptions(options.scene, seed=seed, unmodeled=options.unmodeled, cmm=options.cmm,
                                  cartridge="exchanged" if options.calibration == "partial" else None)
    robot, world = load_scene(sim_options)
    rng = np.random.default_rng([seed, 0])
    sim = Simulator(robot, world, rng)
    cell = CubeCell(robot, sim, rng, cube_settings(world))
    cell.register()
    return cell, robot


def result_prior(result, source: str):
    """A calibration result as a partial calibration's prior (:class:`calib.prior.Prior`), NaN where it
    could not determine a parameter, as load_prior reads a result.json's null: 0 had held such a
    parameter as exact, with finite sigmas for the freed ones it moves (audit C)."""
    from calib.prior import Prior

    cov = np.where(np.isfinite(result.covariance), result.covariance, np.nan)
    return Prior(result.beta, result.free, cov, result.T_cmm_base, source)


def _prior_options(options: SweepOptions, seed: int, cell):
    """The full calibration of the same seed (before the exchange), as the partial one's prior."""
    from calib.identify import CalibrationOptions, calibrate
    from sim.studies.experiment import CubeCell, cube_settings
    from sim.studies.simulate import SimulateOptions, load_scene
    from sim.world import Simulator

    robot, world = load_scene(SimulateOptions(options.scene, seed=seed, unmodeled=options.unmodeled, cmm=options.cmm))
    rng = np.random.default_rng([seed, 2])
    full_cell = CubeCell(robot, Simulator(robot, world, rng), rng, cube_settings(world))
    full_cell.register()
    data = full_cell.random_points("full calibration", N_FULL_PRIOR).measurements("full.csv")
    full = calibrate(robot, data, CalibrationOptions())
    prior = result_prior(full, f"full calibration, seed {seed}")
    return CalibrationOptions(scheme="generic", fix="none", prior=prior, free=PARTIAL_FREE)


def _sequence(options: SweepOptions, seed: int, design: str, cell, robot, prior_options):
    """The design's measured pose sequence of max(ns) points."""
    n_max = max(options.ns)
    if design == "random":
        return cell.random_points("random", n_max)
    from calib.design import SingularDesignError
    from calib.design import design as make_design
    from calib.parameters import ParameterLayout, ct_from_transform
    from sim.studies.experiment import cube_constraints

    layout = ParameterLayout.for_robot(robot)
    if prior_options is None:
        prior = layout.nominal(robot)
        prior[layout.ct] = ct_from_transform(cell.T_est, robot.measurement.euler)
        constraints = cube_constraints(scene_dir(options.scene) / "design.toml", robot, cell.settings)
        fix: str | tuple[str, ...] = "auto"
    else:
        prior = prior_options.prior.beta
        constraints = cube_constraints(scene_dir(options.scene) / "design-partial.toml", robot, cell.settings)
        fix = tuple(n for n in layout.names if n not in PARTIAL_FREE)
    held = None
    if design == "d-optimal-held":
        assert prior_options is not None and prior_options.prior is not None  # partial only (SweepOptions)
        held = (prior_options.prior.uncertain, prior_options.prior.covariance_of(prior_options.prior.uncertain))
    try:
        result = make_design(robot, n_max, method="pool" if design == "pool-d" else "point",
                             criterion=CRITERION[design], constraints=constraints, prior=prior, fix=fix,
                             seed=seed, held_prior=held)
    except SingularDesignError as err:
        raise SweepInputError(f"--n: max(N) = {n_max} is too few for the {design} design: {err}") from None
    return cell.measure_poses(design, result.poses.q, result.poses.tool)


def _row(robot, seq, val, n: int, cal_options, seed: int, design: str) -> dict:
    from calib.identify import calibrate
    from calib.metrics import angle_between
    from calib.model import CalibrationModel

    row: dict = {"seed": seed, "design": design, "n": n, "n_measured": min(n, len(seq.q))}
    nan = float("nan")
    row |= dict.fromkeys(COLUMNS[4:10], nan) | {"iterations": 0, "converged": False, "time_s": 0.0}
    if len(seq.q) < n:
        return row  # the device rejected designed poses: fewer than n measured
    data = seq.measurements("sweep.csv").subset(np.arange(n))
    t0 = time.perf_counter()
    try:
        res = calibrate(robot, data, cal_options)
    except CalibError:  # data that cannot be calibrated (too few, degenerate): a failed row, not a crash
        return row
    val_data = val.measurements("validation.csv")
    pred = CalibrationModel(robot, val_data).predict(res.beta)
    v = _validation(pred, val_data)
    m = robot.measurement
    w = m.sigma_p / m.sigma_z
    true_p = np.array(val.p_true)
    true_z = np.array(val.R_true)[:, :, 2]
    e_true = np.linalg.norm(pred.p - true_p, axis=1)
    row.update(
        validation_position_rms_m=v[0],
        validation_direction_rms_rad=v[1],
        weighted_error_m=v[0] + w * v[1],  # e_w = e_p + w e_z (Figure 7.7)
        true_position_rms_m=float(np.sqrt(np.mean(e_true**2))),
        true_direction_rms_rad=float(np.sqrt(np.mean(angle_between(pred.directions[:, 0], true_z) ** 2))),
        log_det=_log_det(robot, data, res),
        iterations=res.iterations,
        converged=bool(res.converged),
        time_s=time.perf_counter() - t0,
    )
    return row


def _validation(pred, data) -> tuple[float, float]:
    from calib.metrics import residual_metrics

    r = residual_metrics(pred, data)
    return r["position_rms_m"], r["direction_rms_rad"]


def _log_det(robot, data, res) -> float:
    """log det of the Fisher information J^T J (whitened) of the free parameters at the estimate."""
    from calib.model import CalibrationModel

    model = CalibrationModel(robot, data)
    _, J = model.jacobian(res.beta, model.layout.indices(res.free))
    sign, value = np.linalg.slogdet(J.T @ J)
    return float(value) if sign > 0 else float("-inf")


# ----------------------------------------------------------------------------- the results file


def _format(row: dict) -> str:
    cells = []
    for c in COLUMNS:
        v = row[c]
        if isinstance(v, bool):
            cells.append("true" if v else "false")
        elif isinstance(v, int | np.integer):
            cells.append(str(int(v)))
        elif isinstance(v, str):
            cells.append(v)
        else:
            cells.append(repr(float(v)))
    return ",".join(cells) + "\n"


def _parse(record: dict[str, str]) -> dict:
    out: dict = {}
    for c in COLUMNS:
        v = record[c]
        if c in ("seed", "n", "n_measured", "iterations"):
            out[c] = int(v)
        elif c == "design":
            if v not in DESIGNS:
                raise ValueError(v)
            out[c] = v
        elif c == "converged":
            out[c] = v == "true"
        else:
            out[c] = float(v)
    return out


def read_results(path: Path) -> list[dict]:
    """The complete rows of a results file (a torn last line from a kill is dropped).

    Raises:
        SweepError: a header that is not this sweep's.
    """
    if not path.is_file():
        return []
    text = path.read_text(encoding="utf-8")
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None:
        return []
    if tuple(reader.fieldnames) != COLUMNS:
        raise SweepError(f"{path}: not a sweep results file (columns {reader.fieldnames})")
    rows, seen = [], set()
    for line, record in enumerate(reader, start=2):
        try:
            row = _parse(record)
        except (TypeError, ValueError):
            raise SweepError(f"{path}, row {line}: not a sweep result ({list(record.values())}); "
                             "delete the row or use another --out") from None
        key = (row["seed"], row["design"], row["n"])
        if key not in seen:  # a task is deterministic: a second copy (two runs at once) is the same row
            seen.add(key)
            rows.append(row)
    return rows


def _append(path: Path, rows: list[dict]) -> None:
    """Append a task's rows in one write, flushed to disk: complete lines or nothing useful."""
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(("" if not new else ",".join(COLUMNS) + "\n") + "".join(_format(r) for r in rows))
        fh.flush()
        os.fsync(fh.fileno())


def _repair(path: Path) -> None:
    """Cut a torn last line (a kill mid-write) so that appends start on a fresh line."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


# ----------------------------------------------------------------------------- the sweep


def _order(row: dict) -> tuple:
    return (row["seed"], DESIGNS.index(row["design"]), row["n"])


def run_sweep(options: SweepOptions, out: str | Path, progress: Callable[[int, int], None] | None = None) -> dict:
    """Run (or resume) the sweep into ``out``; returns the summary (also written).

    Raises:
        SweepError: ``out`` holds a sweep with other fixed settings.
    """
    out = check_folder_path(out)
    if options.calibration == "partial":
        from sim.studies.simulate import SimulateOptions, load_scene

        check_partial_robot(load_scene(SimulateOptions(options.scene, unmodeled=options.unmodeled,
                                                       cmm=options.cmm))[0])
    settings_path = out / "sweep.json"
    if settings_path.exists():
        old = _read_settings(settings_path)
        if old is not None and "world_sha256" not in old:  # bound before 2026-12-24: on the installed scene
            from scenes import installed_scenes_dir, scene_digest

            old = old | {"world_sha256": scene_digest(options.scene, installed_scenes_dir())}
        if old != options.fixed_settings:
            differ = sorted(k for k in {*(old or {}), *options.fixed_settings}
                            if (old or {}).get(k) != options.fixed_settings.get(k))
            raise SweepError(f"{out}: holds a sweep with settings {old}; this one has "
                             f"{options.fixed_settings} (they differ in {', '.join(differ)}; use another --out)")
    elif out.is_dir() and any(p.name != ".lock" for p in out.iterdir()):  # a lock is left by a refused run
        raise SweepError(f"--out {out}: not a sweep folder (no sweep.json) and not empty; a sweep resumes its own "
                         "folder only: give an empty or new --out")
    made = missing_folders(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _run_locked(options, out, progress)
    except BaseException:
        if made and not (out / "results.csv").exists():  # nothing of this run is kept: the folders it made go
            (out / ".lock").unlink(missing_ok=True)
            remove_empty_folders(made)
        raise


def _run_locked(options: SweepOptions, out: Path, progress: Callable[[int, int], None] | None) -> dict:
    """:func:`run_sweep` in its checked folder, under the folder's lock."""
    settings_path = out / "sweep.json"
    with _lock(out):
        results = out / "results.csv"
        _repair(results)
        done = {(r["seed"], r["design"], r["n"]) for r in read_results(results)}
        tasks = []
        for seed in range(options.seeds):
            # The designs first: a max(N) below a design's N_min fails before the random rows are spent.
            for design in sorted(options.designs, key=lambda d: d == "random"):
                missing = tuple(n for n in options.ns if (seed, design, n) not in done)
                if missing:
                    tasks.append((seed, design, missing))
        bound = settings_path.exists()
        before = results.read_bytes() if results.exists() else None
        appended = False
        try:
            for k, rows in enumerate(_execute(options, tasks)):
                _bind(settings_path, options)  # once a row exists: a sweep that fails first binds nothing
                _append(results, rows)
                appended = True
                if progress:
                    progress(k + 1, len(tasks))
        except SweepError as err:
            # Bad input a task found (SweepInputError: max(N) below a design's N_min) undoes the run, whatever
            # finished first: "designs first" orders the submission only, and with two workers the random
            # task's row bound the folder to the failed settings, so the corrected rerun was refused (audit G).
            # Any other failure before the first row leaves the folder as it was; after it (a worker died),
            # the rows are kept, as the error says (they were deleted).
            if isinstance(err, SweepInputError) or not appended:
                if not bound:
                    settings_path.unlink(missing_ok=True)
                if before is None:
                    results.unlink(missing_ok=True)
                else:
                    atomic_write_bytes(results, before)
            raise
        _bind(settings_path, options)
        every = sorted(read_results(results), key=_order)
        rows = [r for r in every
                if r["design"] in options.designs and r["n"] in options.ns and r["seed"] < options.seeds]
        atomic_write_text(results, ",".join(COLUMNS) + "\n" + "".join(_format(r) for r in every))
        summary = summarize(rows, options)
        write_sweep_report(summary, out)
    return summary


def _bind(settings_path: Path, options: SweepOptions) -> None:
    """Write the folder's ``sweep.json`` (its fixed settings) unless it has one."""
    if not settings_path.exists():
        atomic_write_text(settings_path, json_text("sweep-settings", {"settings": options.fixed_settings}))


@contextmanager
def _lock(out: Path) -> Iterator[None]:
    """An exclusive lock on the folder for the block (released when the process ends, however):
    two sweeps appending to one results file would duplicate its rows.

    Raises:
        SweepError: another sweep holds it.
    """
    with open(out / ".lock", "a") as fh:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock, the reader drops duplicate rows
            yield
            return
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(f"--out {out}: another fkcal sweep is writing this folder; wait for it, or use another "
                             "--out") from None
        yield


def _read_settings(path: Path) -> dict | None:
    """The fixed settings a folder's ``sweep.json`` binds it to.

    Raises:
        SweepError: the file is not a sweep's settings document.
    """
    import json

    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise SweepError(f"{path}: not a sweep settings file ({err}); use another --out") from None
    if not isinstance(doc, dict):
        raise SweepError(f"{path}: not a sweep settings file (expected a JSON object); use another --out")
    return doc.get("settings")


def _execute(options: SweepOptions, tasks: list[tuple]) -> Iterable[list[dict]]:
    """Rows of each task as it finishes: in-process, a local process pool, or Dask."""
    if not tasks:
        return
    if options.scheduler:
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise SweepError("--scheduler needs Dask distributed: pip install 'fkcal[cluster]'") from None
        try:
            client = Client(options.scheduler, timeout="30s")
        except (OSError, TypeError, ValueError) as err:
            raise SweepError(f"--scheduler {options.scheduler}: cannot connect ({err}); expected tcp://HOST:8786"
                             ) from None
        with client:
            jobs = [client.submit(run_task, options, *t, pure=False) for t in tasks]
            for job in as_completed(jobs):
                yield job.result()
        return
    if options.workers == 1 or len(tasks) == 1:
        from sim.studies.progress import silenced

        for t in tasks:
            with silenced():  # as in a worker: the sweep reports its tasks itself
                rows = run_task(options, *t)
            yield rows
        return
    import concurrent.futures
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # no forked MuJoCo or BLAS state
    import signal
    from concurrent.futures.process import BrokenProcessPool

    quiet = signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # e.g. a background job: the workers too
    with concurrent.futures.ProcessPoolExecutor(max_workers=min(options.workers, len(tasks)), mp_context=ctx,
                                                initializer=_worker_start, initargs=(os.getpid(), quiet)) as pool:
        # The workers are spawned with SIGINT ignored, so a Ctrl-C (sent to the whole process group) does
        # not end one mid start-up with a traceback (the output-safety audit: 26-92 lines of them); from
        # their initializer on it ends them silently (SIG_DFL), and the sweep process says "interrupted".
        with signals_ignored(signal.SIGINT):
            futures = [pool.submit(run_task, options, *t) for t in tasks]
        try:
            for fut in concurrent.futures.as_completed(futures):
                yield fut.result()
        except BrokenProcessPool:
            raise SweepError("a sweep worker process died (killed, or out of memory?); the finished rows are "
                             "kept: rerun the same command to resume") from None
        except BaseException:  # interrupted: the queued tasks are not started by a worker still starting up
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _worker_start(parent: int, sigint_ignored: bool = False) -> None:
    """A sweep worker's initializer: SIGINT ends it silently (it was spawned ignoring SIGINT:
    :func:`_execute`) unless the sweep process ignores SIGINT too, and it leaves when the sweep
    process is gone (SIGKILL, the OOM killer) rather than wait on its queue for ever (two workers
    and the resource tracker were still there 90 s later: the bench audit of 2026-12-24)."""
    import signal
    import threading

    if not sigint_ignored:
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


# ----------------------------------------------------------------------------- statistics


def _quartiles(values: list[float]) -> dict:
    a = np.array([v for v in values if math.isfinite(v)])
    if a.size == 0:
        return {"median": None, "q1": None, "q3": None, "n": 0}
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "n": int(a.size)}


def summarize(rows: list[dict], options: SweepOptions) -> dict:
    """Medians and quartiles per design and N; paired comparisons of each design with random.

    The paired test is Wilcoxon's signed-rank test on the per-seed differences of the
    weighted error (two-sided; exact for small samples), with the sign test beside it.
    The crossover is the smallest N from which the median paired difference stays >= 0
    after being < 0 (optimal stops being better), or None.
    """
    from scipy.stats import binomtest, wilcoxon

    by: dict[tuple[str, int], list[dict]] = {}
    for r in rows:
        by.setdefault((r["design"], r["n"]), []).append(r)
    stats: dict = {}
    for design in options.designs:
        stats[design] = {}
        for n in options.ns:
            group = by.get((design, n), [])
            # A calibration that did not converge is no calibration (calibrate exits 3 on it): its errors
            # are left out of the medians and the paired tests, and listed (left_out).
            stats[design][str(n)] = {m: _quartiles([r[m] for r in group if r["converged"]]) for m in METRICS}
            stats[design][str(n)]["converged"] = int(sum(r["converged"] for r in group))
            stats[design][str(n)]["seeds"] = len(group)
    paired: dict = {}
    if "random" in options.designs:
        ref = {(r["seed"], r["n"]): r for r in rows if r["design"] == "random" and r["converged"]}
        for design in (d for d in options.designs if d != "random"):
            paired[design] = {}
            medians = []
            for n in options.ns:
                diffs, ratios = [], []
                for r in rows:
                    if r["design"] != design or r["n"] != n or not r["converged"] or (r["seed"], n) not in ref:
                        continue
                    a, b = r["weighted_error_m"], ref[(r["seed"], n)]["weighted_error_m"]
                    if math.isfinite(a) and math.isfinite(b):
                        diffs.append(a - b)
                        ratios.append(a / b)
                entry: dict = {"n_pairs": len(diffs)}
                if diffs:
                    d = np.array(diffs)
                    entry["median_difference_m"] = float(np.median(d))
                    entry["median_ratio"] = float(np.median(ratios))
                    entry["wins"] = int(np.sum(d < 0))
                    nonzero = d[d != 0]
                    entry["wilcoxon_p"] = float(wilcoxon(nonzero).pvalue) if nonzero.size >= 1 else 1.0
                    entry["sign_test_p"] = float(binomtest(int(np.sum(nonzero < 0)), int(nonzero.size)).pvalue) \
                        if nonzero.size else 1.0
                    medians.append((n, entry["median_difference_m"]))
                paired[design][str(n)] = entry
            paired[design]["crossover_n"] = _crossover(medians)
    return {
        "_kind": "sweep",
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(options).items()
                    if k not in ("workers", "scheduler")},
        "n_rows": len(rows),
        "left_out": left_out(rows),
        "statistics": stats,
        "paired": paired,
        "device_note": _device_note(options),
    } | scene_provenance(options.scene)


def left_out(rows: list[dict]) -> list[dict]:
    """The rows the statistics leave out, with why: fewer poses measured than designed, a
    calibration that failed, or one that did not converge.

    Returns:
        ``{"seed", "design", "n", "reason"}`` per row, in the rows' order.
    """
    out = []
    for r in rows:
        if r["converged"]:
            continue
        if r["n_measured"] < r["n"]:
            reason = f"the device measured {r['n_measured']} of the {r['n']} designed poses"
        elif not math.isfinite(r["weighted_error_m"]):
            reason = "the calibration failed"
        else:
            reason = f"the calibration did not converge ({r['iterations']} iterations)"
        out.append({"seed": r["seed"], "design": r["design"], "n": r["n"], "reason": reason})
    return out


def left_out_text(summary: dict, limit: int = 10) -> str:
    """One sentence naming the rows left out of the statistics (summary.json ``left_out``), or ''."""
    rows = summary.get("left_out", [])
    if not rows:
        return ""
    shown = "; ".join(f"seed {r['seed']} {r['design']} N = {r['n']}: {r['reason']}" for r in rows[:limit])
    more = f"; and {len(rows) - limit} more (summary.json left_out)" if len(rows) > limit else ""
    return (f"Left out of the medians and the paired tests: {len(rows)} of {summary['n_rows']} calibrations "
            f"({shown}{more}).")


def left_out_lines(summary: dict) -> list[str]:
    """Report lines (Markdown) for :func:`left_out_text`; none when nothing was left out."""
    text = left_out_text(summary)
    return [f"**{text}**", ""] if text else []


def _device_note(options: SweepOptions) -> str:
    """The device, in words, with the noise of the world that ran (an edited copy's too)."""
    if options.cmm != "ideal-pz":
        return "synthetic OCT scans localized by the pipeline"
    from sim.devices import IdealPZ
    from sim.studies.simulate import SimulateOptions, load_scene

    device = load_scene(SimulateOptions(options.scene, unmodeled=options.unmodeled, cmm=options.cmm))[1].device
    assert isinstance(device, IdealPZ)  # load_scene gives the ideal-pz kind for cmm ideal-pz
    sigma_p, sigma_z = device.sigma_p, device.sigma_z
    source = ("the sigma_p, sigma_z of the thesis' noise model, 7.1.3, which takes 7.1.1's rms precision figures "
              "as per-axis sigmas" if math.isclose(sigma_p, 15e-6) and math.isclose(sigma_z, math.radians(0.035))
              else "this world's, not the thesis' 15 um, 0.035 deg")
    # Per axis on the tip, per component on the axis (renormalized: 2 of the 3 count): a 3D rms of
    # sqrt(3) sigma_p and an angular rms of sqrt(2) sigma_z, the figures fkcal oct-precision measures.
    return (f"ideal PZ device with {sigma_p * 1e6:.3g} um per axis, {math.degrees(sigma_z):.3g} deg per axis "
            f"component ({source}; a 3D rms of {math.sqrt(3) * sigma_p * 1e6:.3g} um and an angular rms of "
            f"{math.degrees(math.sqrt(2) * sigma_z):.2g} deg) as Gaussian noise: a sweep costs calibrations, "
            "not renders")


def _crossover(medians: list[tuple[int, float]]) -> int | None:
    seen_better = False
    for k, (n, d) in enumerate(medians):
        if d < 0:
            seen_better = True
        elif seen_better and all(dd >= 0 for _, dd in medians[k:]):
            return n
    return None


# ----------------------------------------------------------------------------- report


def axis_label(metric: str, unit: str) -> str:
    """A figure's axis label: the metric's name without its SI suffix, and the plotted unit."""
    return f"{metric.removesuffix('_m').removesuffix('_rad').replace('_', ' ')} [{unit}]"


def _error_figure(summary: dict, metric: str, scale: float, unit: str) -> bytes:
    import matplotlib.pyplot as plt

    from sim.studies.pages import png_bytes

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for design, per_n in summary["statistics"].items():
        ns = [int(n) for n in per_n if per_n[n][metric]["median"] is not None]
        if not ns:
            continue
        med = [per_n[str(n)][metric]["median"] * scale for n in ns]
        q1 = [per_n[str(n)][metric]["q1"] * scale for n in ns]
        q3 = [per_n[str(n)][metric]["q3"] * scale for n in ns]
        line = ax.plot(ns, med, marker="o", label=design)[0]
        ax.fill_between(ns, q1, q3, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("N (calibration points)")
    ax.set_ylabel(axis_label(metric, unit))
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    if ax.lines:  # every task failed (no medians): an empty figure, no legend warning
        ax.legend()
    return png_bytes(fig)


FIGURES = {
    "weighted": ("weighted_error_m", 1e6, "um"),
    "position": ("validation_position_rms_m", 1e6, "um"),
    "direction": ("validation_direction_rms_rad", 180 / math.pi, "deg"),
    "true_position": ("true_position_rms_m", 1e6, "um"),
}


def sweep_markdown(summary: dict, figures: dict[str, str]) -> str:
    """The sweep report in Markdown (thesis Figures 7.7-7.9 / 7.14-7.16 as distributions)."""
    from sim.studies.report import edited_scene_note

    o = summary["options"]
    lines = [f"# Design sweep: {o['scene']}, {o['calibration']} calibration",
             "",
             f"{o['seeds']} seeds; designs {', '.join(o['designs'])}; N = {', '.join(map(str, o['ns']))}; "
             f"unmodeled errors {o['unmodeled']}; {summary['device_note']}. Lines are medians over seeds, bands "
             "the interquartile range. The thesis shows one run per point; here every seed is its own world.",
             "", *edited_scene_note(summary), *left_out_lines(summary),
             "## Weighted error e_w = e_p + w e_z (Figures 7.7 / 7.14)", "",
             f"![weighted]({figures['weighted']})", "",
             "## Validation position and direction error (Figures 7.8, 7.9 / 7.15, 7.16)", "",
             f"![position]({figures['position']})", "", f"![direction]({figures['direction']})", "",
             "## True error (the calibrated model against the simulator's truth, no measurement noise)", "",
             f"![true position]({figures['true_position']})", ""]
    for design, per_n in summary["paired"].items():
        lines += [f"## {design} against random (paired by seed)", "",
                  "| N | pairs | median e_w difference um | median ratio | wins | Wilcoxon p | sign-test p |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for n, e in per_n.items():
            if n == "crossover_n" or not e.get("n_pairs"):
                continue
            lines.append(f"| {n} | {e['n_pairs']} | {e['median_difference_m'] * 1e6:+.2f} | "
                         f"{e['median_ratio']:.3f} | {e['wins']} | {e['wilcoxon_p']:.3g} | {e['sign_test_p']:.3g} |")
        lines += ["", f"Crossover N (optimal stops being better): {per_n.get('crossover_n') or 'none in this range'}",
                  ""]
    return "\n".join(lines)


def write_sweep_report(summary: dict, out: Path) -> Path:
    """Figures, report.md, report.html and summary.json (``fkcal.sweep/1``)."""
    from sim.studies.pages import write_pages

    pngs = {k: _error_figure(summary, *v) for k, v in FIGURES.items()}
    return write_pages(out, "Design sweep", lambda figs: sweep_markdown(summary, figs), pngs, summary)


def text_progress(stream=None, every_s: float = 5.0) -> Callable[[int, int], None]:
    """A progress callback: tqdm on a terminal, else a plain line every few seconds (on ``stream``; None:
    ``sys.stderr`` as it is at the call, not as it was when this module was imported)."""
    stream = sys.stderr if stream is None else stream
    if stream.isatty():
        from tqdm import tqdm

        bar: dict = {}

        def tick(done: int, total: int) -> None:
            if "bar" not in bar:
                bar["bar"] = tqdm(total=total, desc="sweep", unit="task")
            bar["bar"].update(done - bar["bar"].n)
            if done == total:
                bar["bar"].close()

        return tick
    last = [0.0]
    t0 = time.monotonic()

    def line(done: int, total: int) -> None:
        now = time.monotonic()
        if now - last[0] >= every_s or done == total:
            last[0] = now
            print(f"sweep: {done}/{total} tasks, {now - t0:.0f} s", file=stream, flush=True)

    return line
