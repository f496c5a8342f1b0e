"""A B-scan picture with what the localization found: surface points and fitted axis."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from calib.io import atomic_write_bytes
from calib.oct.background import separate_background
from calib.oct.errors import LocalizationError
from calib.oct.localize import Localization, LocalizationOptions, corrected
from calib.oct.surface import extract_surface
from calib.oct.volume import OCTVolume


def bscan_overlay_png(vol: OCTVolume, loc: Localization, path: str | os.PathLike,
                      options: LocalizationOptions | None = None) -> Path:
    """Write the B-scan nearest the tip (depth down, A-lines across) with the surface
    points of that B-scan in green (those of a background surface in blue, with the
    fitted background surface as a blue line), the fitted axis in red and the tip as a
    yellow dot.

    Args:
        vol: The volume.
        loc: Its localization.
        path: Output file (.png).
        options: The localization's settings (surface extraction and background); None: the defaults.

    Returns:
        The path written (atomically).
    """
    b = vol.shape[0] // 2
    if loc.detected:
        b = int(np.clip(np.rint(vol.to_index(loc.tip_m[None])[0, 0]), 0, vol.shape[0] - 1))
    img = cv2.cvtColor(np.ascontiguousarray(vol.volume[b].T), cv2.COLOR_GRAY2BGR)  # (n_z, n_a)
    options = options or LocalizationOptions()
    cloud = extract_surface(corrected(vol, options)[0], options.surface)  # the localization's own surface
    try:
        sep = separate_background(cloud.index, vol.spacing_m, vol.shape, options.background, options.min_points)
        tool = sep.tool
        if sep.found:  # the fitted background surface along this B-scan
            a = np.arange(vol.shape[1])
            k = sep.depth_m(np.column_stack([np.full(a.size, b), a]) * vol.spacing_m[:2]) / vol.spacing_m[2]
            line = np.column_stack([a, np.rint(k)]).astype(np.int32)
            cv2.polylines(img, [line], False, (255, 0, 0), 1)
    except LocalizationError:  # a background and nothing above it
        tool = np.zeros(cloud.n_points, bool)
    on = cloud.index[:, 0] == b
    for (_, a_j, k_j), is_tool in zip(np.rint(cloud.index[on]).astype(int), tool[on], strict=True):
        cv2.circle(img, (int(a_j), int(k_j)), 1, (0, 200, 0) if is_tool else (200, 80, 0), -1)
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
