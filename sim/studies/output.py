"""Data sets written whole or not at all.

A study (``simulate``, ``scenario``, ``sweep``) builds its whole output folder in a
temporary sibling (``.<name>.<random>.partial``) and renames it into place at the end,
so a reader never sees a partial or mixed set: after a crash or a kill the old set is
still complete (and a leftover ``.partial`` folder says what happened). An existing
non-empty folder is replaced only with ``force``, and then as a whole, never merged.
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from calib.errors import CalibError
from calib.io import parent_in_the_way


class OutputError(CalibError):
    """The output folder cannot be written without losing data."""


# What marks a folder as one fkcal wrote: ``--force`` replaces only such a folder.
WRITTEN_BY_FKCAL = ("manifest.json", "summary.json")


def check_folder_path(out: str | os.PathLike) -> Path:
    """An output folder's path, refused where no folder can be written or one would be replaced
    that holds the caller (shared by every study, the resumable sweep too).

    Raises:
        OutputError: an empty name or ``-`` (a folder cannot be stdout); a symlink; a file;
            a path under a file or a symbolic link to nothing; the current folder or one of its
            ancestors; a folder inside a scene folder of the scenes in use (``--scenes``) or the installed ones.
    """
    if str(out) in ("", "-"):
        raise OutputError(f"--out {str(out)!r}: expected a folder's name (a data set is a folder, not stdout)")
    out = Path(out)
    if out.is_symlink():
        raise OutputError(f"--out {out}: is a symbolic link; give the folder itself")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder")
    if (why := parent_in_the_way(out)) is not None:
        raise OutputError(f"--out {out}: {why}")
    here, real = Path.cwd().resolve(), out.resolve()
    if real == here or real in here.parents:
        raise OutputError(f"--out {out}: is the current folder or holds it; give a new folder's name")
    from scenes import SCENES, installed_scenes_dir, scenes_dir

    for root in {scenes_dir().resolve(), installed_scenes_dir().resolve()}:
        for folder in (root / name for name in SCENES):
            if folder == real or folder in real.parents:
                raise OutputError(f"--out {out}: lies in the scene folder {folder}, which a run's world is read and "
                                  "fingerprinted from (world_sha256: the run would make its scene look edited, and "
                                  "a sweep could not resume); write it elsewhere")
    return out


def check_output_folder(out: str | os.PathLike, force: bool, inputs: tuple[str | os.PathLike, ...] = ()) -> Path:
    """The output folder, refused where writing it would lose data.

    Args:
        out: The folder.
        force: Replace an existing non-empty folder, if fkcal wrote it.
        inputs: The command's input files and folders (a scene's): none may be or lie inside a
            folder ``force`` replaces.

    Raises:
        OutputError: :func:`check_folder_path`'s cases; a non-empty folder without ``force``,
            or with ``force`` one fkcal did not write (no manifest.json or summary.json) or
            one that holds an input.
    """
    out = check_folder_path(out)
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise OutputError(f"--out {out}: the folder is not empty; use --force to replace it as a whole")
        if not any((out / name).is_file() for name in WRITTEN_BY_FKCAL):
            raise OutputError(f"--out {out}: not a folder fkcal wrote (no {' or '.join(WRITTEN_BY_FKCAL)}); --force "
                              "replaces only those")
        where = out.resolve()
        for path in inputs:
            if path is not None and (where == Path(path).resolve() or where in Path(path).resolve().parents):
                raise OutputError(f"--out {out}: holds the input {path}, which --force would delete; move it out "
                                  "or give another --out")
    return out


@contextmanager
def staged_folder(
    out: str | os.PathLike, force: bool = False, inputs: tuple[str | os.PathLike, ...] = ()
) -> Iterator[Path]:
    """A temporary sibling of ``out`` to write into; renamed to ``out`` when the block ends.

    Args:
        out: The output folder.
        force: Replace an existing non-empty folder (as a whole), if fkcal wrote it.
        inputs: The command's input files (see :func:`check_output_folder`).

    Yields:
        The staging folder.

    Raises:
        OutputError: see :func:`check_output_folder`.
    """
    out = check_output_folder(out, force, inputs)
    made = missing_folders(out.parent)  # removed again if the run fails
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    except OSError as err:  # name the output, not the staging folder (/proc, a read-only folder)
        remove_empty_folders(made)
        raise OutputError(f"--out {out}: cannot create a folder in {out.parent} ({err.strerror or err})") from None
    umask = os.umask(0o022)
    os.umask(umask)
    os.chmod(stage, 0o777 & ~umask)  # what mkdir would give, not mkdtemp's 0700
    try:
        yield stage
        # The set is complete: putting it in place and removing the old one is not interrupted (a Ctrl-C
        # there said "interrupted" of a run whose new folder was in place, and left the old one half
        # deleted: the output-safety audit).
        with signals_ignored(signal.SIGINT, signal.SIGTERM):
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
                os.rename(out, old / out.name)
                os.rename(stage, out)
                shutil.rmtree(old)
            else:
                os.rename(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        remove_empty_folders(made)
        raise


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its parents that do not exist (innermost first): what making it creates, for
    :func:`remove_empty_folders` to take away again."""
    return [p for p in (folder, *folder.parents) if not p.exists()]


def remove_empty_folders(made: list[Path]) -> None:
    """Remove the folders a failed run made (innermost first), while they are empty."""
    for folder in made:
        try:
            folder.rmdir()
        except OSError:
            break


@contextmanager
def signals_ignored(*signums: int) -> Iterator[None]:
    """The signals ignored for the block, on the main thread (elsewhere no handler can be set);
    processes started in it inherit that."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {sig: signal.signal(sig, signal.SIG_IGN) for sig in signums}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
