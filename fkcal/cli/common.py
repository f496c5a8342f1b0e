"""What every command shares: the parser, option types, exit codes and the safe output writer."""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import stat
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from calib.errors import CalibError
from calib.io import parent_in_the_way, temporary_affixes

EXIT_BAD_INPUT = 2
EXIT_NOT_CONVERGED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143  # 128 + SIGTERM, as a shell reports a process SIGTERM ended


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, ``timeout``, a batch scheduler), raised where the signal lands: the same
    clean-up as Ctrl-C (temporary files and staging folders removed), exit 143."""


class UsageError(CalibError):
    """A command-line value that does not parse, or an output that would replace an input."""


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with every option's default: argparse's ArgumentDefaultsHelpFormatter,
    without the noise of "(default: None)" (an option that is off unless given) and
    "(default: False)" (a flag)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_text = action.help or ""
        if action.default is None or action.default is False or isinstance(action, argparse._StoreTrueAction):
            return help_text
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """argparse with the house rules: a usage error is one line on stderr, exit code 2;
    ``--help`` lists every option with a line of help and its default (sub-commands
    inherit both: ``add_subparsers`` builds them with this class)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args, **kwargs):
        """As argparse's; an option given without help gets a line naming it, so that
        ``--help`` shows every option with its default."""
        if kwargs.get("help") is None and args and str(args[0]).startswith("-"):
            kwargs["help"] = _default_help(args, kwargs)
        return super().add_argument(*args, **kwargs)

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _default_help(flags: tuple, kwargs: dict) -> str:
    """A help line for an option its command left undocumented: its name in words, and
    its choices (the default is added by :class:`HelpFormatter`)."""
    name = max((str(f) for f in flags), key=len).lstrip("-").replace("-", " ")
    if kwargs.get("action") in ("store_true", "store_false"):
        return f"{name} (a flag)"
    choices = kwargs.get("choices")
    return f"{name}: one of {', '.join(map(str, choices))}" if choices else name


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


MAX_SEEDS = 10_000  # seeds of one sweep
MAX_POINTS = 10_000  # calibration or validation points per seed, poses of a design
MAX_WORKERS = 1024  # local processes
MAX_STARTS = 1000  # IK starts per target


def bounded_int(high: int, what: str):
    """argparse type: an integer in [1, high]; beyond ``high`` a value is a typo (``1e9`` seeds
    would run for years), not a run anyone wants."""

    def parse(text: str) -> int:
        value = positive_int(text)
        if value > high:
            raise argparse.ArgumentTypeError(f"{value} {what} is not a plausible run; at most {high}")
        return value

    return parse


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def seed(text: str) -> int:
    """argparse type: a seed, an integer >= 0 (what ``numpy.random.default_rng`` takes)."""
    return nonnegative_int(text)


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def floats(text: str, n: int, what: str) -> list[float]:
    """``n`` comma-separated finite numbers.

    Raises:
        UsageError: naming the option ``what``.
    """
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{what}: expected {n} comma-separated finite numbers, got {text!r}")
    return values


def ct_option(text: str, what: str) -> list[float]:
    """A CT given on the command line: ``X,Y,Z,R1,R2,R3`` [m, rad], plausible SI values.

    Raises:
        UsageError: naming the option, for a translation beyond 1e6 m (the robot file's bound)
            or an angle beyond 2 pi (degrees?).
    """
    from calib.robot import MAX_ABS, MAX_ANGLE_RAD

    values = floats(text, 6, what)
    if max(abs(v) for v in values[:3]) > MAX_ABS:
        raise UsageError(f"{what}: translation {', '.join(f'{v:g}' for v in values[:3])} m is not a plausible SI "
                         f"value (|x| <= {MAX_ABS:g} m)")
    if max(abs(v) for v in values[3:]) > MAX_ANGLE_RAD:
        hint = (f": degrees? {','.join(f'{math.radians(v):.6g}' for v in values[3:])} rad"
                if max(abs(v) for v in values[3:]) <= 360 else "")
        raise UsageError(f"{what}: rotation {', '.join(f'{v:g}' for v in values[3:])} is not in radians (|x| <= "
                         f"2 pi){hint}")
    return values


