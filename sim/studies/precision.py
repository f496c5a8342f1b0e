"""The OCT precision test of thesis 7.1.1: repeated scans of a fixed tool with fresh noise."""

from __future__ import annotations

import math
from dataclasses import asdict, replace

import numpy as np

from calib.errors import CalibError
from calib.metrics import angle_between
from calib.oct import localize_each
from sim.devices.oct import OCTDevice
from sim.devices.oct_medium import BACKGROUNDS, eye_wall
from sim.devices.oct_render import tool_pose

# --background tissue: the eye wall's nearest point 1 mm below the tool's lowest point, under
# the tip (assumed: the tool clamped above an eye or eye phantom, as on the bench of 7.1.1)
TISSUE_CLEARANCE_M = 1e-3


def precision_test(n: int = 30, seed: int = 0, phi_deg: float = 67.0, device: OCTDevice | None = None,
                   background: str = "none") -> dict:
    """Thesis 7.1.1: ``n`` scans of a fixed tool with fresh noise.

    The tool tip sits at the scan centre with its axis ``phi_deg`` from the lens axis
    (the IRISS cube's typical angle). Scatter is about the mean of the n estimates;
    bias compares that mean with the true tip (the apex of the mesh) and axis. The
    same scans are also localized with the other tip model, for comparison.

    Args:
        n: Number of scans.
        seed: Seed of the scans' speckle and noise.
        phi_deg: Tool axis to lens axis [deg].
        device: The OCT; default :class:`sim.devices.oct.OCTDevice`.
        background: "none" (the tool in air) or "tissue": the eye wall of
            :func:`sim.devices.oct_medium.eye_wall` :data:`TISSUE_CLEARANCE_M` below the
            tool (replacing the device's medium).

    Returns:
        ``tip_scatter_rms_m``, ``axis_scatter_rms_rad``, ``tip_bias_m``,
        ``axis_bias_rad``, ``n`` (scans that detected the tool and are not POOR: the readings
        the device keeps), ``n_poor`` (detected but POOR, left out), ``n_scans``, ``tip_model``, the tip bias
        split along and across the axis (the figures None when no scan detected the tool),
        ``other_tip_model`` with the same figures, ``background`` and ``medium`` (its
        settings, or None).
    """
    if background not in BACKGROUNDS:
        raise CalibError(f"background: expected one of {', '.join(BACKGROUNDS)}, got '{background}'")
    device = device or OCTDevice()
    model = device.localization.tip_model
    other = "hemisphere" if model == "thesis" else "thesis"
    rng = np.random.default_rng(seed)
    T = tool_pose(np.array(device.settings.center_m), math.radians(phi_deg), psi_rad=math.radians(30.0))
    if background == "tissue":
        lowest = float((device.mesh.vertices @ T[2, :3] + T[2, 3]).max())
        device = replace(device, medium=eye_wall((T[0, 3], T[1, 3], lowest + TISSUE_CLEARANCE_M)))
    results: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {model: [], other: []}
    poor = dict.fromkeys(results, 0)
    for _ in range(n):
        vol = device.scan(T, rng)
        for name, loc in localize_each(vol, device.localization, tuple(results)).items():
            if loc.detected and loc.poor:  # a reading the device drops (OCTDevice.reading)
                poor[name] += 1
            elif loc.detected:
                results[name].append((loc.tip_m, loc.axis_m))
    out = _scatter(results[model], T, n, phi_deg) | {"n_poor": poor[model]}
    out["tip_model"] = model
    out["other_tip_model"] = {"tip_model": other, **_scatter(results[other], T, n, phi_deg), "n_poor": poor[other]}
    out["background"] = background
    out["medium"] = None if device.medium is None else asdict(device.medium)
    return out


SCATTER_KEYS = ("tip_scatter_rms_m", "axis_scatter_rms_rad", "tip_bias_m", "tip_bias_along_axis_m",
                "tip_bias_across_axis_m", "axis_bias_rad")


def _scatter(found: list, T: np.ndarray, n: int, phi_deg: float) -> dict:
    true_tip, true_axis = T[:3, 3], T[:3, 2]
    if not found:  # every figure of the contract, null: nothing to measure
        return {"n": 0, "n_scans": n, "phi_deg": phi_deg} | dict.fromkeys(SCATTER_KEYS)
    tips = np.array([f[0] for f in found])
    axes = np.array([f[1] for f in found])
    mean_tip = tips.mean(axis=0)
    mean_axis = axes.mean(axis=0)
    mean_axis /= np.linalg.norm(mean_axis)
    bias = mean_tip - true_tip
    along = float(bias @ true_axis)
    return {
        "n": int(len(tips)),
        "n_scans": n,
        "phi_deg": phi_deg,
        "tip_scatter_rms_m": float(np.sqrt(np.mean(np.sum((tips - mean_tip) ** 2, axis=1)))),
        "axis_scatter_rms_rad": float(np.sqrt(np.mean(angle_between(axes, mean_axis[None]) ** 2))),
        "tip_bias_m": float(np.linalg.norm(bias)),
        "tip_bias_along_axis_m": along,
        "tip_bias_across_axis_m": float(np.linalg.norm(bias - along * true_axis)),
        "axis_bias_rad": float(angle_between(mean_axis, true_axis)),
    }
