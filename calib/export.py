"""The calibrated robot file: a result's identified DH/EDH and C values in ``robot.toml`` form.

The output is the robot file the calibration started from with every kinematic and
compliance parameter replaced by the result's value (tools, limits and the measurement
spec unchanged), and a header saying where it came from, so that a partial calibration,
a design (``--prior``) or a validation can start from it.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from calib.errors import RobotFileError
from calib.parameters import NEGATIVE_C_SIGMAS, ParameterLayout
from calib.prior import Prior, PriorError
from calib.robot import MAX_ANGLE_RAD, Robot, robot_to_toml
from calib.urdf_export import COMPLIANCE_NOTE, MJCF_TEMPLATE_COMPLIANCE_NOTE, compliance_note
from calib.urdf_template import BASE_POSE_START

if TYPE_CHECKING:
    from calib.urdf_template import TemplateExport


def calibrated_robot(robot: Robot, prior: Prior) -> Robot:
    """``robot`` with the prior's DH/EDH and C values.

    Args:
        robot: The robot file the result was calibrated from.
        prior: The result (:func:`calib.prior.load_prior`).

    Raises:
        PriorError: not a result, or one with another number of parameters than ``robot``'s.
    """
    if not isinstance(prior, Prior):
        raise PriorError(f"expected a calib.Prior (calib.prior.load_prior), got {type(prior).__name__}")
    prior.check_robot(robot)
    layout = ParameterLayout.for_robot(robot)
    value = dict(zip(layout.names, prior.beta, strict=True))
    joints = []
    for i, j in enumerate(robot.joints, start=1):
        changes: dict[str, Any] = {k: float(value[f"{k}{i}"]) for k in ("d", "theta", "a", "alpha")}
        if j.extended:
            changes["b"] = float(value[f"b{i}"])
        if j.beta is not None:
            changes["beta"] = float(value[f"beta{i}"])
        if j.compliance:
            changes["C"] = float(value[f"C{i}"])
        for key in ("theta", "alpha", "beta"):
            # The same rotation a turn nearer zero: a nominal theta of -6.283 (a robot file's |x| <= 2 pi)
            # calibrated to -6.287 had made a robot no file or export could hold (the review audit).
            if key in changes and abs(changes[key]) > MAX_ANGLE_RAD:
                changes[key] = math.remainder(changes[key], 2 * math.pi)
        try:
            joints.append(replace(j, **changes))
        except RobotFileError as err:
            raise PriorError(f"{prior.source}: joint {i}: {err}") from None
    return replace(robot, joints=tuple(joints))


EXPORTED_AS_ZERO = "Compliance exported as 0: "  # how each such note begins (PROVENANCE_STARTS)


def _exported_robot(robot: Robot, prior: Prior) -> tuple[Robot, list[str]]:
    """:func:`calibrated_robot`, with an identified compliance below zero within the noise exported as 0,
    and a note saying so; refused in every export format if it is below zero beyond the noise (no robot
    file, joint spring or URDF comment can stand for a negative C).

    A stiff joint's C is 0 within its sigma, and half the time below: README's own AR-607 example
    (seed 0) identified C6 = -1.8e-6 +- 6.7e-5 rad/(N m), and every export of it was refused, which
    broke README's chain at its export step (the README walk-through audit).

    Returns:
        The robot and one note per compliance set to 0.

    Raises:
        PriorError: naming the result file and the parameter.
    """
    out = calibrated_robot(robot, prior)
    notes = []
    joints = list(out.joints)
    for i, j in enumerate(out.joints, start=1):
        if j.compliance and j.C < 0:
            sigmas = _sigmas_below_zero(prior, f"C{i}", j.C)
            if sigmas > NEGATIVE_C_SIGMAS:  # not noise: the torques' sign (calib.identify's warning)
                raise PriorError(
                    f"{prior.source}: C{i} = {j.C:.3g} rad/(N m) is negative by {sigmas:.3g} sigma, and a robot model "
                    "holds C >= 0 (5.17): not noise about a stiff joint but torques of the opposite sign to fkcal's "
                    "(tau = -qfrc_bias, the torque the joint holds against the load); negate the tau columns and "
                    "recalibrate"
                )
            if sigmas == 0.0:  # no finite sigma: nothing says it is noise
                raise PriorError(
                    f"{prior.source}: C{i} = {j.C:.3g} rad/(N m) is negative and the result has no sigma for it, and "
                    f"a robot model holds C >= 0 (5.17); recalibrate with joint {i} compliance = false (or C{i} "
                    "among --fix)"
                )
            notes.append(f"{EXPORTED_AS_ZERO}C{i} = {j.C:.3g} rad/(N m) was identified, {sigmas:.2g} sigma below 0 "
                         f"(within the noise), exported as C{i} = 0 (a robot model holds C >= 0, 5.17)")
            joints[i - 1] = replace(j, C=0.0)
    return replace(out, joints=tuple(joints)), notes


def export_notes(robot: Robot, prior: Prior) -> list[str]:
    """What every export of ``prior`` notes in its file: the compliances it sets to 0 (:func:`_exported_robot`).

    Raises:
        PriorError: as the exports.
    """
    return _exported_robot(robot, prior)[1]


def _sigmas_below_zero(prior: Prior, name: str, value: float) -> float:
    """-value / sigma of a free parameter of the prior (0 without a finite sigma)."""
    if name not in prior.free or not prior.has_covariance:
        return 0.0
    k = prior.free.index(name)
    var = float(prior.covariance[k, k])
    return -value / math.sqrt(var) if math.isfinite(var) and var > 0 else 0.0


# How each line of :func:`provenance` (and the URDF's compliance comment) begins: a template that an
# earlier export wrote has such comments, which the new ones replace.
PROVENANCE_STARTS = ("Calibrated by fkcal from ", "Identified: ", "The device pose of that calibration ",
                     "T_cmm_base = ", COMPLIANCE_NOTE, MJCF_TEMPLATE_COMPLIANCE_NOTE, BASE_POSE_START,
                     EXPORTED_AS_ZERO)


def provenance(robot: Robot, prior: Prior) -> list[str]:
    """The lines (without comment markers) saying where a calibrated model came from."""
    layout = ParameterLayout.for_robot(robot)
    ct = ", ".join(f"{n} = {float(v)!r}" for n, v in zip(layout.names[layout.ct], prior.beta[layout.ct], strict=True))
    return [
        f"Calibrated by fkcal from {prior.source} (robot '{robot.name}').",
        f"Identified: {', '.join(n for n in prior.free if not n.startswith('ct_')) or 'none'}.",
        f"The device pose of that calibration (not part of a robot file): {ct}",
        "T_cmm_base = " + json.dumps(prior.T_cmm_base.tolist()),
    ]


def calibrated_robot_toml(robot: Robot, prior: Prior) -> str:
    """The text of the calibrated ``robot.toml``, with a provenance header.

    Raises:
        PriorError: an identified compliance is negative beyond the noise (:func:`_exported_robot`).
    """
    exported, notes = _exported_robot(robot, prior)
    header = [f"# {line}" for line in provenance(robot, prior) + notes] + [""]
    return "\n".join(header) + robot_to_toml(exported)


def calibrated_robot_urdf(robot: Robot, prior: Prior) -> str:
    """The calibrated robot as URDF (rigid: URDF has no compliance), with provenance comments."""
    from calib.urdf_export import robot_to_urdf

    exported, notes = _exported_robot(robot, prior)
    return robot_to_urdf(exported, provenance(robot, prior) + notes)


def calibrated_template_urdf(robot: Robot, prior: Prior, template: str, base: str, tip: str,
                             parallel_tol: float, folder: str | None = None) -> TemplateExport:
    """The calibrated robot written into the URDF the robot file was imported from (rigid, like
    :func:`calibrated_robot_urdf`; C in a comment), with provenance comments; ``folder``: where it
    will be written (its relative mesh paths rebased there; None: beside the template).

    Raises:
        PriorError: an identified compliance is negative beyond the noise (:func:`_exported_robot`).
        UrdfError: the template is not the robot file's URDF (:mod:`calib.urdf_template`).
    """
    from calib.urdf_template import calibrated_template_urdf as into_template

    calibrated, notes = _exported_robot(robot, prior)
    header = provenance(robot, prior) + notes
    if (note := compliance_note(calibrated)) is not None:
        header.append(note)
    return into_template(template, base, tip, robot, calibrated, header, parallel_tol=parallel_tol,
                         replaces=PROVENANCE_STARTS, folder=folder, T_cmm_frame0=prior.T_cmm_base)


def calibrated_template_mjcf(robot: Robot, prior: Prior, template: str, base: str, tip: str,
                             parallel_tol: float, folder: str | None = None) -> TemplateExport:
    """The calibrated robot written into the MJCF the robot file was imported from (rigid: the
    template's joints unchanged, C in a comment), with provenance comments; ``folder``: where it
    will be written (its relative paths rebased there; None: beside the template).

    Raises:
        PriorError: an identified compliance is negative beyond the noise (:func:`_exported_robot`).
        MjcfError: the template is not the robot file's MJCF (:mod:`calib.mjcf_template`).
    """
    from calib.mjcf_template import calibrated_template_mjcf as into_template

    calibrated, notes = _exported_robot(robot, prior)
    header = provenance(robot, prior) + notes
    if (note := compliance_note(calibrated, MJCF_TEMPLATE_COMPLIANCE_NOTE)) is not None:
        header.append(note)
    return into_template(template, base, tip, robot, calibrated, header, parallel_tol=parallel_tol,
                         replaces=PROVENANCE_STARTS, folder=folder, T_cmm_frame0=prior.T_cmm_base)


def calibrated_robot_mjcf(robot: Robot, prior: Prior) -> str:
    """The calibrated robot as MJCF (compliance as joint springs), with provenance comments."""
    from calib.mjcf_export import robot_to_mjcf

    exported, notes = _exported_robot(robot, prior)
    return robot_to_mjcf(exported, provenance(robot, prior) + notes)