def check_outputs(outputs: dict[str, str | None], inputs: list[str | os.PathLike | None]) -> None:
    """Refuse, before any work, an output path that is one of the command's inputs (never
    lose a user's data), that names a folder, that lies under a file (a missing parent
    folder is created on writing), or that another output of the command writes too (the
    same file, or stdout twice; an existing special file such as /dev/null may take several).

    Args:
        outputs: Option name -> file path (None is skipped, "-" is stdout).
        inputs: The files the command reads.

    Raises:
        UsageError: an output resolves to an input, is a folder (or ends in /), lies under a
            file or a symbolic link to nothing, or is another output's.
    """
    resolved: dict[object, str] = {}
    for p in inputs:
        if p is not None and str(p) != "-":
            resolved[_identity(os.path.realpath(p))] = str(p)
    written: dict[object, str] = {}
    for option, path in outputs.items():
        if path is None:
            continue
        if not path.strip():
            raise UsageError(f"{option}: empty; expected a file name")
        real = "-" if path == "-" else os.path.realpath(path)
        key = "-" if real == "-" else _identity(real)
        if key in resolved:
            raise UsageError(f"{option} {path}: is the input {resolved[key]}; choose another output file")
        if os.path.isdir(real):
            raise UsageError(f"{path}: is a folder; {option} expects a file name")
        if path != "-" and (path.endswith(("/", os.sep)) or os.path.basename(path) in (".", "..")):
            # it wrote a plain file named as the folder (DIR/. too: pathlib makes it DIR)
            raise UsageError(f"{option} {path}: names a folder (a trailing / or .); {option} expects a file name")
        if path != "-" and (why := parent_in_the_way(path)) is not None:
            raise UsageError(f"{option} {path}: {why}")
        if key in written and (real == "-" or os.path.isfile(real) or not os.path.exists(real)):
            raise UsageError(f"{option} {path}: {written[key]} writes there too; give each output its own file")
        if path != "-":
            _check_writable(option, path, real)
        written[key] = option


def _identity(real: str) -> object:
    """What makes two paths one file: (device, inode) of an existing regular file, so that a
    hard link to an input is the input; the resolved path otherwise."""
    try:
        st = os.stat(real)
    except OSError:
        return real
    return (st.st_dev, st.st_ino) if stat.S_ISREG(st.st_mode) else real


def _check_writable(option: str, path: str, real: str) -> None:
    """Refuse an output the atomic writer could not create, before any work: it writes a
    temporary file next to the target (in the nearest existing folder, if parents are to be
    made), so a probe file is created and removed there; an existing special file (a device,
    a fifo), written in place, must be writable itself."""
    import tempfile

    if os.path.exists(real) and not os.path.isfile(real):
        if not os.access(real, os.W_OK):
            raise UsageError(f"{option} {path}: cannot be written (permission denied)")
        return
    if os.path.isfile(real):  # an immutable or append-only file cannot be replaced, not even by root
        try:
            os.close(os.open(real, os.O_WRONLY | os.O_APPEND))  # opens without writing a byte
        except OSError as err:  # EACCES (read-only mode) is left to the folder: the rename may replace it
            if err.errno in (errno.EPERM, errno.EROFS):
                why = "a read-only file system" if err.errno == errno.EROFS else "operation not permitted: immutable?"
                raise UsageError(f"{option} {path}: cannot be replaced ({why})") from None
    folder = next((p for p in Path(real).parents if p.exists()), Path("/"))
    # The writer's own temporary name: 14 bytes longer than the target's, so a 250-byte name the file
    # system takes failed only after the work (the file-contracts audit).
    prefix, suffix = temporary_affixes(Path(real))
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=prefix, suffix=suffix)
    except OSError as err:
        if err.errno == errno.ENAMETOOLONG:
            raise UsageError(f"{option} {path}: the name is too long to be written (the atomic writer's temporary "
                             f"file {prefix}XXXXXXXX{suffix} beside it exceeds the file system's limit)") from None
        raise UsageError(f"{option} {path}: cannot create a file in {folder} ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(probe)


COMPACT_ROWS = 5000  # above this many data rows a JSON document is written on one line (C encoder)


def write_output_json(path: str, kind: str, payload: dict[str, Any], out, n_rows: int = 0) -> None:
    """Write a JSON document (``"format": "fkcal.<kind>/1"``) to a file and say so on ``out``,
    or to stdout for ``-`` (then nothing is announced); compact (one line) when it carries
    more than :data:`COMPACT_ROWS` data rows."""
    from calib.io import json_text, write_json

    compact = n_rows > COMPACT_ROWS
    if path == "-":
        sys.stdout.write(json_text(kind, payload, compact=compact))
        return
    write_json(path, kind, payload, compact=compact)
    print(f"wrote {path}", file=out)


def write_output_text(path: str, text: str, out) -> None:
    """Write a text output (a robot file, a CSV) atomically, or to stdout for ``-``."""
    from calib.io import atomic_write_text

    if path == "-":
        sys.stdout.write(text)
        return
    atomic_write_text(path, text)
    print(f"wrote {path}", file=out)


class PipeSafeStdout:
    """stdout that goes quiet once its reader has gone (``fkcal calibrate ... | head -1``):
    the command still finishes and writes its files, as if nobody read its summary."""

    def __init__(self, stream):
        self.stream = stream
        self.reader_gone = False

    def write(self, text: str) -> int:
        if not self.reader_gone:
            try:
                return self.stream.write(text)
            except BrokenPipeError:
                self.reader_gone = True
        return len(text)

    def flush(self) -> None:
        if not self.reader_gone:
            try:
                self.stream.flush()
            except BrokenPipeError:
                self.reader_gone = True

    def __getattr__(self, name: str):
        return getattr(self.stream, name)

    def release(self) -> None:
        """Point the process's stdout at /dev/null if the reader went, so that the interpreter's
        last flush of what the pipe refused does not print an error at exit."""
        if not self.reader_gone:
            return
        try:
            fd = self.stream.fileno()
        except (AttributeError, OSError, ValueError):  # not a real file (a test's capture)
            return
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)


