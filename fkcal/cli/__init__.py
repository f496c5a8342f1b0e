"""The ``fkcal`` command line: one module per command group, this one dispatches.

Exit codes: 0 success; 2 bad input (one line on stderr naming the file, row or key);
3 the solver did not converge or stopped where a local minimum is suspected (the result
is still written, with ``converged: false``); 130 interrupted (Ctrl-C); 143 terminated
(SIGTERM).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

import fkcal
from fkcal.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    Parser,
    PipeSafeStdout,
    Terminated,
)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every sub-command. The command modules are imported here, inside :func:`main`'s
    handlers: a Ctrl-C while ``python -m fkcal`` imported them at module level was a traceback (the
    file-contracts audit)."""
    from fkcal.cli import bench, calibrate, design, model, oct, simulate, sweep

    parser = Parser(prog="fkcal", description="Forward-kinematics calibration of serial robots.")
    parser.add_argument("--version", action="version", version=f"fkcal {fkcal.__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (calibrate, design, model, simulate, sweep, oct, bench):
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; return its exit code (never raises for bad input)."""
    from fkcal import allocator

    allocator.keep_freed_memory()  # freed blocks reused, not faulted in again (fkcal/allocator.py)

    stdout = sys.stdout
    sys.stdout = safe = PipeSafeStdout(stdout)
    # SIGTERM takes Ctrl-C's way out (it left truncated temporary files and .partial folders: the
    # output-safety audit); only the main thread may set a handler (an in-process caller's other
    # threads run without).
    on_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if on_main else None
    try:
        return _run(argv)
    except Terminated:
        print("fkcal: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:  # also while the parser is built or a command's modules are imported
        print("fkcal: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if on_main:  # None: a handler not set from Python (restored as the default)
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        sys.stdout = stdout
        safe.release()


def entry() -> None:
    """The ``fkcal`` console script: :func:`main`, then exit with its code. A Ctrl-C or SIGTERM after
    the work is done (while the interpreter shuts down) is ignored: it printed "Exception ignored in
    threading._shutdown" with a KeyboardInterrupt traceback."""
    code = main()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sys.exit(code)


def _terminate(signum, frame) -> None:
    raise Terminated()


def _run(argv: list[str] | None) -> int:
    from calib.errors import CalibError, RegistrationError

    try:
        args = build_parser().parse_args(argv)  # inside: the command modules' imports (an extension's too)
        return args.func(args)
    except RegistrationError as err:  # the data cannot fix T_cmm_base: name the data file
        where = f"{args.data}: " if getattr(args, "data", None) else ""
        print(f"fkcal: error: {where}{err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except CalibError as err:
        print(f"fkcal: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as err:
        where = f"{err.filename}: " if err.filename else ""
        print(f"fkcal: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as err:  # a bug: one line, unless debugging
        interrupt = _interrupt_in(err)
        if interrupt is not None:  # a Ctrl-C inside an extension's import (mujoco's pybind11: an ImportError)
            raise type(interrupt)() from err
        if os.environ.get("FKCAL_DEBUG"):
            raise
        print(f"fkcal: internal error ({type(err).__name__}: {err}); rerun with FKCAL_DEBUG=1 for a traceback",
              file=sys.stderr)
        return 1


def _interrupt_in(err: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C (or :class:`Terminated`) in ``err``'s chain of causes and contexts, or None."""
    seen: set[int] = set()
    link: BaseException | None = err
    while link is not None and id(link) not in seen:
        if isinstance(link, KeyboardInterrupt):
            return link
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return None


if __name__ == "__main__":
    entry()
