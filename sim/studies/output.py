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
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from calib.errors import CalibError
from calib.io import file_in_the_way


class OutputError(CalibError):
    """The output folder cannot be written without losing data."""


def check_output_folder(out: str | os.PathLike, force: bool) -> Path:
    """The output folder, refused where writing it would lose data.

    Raises:
        OutputError: ``out`` is a symlink or a file, lies under a file, or is a non-empty
            folder without ``force``.
    """
    out = Path(out)
    if out.is_symlink():
        raise OutputError(f"--out {out}: is a symbolic link; give the folder itself")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder")
    if (blocker := file_in_the_way(out)) is not None:
        raise OutputError(f"--out {out}: {blocker} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise OutputError(f"--out {out}: the folder is not empty; use --force to replace it as a whole")
    return out


@contextmanager
def staged_folder(out: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """A temporary sibling of ``out`` to write into; renamed to ``out`` when the block ends.

    Args:
        out: The output folder.
        force: Replace an existing non-empty folder (as a whole).

    Yields:
        The staging folder.

    Raises:
        OutputError: see :func:`check_output_folder`.
    """
    out = check_output_folder(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    umask = os.umask(0o022)
    os.umask(umask)
    os.chmod(stage, 0o777 & ~umask)  # what mkdir would give, not mkdtemp's 0700
    try:
        yield stage
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
            os.rename(out, old / out.name)
            os.rename(stage, out)
            shutil.rmtree(old)
        else:
            os.rename(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
