"""OCT volume scans: the in-memory type and the ``.npz`` file contract.

See docs/oct-volume-format.md. Sample (i, j, k) sits in the device frame {m} at
``origin_m + i*spacing_m[0]*e[axes[0]] + j*spacing_m[1]*e[axes[1]] + k*spacing_m[2]*e[axes[2]]``;
index 2 is depth along the (parallel) A-lines.
"""

from __future__ import annotations

import os
import tokenize
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from calib.io import atomic_write
from calib.oct.errors import VolumeError
from calib.robot import MAX_ABS

KEYS = ("volume", "spacing_m", "origin_m", "axes")
DEFAULT_AXES = (1, 0, 2)  # B-scans along y, A-lines along x, depth along z
# Largest array a member may claim before anything is allocated [bytes]: 64x the
# 64 MiB of a 256 x 256 x 1024 scan.
MAX_MEMBER_BYTES = 4 * 2**30
# zlib level of saved files: level 1 writes a typical scan ~7x faster than numpy's
# savez_compressed (level 6) for a file a few per cent larger.
COMPRESS_LEVEL = 1


@dataclass(frozen=True)
class OCTVolume:
    """One volume scan (V-scan).

    Attributes:
        volume: 8-bit log-scaled intensity, uint8, shape (n_b, n_a, n_z): B-scans x
            A-lines x depth samples. Not copied.
        spacing_m: Sample spacing along (B-scan, A-line, depth) index, shape (3,) [m].
        origin_m: Position of sample (0, 0, 0) in {m}, shape (3,) [m].
        axes: The {m} axis each index runs along, a permutation of (0, 1, 2), shape (3,).
    """

    volume: np.ndarray
    spacing_m: np.ndarray
    origin_m: np.ndarray
    axes: np.ndarray = DEFAULT_AXES  # type: ignore[assignment]  # a tuple, made an array in __post_init__

    def __post_init__(self):
        spacing, origin, axes = _checked(self.volume, self.spacing_m, self.origin_m, self.axes, "OCTVolume")
        object.__setattr__(self, "spacing_m", spacing)
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "axes", axes)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(n_b, n_a, n_z)."""
        return self.volume.shape

    @property
    def index_to_m(self) -> np.ndarray:
        """Row r is the {m} displacement of one step of index r, shape (3, 3) [m]."""
        M = np.zeros((3, 3))
        M[np.arange(3), self.axes] = self.spacing_m
        return M

    def to_m(self, index: np.ndarray) -> np.ndarray:
        """Points in {m} of (fractional) sample indices.

        Args:
            index: (i, j, k) indices, shape (n, 3) or (3,) [samples].

        Returns:
            Positions in {m}, same shape [m].
        """
        return self.origin_m + np.asarray(index, dtype=float) @ self.index_to_m

    def to_index(self, points_m: np.ndarray) -> np.ndarray:
        """Fractional sample indices of points in {m}; the inverse of :meth:`to_m`.

        Args:
            points_m: Positions in {m}, shape (n, 3) or (3,) [m].

        Returns:
            (i, j, k) indices, same shape [samples].
        """
        rel = np.asarray(points_m, dtype=float) - self.origin_m
        return rel[..., self.axes] / self.spacing_m


def load_volume(path: str | os.PathLike) -> OCTVolume:
    """Read a volume file (``numpy.load(..., allow_pickle=False)``).

    Args:
        path: The ``.npz`` file.

    Returns:
        The volume.

    Raises:
        VolumeError: the file is missing or a folder, not an npz archive, corrupt, lacks a key,
            holds pickled objects, or a key has the wrong dtype, shape or values.
    """
    path = Path(path)
    if path.is_dir():
        raise VolumeError(f"{path}: is a folder; expected a volume .npz file")
    if not path.is_file():
        raise VolumeError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise VolumeError(f"{path}: not an npz archive (write it with numpy.savez_compressed)")
    arrays = {}
    try:
        _check_member_sizes(path)
        _check_volume_dtype_first(path)
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in KEYS if k not in npz.files]
            if missing:
                raise VolumeError(
                    f"{path}: missing key {missing[0]!r} (has {', '.join(npz.files) or 'none'}; "
                    f"needs {', '.join(KEYS)})"
                )
            for key in KEYS:
                try:
                    arrays[key] = npz[key]
                except HEADER_ERRORS as err:
                    if "pickle" in str(err).lower() or "object" in str(err).lower():
                        raise VolumeError(
                            f"{path}: key {key!r} holds pickled Python objects; expected a plain "
                            f"numeric array"
                        ) from None
                    raise VolumeError(f"{path}: key {key!r} is unreadable ({' '.join(str(err).split())})") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError) as err:
        # RuntimeError: an encrypted member, or (NotImplementedError) a compression method
        # zipfile lacks, such as Deflate64
        raise VolumeError(f"{path}: cannot read the npz archive ({' '.join(str(err).split())}; "
                          f"write it with numpy.savez_compressed)") from None
    _check_dtypes({key: arrays[key].dtype for key in KEYS}, str(path))
    try:
        return OCTVolume(arrays["volume"], arrays["spacing_m"], arrays["origin_m"], arrays["axes"])
    except VolumeError as err:
        raise VolumeError(str(err).replace("OCTVolume", str(path), 1)) from None


# What numpy raises on a malformed .npy header: its dictionary is parsed by tokenize and ast.
HEADER_ERRORS = (ValueError, SyntaxError, TypeError, tokenize.TokenError)


def _check_volume_dtype_first(path: Path) -> None:
    """Refuse a volume of another dtype than uint8 from its .npy header, before its data is
    read (a float64 volume of a simulator scan's size took 622 MB to refuse; the OCT audit).
    What the header cannot tell (no member, an unreadable header) is left to the full read."""
    try:
        with zipfile.ZipFile(path) as zf:
            name = "volume.npy" if "volume.npy" in zf.namelist() else "volume"  # np.load takes either
            with zf.open(name) as fh:
                version = np.lib.format.read_magic(fh)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                _, _, dtype = read(fh)
    except (KeyError, OSError, zipfile.BadZipFile, zlib.error, EOFError, RuntimeError, *HEADER_ERRORS):
        return
    if not dtype.hasobject:  # pickled objects: refused by the read, unread
        _check_dtypes({"volume": dtype}, str(path))


def _check_member_sizes(path: Path) -> None:
    """Refuse members whose npy header claims more data than the member or the limit holds.

    ``np.load`` allocates the array a header claims before reading it, so a forged
    header of 10^15 voxels would end in MemoryError; here only the headers are read.

    Raises:
        VolumeError: a claimed array exceeds :data:`MAX_MEMBER_BYTES` or the member's
            uncompressed size, or a header is malformed.
        zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError: an unreadable,
            encrypted or unsupported archive.
    """
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            key = info.filename.removesuffix(".npy")
            if key not in KEYS:  # (np.load reads a member named without .npy too)
                continue
            with zf.open(info) as fh:
                try:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                    else:
                        continue  # 3.0 (utf-8 field names): never a plain numeric array; np.load decides
                except HEADER_ERRORS as err:
                    raise VolumeError(f"{path}: key {key!r} is unreadable ({' '.join(str(err).split())})") from None
                if dtype.hasobject:
                    continue  # np.load refuses pickles with its own message
                claimed = dtype.itemsize
                for n in shape:
                    claimed *= int(n)
                stored = info.file_size - fh.tell()
                if claimed > MAX_MEMBER_BYTES:
                    raise VolumeError(
                        f"{path}: key {key!r} claims shape {tuple(shape)} ({claimed:.3g} bytes), over the "
                        f"{MAX_MEMBER_BYTES / 2**30:g} GiB limit per array"
                    )
                if claimed > stored:
                    raise VolumeError(
                        f"{path}: key {key!r} claims shape {tuple(shape)} ({claimed} bytes) but holds {stored} bytes"
                    )


def save_volume(path: str | os.PathLike, vol: OCTVolume) -> None:
    """Write a volume file atomically (temporary file in the same folder, then rename).

    The file is written under exactly ``path`` (no ``.npz`` is appended): a zip of one
    ``.npy`` member per key, deflated at level :data:`COMPRESS_LEVEL` (what
    ``numpy.savez_compressed`` writes, at a faster level), read by ``numpy.load``.

    Args:
        path: Target file.
        vol: The volume.

    Raises:
        VolumeError: ``vol`` is not an :class:`OCTVolume`.
        OSError: the folder is not writable.
    """
    if not isinstance(vol, OCTVolume):
        raise VolumeError(f"save_volume needs an OCTVolume, got {type(vol).__name__}")
    members = {
        "volume": vol.volume,
        "spacing_m": vol.spacing_m.astype(np.float64),
        "origin_m": vol.origin_m.astype(np.float64),
        "axes": vol.axes.astype(np.int64),
    }
    atomic_write(path, lambda fh: write_npz(fh, members))


def write_npz(fh: IO[bytes], arrays: Mapping[str, np.ndarray], compresslevel: int = COMPRESS_LEVEL) -> None:
    """Write arrays as an ``.npz`` archive (``numpy.savez_compressed``'s layout) at a chosen level.

    ``numpy.savez_compressed`` always deflates at zlib's default level 6; level 1 is
    several times faster on OCT volumes. ``numpy.load`` reads the result.

    Args:
        fh: Binary file object open for writing (not closed here).
        arrays: Member name (without ``.npy``) -> array; no object arrays.
        compresslevel: zlib level 0-9.

    Raises:
        ValueError: an array holds Python objects.
    """
    with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel) as zf:
        for key, arr in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)


def _check_dtypes(dtypes: dict[str, np.dtype], where: str) -> None:
    """The file contract's dtypes (of the keys given): uint8 volume, floating spacing/origin,
    integer axes."""
    expected = {"volume": ("uint8", "u"), "spacing_m": ("float64", "f"), "origin_m": ("float64", "f"),
                "axes": ("int64", "iu")}
    for key, dtype in dtypes.items():
        name, kinds = expected[key]
        ok = dtype == np.uint8 if key == "volume" else dtype.kind in kinds
        if not ok:
            raise VolumeError(f"{where}: key {key!r} has dtype {dtype}, expected {name}")


def _checked(volume, spacing, origin, axes, where: str):
    """Validated (spacing, origin, axes) as read-only float64/float64/int64 arrays."""
    if not isinstance(volume, np.ndarray) or volume.dtype != np.uint8:
        got = volume.dtype if isinstance(volume, np.ndarray) else type(volume).__name__
        raise VolumeError(f"{where}: volume has dtype {got}, expected uint8")
    if volume.ndim != 3:
        raise VolumeError(f"{where}: volume has shape {volume.shape}, expected (n_b, n_a, n_z)")
    out: list[np.ndarray] = []
    for key, value in (("spacing_m", spacing), ("origin_m", origin)):
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise VolumeError(f"{where}: {key} is not numeric, expected 3 floats [m]") from None
        if a.shape != (3,):
            raise VolumeError(f"{where}: {key} has shape {a.shape}, expected (3,)")
        if not np.all(np.isfinite(a)):
            raise VolumeError(f"{where}: {key} is not finite: {a.tolist()}")
        if np.abs(a).max() > MAX_ABS:  # beyond it the cloud's covariance overflows or loses the tool
            raise VolumeError(f"{where}: {key} is not a plausible length: {a.tolist()} (|x| <= {MAX_ABS:g} m)")
        out.append(a)
    if not np.all(out[0] > 0):
        raise VolumeError(f"{where}: spacing_m must be positive, got {out[0].tolist()}")
    ax = np.asarray(axes)
    if ax.shape != (3,):
        raise VolumeError(f"{where}: axes has shape {ax.shape}, expected (3,)")
    try:
        ax_int = ax.astype(np.int64)
    except (TypeError, ValueError):
        raise VolumeError(f"{where}: axes must be a permutation of (0, 1, 2), got {ax.tolist()}") from None
    if not np.array_equal(ax_int, ax) or sorted(ax_int.tolist()) != [0, 1, 2]:
        raise VolumeError(f"{where}: axes must be a permutation of (0, 1, 2), got {ax.tolist()}")
    out.append(ax_int)
    for a in out:
        a.setflags(write=False)
    return tuple(out)