def console(*outputs: str | None):
    """Where the human-readable text goes: stderr when a JSON output is stdout (``-``)."""
    return sys.stderr if "-" in outputs else sys.stdout


def existing_file(path: str | Path, option: str) -> Path:
    """The path of an input file, checked to exist.

    Raises:
        UsageError: naming the option.
    """
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{option} {path}: a folder; expected a file")
    if not p.is_file():
        raise UsageError(f"{option} {path}: no such file")
    return p


def check_parallel_tol(value: float) -> None:
    """``--parallel-tol`` of import-urdf and export: at most :data:`calib.urdf_import.MAX_PARALLEL_TOL`.

    Raises:
        UsageError: a larger value.
    """
    from calib.urdf_import import MAX_PARALLEL_TOL

    if value > MAX_PARALLEL_TOL:
        raise UsageError(f"--parallel-tol: expected the sine of a small angle, at most {MAX_PARALLEL_TOL:g}, got "
                         f"{value:g} (axes further from parallel are imported exactly)")


SCENE_FILES = {"ar607": ("robot.toml", "world.toml"),
               "iriss": ("robot.toml", "world.toml", "design.toml", "design-partial.toml")}


@contextlib.contextmanager
def scenes_option(folder: str | None, scene: str) -> Iterator[None]:
    """``--scenes DIR``: the scene folders under DIR (a copy of ``scenes/``, edited) for the command's
    duration, through ``$FKCAL_SCENES`` so that a sweep's local worker processes read them too.

    Raises:
        UsageError: DIR has no ``<scene>/`` with the files the scene's commands read.
    """
    if folder is None:
        yield
        return
    from scenes import SCENES_ENV

    root = Path(folder).resolve()
    needed = SCENE_FILES.get(scene, ("robot.toml", "world.toml"))
    missing = [name for name in needed if not (root / scene / name).is_file()]
    if missing:
        raise UsageError(f"--scenes {folder}: no {scene}/{missing[0]} there; expected a copy of the scenes folder "
                         f"(its {scene}/ with {', '.join(needed)})")
    before = os.environ.get(SCENES_ENV)
    os.environ[SCENES_ENV] = str(root)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(SCENES_ENV, None)
        else:
            os.environ[SCENES_ENV] = before


def model_inputs(path: str, fmt: str) -> list[str]:
    """The files a URDF or MJCF (``fmt``) reads besides itself (included files, meshes, textures): inputs
    a command's outputs must not replace (:func:`check_outputs`); none for a file not there."""
    if not os.path.isfile(path):
        return []
    if fmt == "mjcf":
        from calib.mjcf_import import model_files

        return model_files(path)
    from calib.urdf_template import template_files

    return template_files(path)
