"""A B-scan picture with what the localization found: surface points and fitted axis."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from calib.io import atomic_write_bytes
from calib.oct.localize import Localization
from calib.oct.surface import SurfaceOptions, extract_surface
from calib.oct.volume import OCTVolume


def bscan_overlay_png(vol: OCTVolume, loc: Localization, path: str | os.PathLike,
                      surface: SurfaceOptions | None = None) -> Path:
    """Write the B-scan nearest the tip (depth down, A-lines across) with the surface
    points of that B-scan in green, the fitted axis in red and the tip as a yellow dot.

    Returns:
        The path written (atomically).
    """
    b = vol.shape[0] // 2
    if loc.detected:
        b = int(np.clip(np.rint(vol.to_index(loc.tip_m[None])[0, 0]), 0, vol.shape[0] - 1))
    img = cv2.cvtColor(np.ascontiguousarray(vol.volume[b].T), cv2.COLOR_GRAY2BGR)  # (n_z, n_a)
    cloud = extract_surface(vol, surface or SurfaceOptions())
    on = cloud.index[:, 0] == b
    for _, a, k in np.rint(cloud.index[on]).astype(int):
        cv2.circle(img, (int(a), int(k)), 1, (0, 200, 0), -1)
    if loc.detected:
        ends = np.array([loc.tip_m - 3e-3 * loc.axis_m, loc.tip_m])
        (_, a0, k0), (_, a1, k1) = vol.to_index(ends)
        cv2.line(img, (int(a0), int(k0)), (int(a1), int(k1)), (0, 0, 255), 1)
        cv2.circle(img, (int(a1), int(k1)), 3, (0, 255, 255), -1)
    return write_png(path, img)


def write_png(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Write an image as PNG atomically (:func:`calib.io.atomic_write_bytes`).

    Raises:
        OSError: OpenCV could not encode the image, or the file could not be written.
    """
    path = Path(path)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: could not encode the PNG")
    atomic_write_bytes(path, buf.tobytes())
    return path
