"""The one file writer: atomic, never replacing a link or a special file, JSON that says what it is.

Every file fkcal writes goes through :func:`atomic_write`: the content is written to a
temporary file in the target's folder, flushed, and renamed over the target, so a reader
(or a killed process) sees the old file or the new one, never a part. Two exceptions keep
a user's data safe:

* a symbolic link is written through: the file it points to is replaced, the link stays;
* an existing path that is not a regular file (a FIFO, ``/dev/null``, a terminal) is
  written to directly, without a rename that would replace the special file by a plain one.

Every JSON document carries ``"format": "fkcal.<kind>/<version>"`` as its first key.
"""

from __future__ import annotations

import json
import os
import re
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

FORMAT_VERSION = 1


def _mode_for(path: Path) -> int:
    """The permission bits a plain ``open()`` would give: the existing file's, else 0666 & ~umask."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        umask = os.umask(0o022)
        os.umask(umask)
        return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], object]) -> Path:
    """Write a file atomically through a callback that writes bytes to an open file.

    Args:
        path: Target file. A symlink is followed (its target is replaced); an existing
            non-regular file is written in place.
        write: Called once with a binary file object.

    Returns:
        The path written (as given).

    Raises:
        OSError: the folder is not writable, the disk is full, ...; the error names ``path``.
    """
    try:
        return _atomic_write(Path(path), write)
    except OSError as err:  # name the target, not a temporary file (or nothing: a device's write)
        if err.filename == str(path):
            raise
        raise OSError(err.errno, err.strerror or str(err), str(path)) from None


def temporary_affixes(target: Path) -> tuple[str, str]:
    """Prefix and suffix of the temporary file :func:`atomic_write` writes next to ``target``
    (``.<name>.XXXXXXXX.tmp``): a name the file system takes may still be too long for it."""
    return f".{target.name}.", ".tmp"


def _atomic_write(given: Path, write: Callable[[IO[bytes]], object]) -> Path:
    """:func:`atomic_write` without the naming of its errors."""
    target = Path(os.path.realpath(given)) if given.is_symlink() else given
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        with open(target, "wb") as fh:  # a device or FIFO: never replace it
            write(fh)
        return given
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix, suffix = temporary_affixes(target)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=target.parent)
    try:
        os.chmod(tmp, _mode_for(target))
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return given


def parent_in_the_way(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be written for its parents, or None: the nearest existing parent is not a
    folder, a parent is a symbolic link to nothing, or a ``..`` follows a folder that does not exist
    (``ny/../r.json``: making the parents would leave ``ny`` behind).

    Writing ``path`` (or making its parents) then fails with "Not a directory" or "File exists" (a
    dangling link is there, its folder is not); commands refuse such an output before any work,
    naming the parent.
    """
    parents = list(Path(path).parents)
    for parent in parents:
        if parent.is_symlink() and not parent.exists():
            return f"{parent} is a symbolic link to {os.readlink(parent)}, which does not exist"
        if parent.exists():
            if not parent.is_dir():
                return f"{parent} is a file, not a folder"
            break
    # Making the parents of ny/../r.json would leave ny behind.
    dotdot = [parent for parent in parents if parent.name == ".." and not parent.parent.is_dir()]
    if dotdot:
        missing = next(parent for parent in reversed(parents) if not parent.exists())  # the outermost
        return f"{dotdot[-1]} is no folder: {missing} does not exist"
    return None


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write bytes atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically (see :func:`atomic_write`).

    Raises:
        TypeError: ``text`` is not a string.
    """
    if not isinstance(text, str):
        raise TypeError(f"atomic_write_text needs str, got {type(text).__name__}")
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_document(kind: str, payload: dict[str, Any], version: int = FORMAT_VERSION) -> dict[str, Any]:
    """``payload`` with ``"format": "fkcal.<kind>/<version>"`` as its first key."""
    return {"format": f"fkcal.{kind}/{version}", **{k: v for k, v in payload.items() if k != "format"}}


def json_text(kind: str, payload: dict[str, Any], sort_keys: bool = False, compact: bool = False) -> str:
    """The JSON text of :func:`json_document` (non-finite floats become ``null``).

    Args:
        sort_keys: Sort the keys of every dict of ``payload``; ``"format"`` stays first.
        compact: One line, no indentation: several times faster (the C encoder) for
            documents of many rows.
    """
    doc = _finite(json_document(kind, _sorted(payload) if sort_keys else payload))
    indent = None if compact else 1
    return json.dumps(doc, indent=indent, allow_nan=False) + "\n"


def write_json(
    path: str | os.PathLike, kind: str, payload: dict[str, Any], sort_keys: bool = False, compact: bool = False
) -> Path:
    """Write a JSON document of ``kind`` atomically."""
    return atomic_write_text(path, json_text(kind, payload, sort_keys, compact))


_DH_ORDER = {"d": 0, "theta": 1, "a": 2, "alpha": 3, "b": 4, "beta": 5}
_PARAMETER = re.compile(r"(d|theta|a|alpha|b|beta|C)([1-9][0-9]*)|ct_(x|y|z|r1|r2|r3)")
_CT_ORDER = ("x", "y", "z", "r1", "r2", "r3")


def _parameter_order(name: str) -> tuple[int, int, int]:
    """README's order of parameter names ("Parameter names"): per joint d, theta, a, alpha (b, beta
    of an extended last link, beta alone of Hayati's tilt), then C per joint, then ct_x ... ct_r3."""
    m = _PARAMETER.fullmatch(name)
    assert m is not None
    if m.group(3):
        return (2, 0, _CT_ORDER.index(m.group(3)))
    if m.group(1) == "C":
        return (1, int(m.group(2)), 0)
    return (0, int(m.group(2)), _DH_ORDER[m.group(1)])


def _sorted(obj: Any) -> Any:
    """Dicts at every depth with their keys sorted, as ``json.dumps(sort_keys=True)``
    writes them; applied before :func:`json_document`, so ``"format"`` stays first. A dict
    keyed by parameter names only keeps README's parameter order (d1 theta1 a1 alpha1 ... C1
    ... ct_x ... ct_r3), as every output promises."""
    if isinstance(obj, dict):
        if obj and all(isinstance(k, str) and _PARAMETER.fullmatch(k) for k in obj):
            return {k: _sorted(obj[k]) for k in sorted(obj, key=_parameter_order)}
        return {k: _sorted(obj[k]) for k in sorted(obj)}
    if isinstance(obj, list | tuple):
        return [_sorted(v) for v in obj]
    return obj


def _finite(obj: Any) -> Any:
    """JSON has no inf or NaN: write them as null (an unidentifiable sigma is ``null``)."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj
