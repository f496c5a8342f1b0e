"""Optimal experiment design for forward-kinematics calibration (thesis chapter 4, 7.1, 7.2.2).

Derivations and a worked example: docs/design.md.

* :mod:`calib.design.information`: per-pose Fisher information with encoder noise;
* :mod:`calib.design.criteria`: D, A, E on scaled parameters, sensitivities;
* :mod:`calib.design.relaxed`: relaxed pool problem (4.8) with its equivalence-theorem gap;
* :mod:`calib.design.exact`: efficient rounding and Fedorov exchange;
* :mod:`calib.design.constraints`: design.toml and C(q) (7.4, 7.5, facing cone);
* :mod:`calib.design.spread`: the spread term and smooth clip (7.7, 7.8);
* :mod:`calib.design.sampler`: random feasible poses;
* :mod:`calib.design.pointwise`: point-by-point search (4.9, 7.1);
* :mod:`calib.design.io`: pool and poses CSV, priors;
* :mod:`calib.design.api`: :func:`design` and :class:`DesignResult`.
"""

from calib.design.api import FORMAT, DesignResult, design, resolve_fixed
from calib.design.constraints import Constraints, Facing, ToolAngle, Workspace, constraints_from_dict, load_constraints
from calib.design.criteria import Criterion, d_efficiency, log_det, reference_scale
from calib.design.errors import DesignError, SingularDesignError
from calib.design.exact import efficient_rounding, exact_design
from calib.design.information import Candidates, InformationModel, PoseFeatures
from calib.design.io import (
    load_pool,
    poses_csv,
    prior_from_ct,
    prior_from_registration,
    prior_from_result,
    write_poses,
)
from calib.design.pointwise import PointwiseResult, pointwise_design
from calib.design.relaxed import RelaxedResult, solve_relaxed
from calib.design.sampler import sample_feasible
from calib.design.spread import Spread, clip, clip_slope

__all__ = [
    "FORMAT",
    "Candidates",
    "Constraints",
    "Criterion",
    "DesignError",
    "DesignResult",
    "Facing",
    "InformationModel",
    "PointwiseResult",
    "PoseFeatures",
    "RelaxedResult",
    "SingularDesignError",
    "Spread",
    "ToolAngle",
    "Workspace",
    "clip",
    "clip_slope",
    "constraints_from_dict",
    "d_efficiency",
    "design",
    "efficient_rounding",
    "exact_design",
    "load_constraints",
    "load_pool",
    "log_det",
    "pointwise_design",
    "poses_csv",
    "prior_from_ct",
    "prior_from_registration",
    "prior_from_result",
    "reference_scale",
    "resolve_fixed",
    "sample_feasible",
    "solve_relaxed",
    "write_poses",
]
