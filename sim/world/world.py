"""What only the simulated world knows (``world.toml``): the true geometry, link
inertias, joint stiffnesses, payloads, the measuring device and unmodeled errors.

All values SI. The true kinematic parameters are the robot file's nominal values plus
the ``[truth]`` deviations; DH parameters listed in ``canonical`` have no physical
meaning for this robot (a frame placement the DH convention leaves free, 5.3) and the
truth is expressed with them at nominal: every physical robot has such an equivalent
parameterization.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib.errors import CalibError
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import Robot, check_file_format, read_toml
from sim.devices import Device, IdealPZ, Tracker
from sim.world.settings import ExperimentError, ExperimentSettings, parse_experiment


class WorldFileError(CalibError):
    """``world.toml`` is malformed or inconsistent with the robot."""


@dataclass(frozen=True)
class Link:
    """Inertia and collision shape of one link (the body after joint i).

    Attributes:
        mass: [kg].
        com: Centre of mass in the link's DH frame, shape (3,) [m].
        inertia: Principal moments about the centre of mass, shape (3,) [kg m^2].
        radius: Capsule radius of the link geometry [m].
    """

    mass: float
    com: np.ndarray
    inertia: np.ndarray
    radius: float


@dataclass(frozen=True)
class Unmodeled:
    """Error sources the calibration model does not contain.

    Attributes:
        transmission_amplitude: Per joint amplitude of a cyclic transmission error
            e_i(q) = A_i sin(n_i q_i + phase_i) between encoder and link [rad or m].
        transmission_harmonic: n_i per joint [1/rad; 1/m for a prismatic joint].
        tool_offset_sigma_m: 1-sigma machining error of each tool mount position [m].
        torque_gain_sigma: 1-sigma relative gain error of each joint's torque reading.
    """

    transmission_amplitude: np.ndarray
    transmission_harmonic: np.ndarray
    tool_offset_sigma_m: float = 0.0
    torque_gain_sigma: float = 0.0

    @classmethod
    def none(cls, n_joints: int) -> Unmodeled:
        return cls(np.zeros(n_joints), np.ones(n_joints))


@dataclass(frozen=True)
class World:
    """The simulated world of one robot.

    Attributes:
        deviations: Parameter name -> true minus nominal value [SI].
        compliance: True C_i per joint (0 for rigid) [rad/(N m)]; stiffness 1/C_i.
        canonical: DH parameters held at nominal in the truth (see module docstring).
        T_cmm_base: True pose of the robot base in the device frame, shape (4, 4).
        device: The measuring device.
        links: One per joint.
        payload_weights_n: Payloads hung at the flange [N].
        payload_xyz: Payload centre of mass in the flange frame [m].
        gravity: [m/s^2], world frame = robot base frame.
        unmodeled: Unmodeled error sources ("default"); ``Unmodeled.none`` removes them.
        random_sigma: Parameter kind -> 1-sigma of deviations drawn by ``--truth random``.
        experiment: Settings of the scene's experiment (:mod:`sim.world.settings`), or None.
        tool_shaft: (length, radius) of an instrument shaft along -z of the flange, or None.
        cartridges: Exchangeable tool cartridges: name -> deviations of the links they
            carry, replacing every deviation of those joints (7.2).
        tool_mesh: File name of the tool's mesh in ``assets_dir`` (tool frame), drawn as
            the tool geom of the MuJoCo scene, or None.
        assets_dir: The scene's ``assets/`` folder (set by :func:`load_world`).
    """

    deviations: dict[str, float]
    compliance: np.ndarray
    canonical: tuple[str, ...]
    T_cmm_base: np.ndarray
    device: Device
    links: tuple[Link, ...]
    payload_weights_n: tuple[float, ...]
    payload_xyz: np.ndarray
    gravity: np.ndarray
    unmodeled: Unmodeled
    random_sigma: dict[str, float] = field(default_factory=dict)
    experiment: ExperimentSettings | None = None
    tool_shaft: tuple[float, float] | None = None  # (length, radius) [m] of a shaft behind the flange
    cartridges: dict[str, dict[str, float]] = field(default_factory=dict)
    tool_mesh: str | None = None  # STL in the scene's assets/ folder, shown at the flange
    assets_dir: Path | None = None

    def true_parameters(self, robot: Robot) -> np.ndarray:
        """The full true parameter vector (kinematics, C, CT) in the robot's layout."""
        layout = ParameterLayout.for_robot(robot)
        beta = layout.nominal(robot, self.T_cmm_base)
        idx = layout.index
        for name, dev in self.deviations.items():
            beta[idx[name]] += dev
        for i, j in enumerate(robot.joints, start=1):
            if j.compliance:
                beta[idx[f"C{i}"]] = self.compliance[i - 1]
        return beta

    def with_random_truth(self, robot: Robot, rng: np.random.Generator) -> World:
        """Deviations drawn with the magnitudes of ``random_sigma`` (``--truth random``)."""
        layout = ParameterLayout.for_robot(robot)
        devs = {}
        for name, kind in zip(layout.names, layout.kinds):
            if kind in ("length", "angle") and name not in self.canonical:
                devs[name] = float(rng.normal(0.0, self.random_sigma.get(kind, 0.0)))
        comp = self.compliance.copy()
        if "compliance" in self.random_sigma:
            for i, j in enumerate(robot.joints):
                if j.compliance and comp[i] > 0:
                    comp[i] = float(comp[i] * np.exp(rng.normal(0.0, self.random_sigma["compliance"])))
        return replace(self, deviations=devs, compliance=comp)

    def with_cartridge(self, name: str, robot: Robot) -> World:
        """The world after a tool exchange: the cartridge's links replace the current ones."""
        if name not in self.cartridges:
            raise WorldFileError(f"unknown cartridge '{name}'; the world defines {sorted(self.cartridges) or 'none'}")
        cart = self.cartridges[name]
        layout = ParameterLayout.for_robot(robot)
        joint = dict(zip(layout.names, layout.joint_of, strict=True))
        joints = {joint[n] for n in cart}
        kept = {n: v for n, v in self.deviations.items() if joint[n] not in joints}
        return replace(self, deviations={**kept, **cart})

    def without_unmodeled(self, robot: Robot) -> World:
        return replace(self, unmodeled=Unmodeled.none(robot.n_joints))


def _num(table: dict, key: str, where: str, default=None) -> float:
    if key not in table:
        if default is None:
            raise WorldFileError(f"{where}: missing key '{key}'")
        return float(default)
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise WorldFileError(f"{where}.{key}: expected a finite number, got {v!r}")
    return float(v)


def _vec(table: dict, key: str, where: str, n: int, default=None) -> np.ndarray:
    if key not in table:
        if default is None:
            raise WorldFileError(f"{where}: missing key '{key}'")
        return np.array(default, dtype=float)
    v = table[key]
    if not isinstance(v, list) or len(v) != n or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
    ):
        raise WorldFileError(f"{where}.{key}: expected a list of {n} finite numbers, got {v!r}")
    return np.array(v, dtype=float)


def _check_keys(table: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise WorldFileError(f"{where}: unknown key '{extra[0]}'; allowed keys are {sorted(allowed)}")


def world_from_dict(data: dict, robot: Robot, source: str = "world.toml") -> World:
    """Parse and validate ``world.toml`` tables against the robot.

    Raises:
        WorldFileError: naming ``source`` and the key.
    """
    try:
        return _world_from_dict(data, robot)
    except WorldFileError as err:
        raise WorldFileError(f"{source}: {err}") from None


def _world_from_dict(data: dict, robot: Robot) -> World:
    _check_keys(data, {"format", "gravity", "truth", "canonical", "compliance", "device", "link", "payload",
                       "unmodeled", "random_sigma", "experiment", "tool_shaft", "cartridge", "tool_mesh"}, "top level")
    check_file_format(data, WorldFileError)
    h = robot.n_joints
    layout = ParameterLayout.for_robot(robot)
    kin_names = [n for n, k in zip(layout.names, layout.kinds) if k in ("length", "angle")]
    truth = data.get("truth", {})
    if not isinstance(truth, dict):
        raise WorldFileError("truth: expected a table of deviations by parameter name")
    deviations = {}
    for name in truth:
        if name not in kin_names:
            raise WorldFileError(f"truth.{name}: not a DH parameter of this robot; expected one of {kin_names}")
        deviations[name] = _num(truth, name, "truth")
    canonical = data.get("canonical", [])
    if not isinstance(canonical, list) or any(n not in kin_names for n in canonical):
        raise WorldFileError(f"canonical: expected a list of DH parameter names from {kin_names}")
    for name in canonical:
        if deviations.get(name, 0.0) != 0.0:
            raise WorldFileError(f"truth.{name}: '{name}' is canonical (held at nominal); its deviation must be 0")
    comp_table = data.get("compliance", {})
    if not isinstance(comp_table, dict):
        raise WorldFileError("compliance: expected a table of C1..Cn [rad/(N m)]")
    compliance = np.zeros(h)
    for key in comp_table:
        if not (key.startswith("C") and key[1:].isdigit() and 1 <= int(key[1:]) <= h):
            raise WorldFileError(f"compliance.{key}: expected C1..C{h}")
        i = int(key[1:])
        if robot.joints[i - 1].kind != "revolute":
            raise WorldFileError(f"compliance.{key}: joint {i} is prismatic; only revolute joints have springs")
        compliance[i - 1] = _num(comp_table, key, "compliance")
        if compliance[i - 1] < 0:
            raise WorldFileError(f"compliance.{key}: expected C >= 0 [rad/(N m)], got {compliance[i - 1]}")

    dev = data.get("device")
    if not isinstance(dev, dict):
        raise WorldFileError("device: missing [device] table")
    kind = dev.get("kind")
    device: Device
    if kind == "tracker":
        _check_keys(dev, {"kind", "xyz", "euler_angles", "range_sigma_m", "range_sigma_per_m", "transverse_sigma_m",
                          "transverse_sigma_per_m", "acceptance_deg", "smr_radius_m"}, "device")
        t = Tracker()
        device = Tracker(
            range_sigma_m=_num(dev, "range_sigma_m", "device", t.range_sigma_m),
            range_sigma_per_m=_num(dev, "range_sigma_per_m", "device", t.range_sigma_per_m),
            transverse_sigma_m=_num(dev, "transverse_sigma_m", "device", t.transverse_sigma_m),
            transverse_sigma_per_m=_num(dev, "transverse_sigma_per_m", "device", t.transverse_sigma_per_m),
            acceptance_rad=math.radians(_num(dev, "acceptance_deg", "device", 30.0)),
            smr_radius_m=_num(dev, "smr_radius_m", "device", t.smr_radius_m),
        )
    elif kind == "ideal-pz":
        _check_keys(dev, {"kind", "xyz", "euler_angles", "sigma_p", "sigma_z"}, "device")
        d = IdealPZ()
        device = IdealPZ(_num(dev, "sigma_p", "device", d.sigma_p), _num(dev, "sigma_z", "device", d.sigma_z))
    else:
        raise WorldFileError(f"device.kind: unknown device {kind!r}; expected 'tracker' or 'ideal-pz'")
    for f in dataclasses.fields(device):
        if getattr(device, f.name) < 0:
            raise WorldFileError(f"device.{f.name}: expected a value >= 0, got {getattr(device, f.name)}")
    ct = np.concatenate([_vec(dev, "xyz", "device", 3), _vec(dev, "euler_angles", "device", 3)])
    T_cmm_base = transform_from_ct(ct, robot.measurement.euler)

    links_raw = data.get("link")
    if not isinstance(links_raw, list) or len(links_raw) != h:
        raise WorldFileError(f"link: expected {h} [[link]] tables, one per joint")
    links = []
    for i, lt in enumerate(links_raw):
        where = f"link[{i}]"
        if not isinstance(lt, dict):
            raise WorldFileError(f"{where}: expected a [[link]] table")
        _check_keys(lt, {"mass", "com", "inertia", "radius"}, where)
        mass = _num(lt, "mass", where)
        inertia = _vec(lt, "inertia", where, 3)
        if mass <= 0 or np.any(inertia <= 0):
            raise WorldFileError(f"{where}: mass and inertia must be positive")
        if 2 * inertia.max() > inertia.sum():  # what MuJoCo's compiler demands of a rigid body
            raise WorldFileError(f"{where}.inertia: principal moments must satisfy A + B >= C, got {inertia.tolist()}")
        radius = _num(lt, "radius", where)
        if radius <= 0:
            raise WorldFileError(f"{where}.radius: expected a capsule radius > 0 [m], got {radius}")
        links.append(Link(mass, _vec(lt, "com", where, 3), inertia, radius))

    pay = data.get("payload", {})
    _check_keys(pay, {"weights_n", "xyz"}, "payload")
    weights = pay.get("weights_n", [0.0])
    if not isinstance(weights, list) or not weights or any(
        not isinstance(w, (int, float)) or isinstance(w, bool) or not math.isfinite(w) or w < 0 for w in weights
    ):
        raise WorldFileError(f"payload.weights_n: expected a list of weights >= 0 [N], got {weights!r}")
    payload_xyz = _vec(pay, "xyz", "payload", 3, [0.0, 0.0, 0.0])

    un = data.get("unmodeled", {})
    _check_keys(un, {"transmission_amplitude", "transmission_harmonic", "tool_offset_sigma_m", "torque_gain_sigma"},
                "unmodeled")
    unmodeled = Unmodeled(
        transmission_amplitude=_vec(un, "transmission_amplitude", "unmodeled", h, [0.0] * h),
        transmission_harmonic=_vec(un, "transmission_harmonic", "unmodeled", h, [1.0] * h),
        tool_offset_sigma_m=_num(un, "tool_offset_sigma_m", "unmodeled", 0.0),
        torque_gain_sigma=_num(un, "torque_gain_sigma", "unmodeled", 0.0),
    )
    gravity = _vec(data, "gravity", "top level", 3, [0.0, 0.0, -9.81])
    if not np.any(gravity):  # payloads are given as weights, masses are weight / |g|
        raise WorldFileError("top level.gravity: expected a nonzero gravity vector [m/s^2]")
    rs = data.get("random_sigma", {})
    _check_keys(rs, {"length", "angle", "compliance"}, "random_sigma")
    random_sigma = {k: _num(rs, k, "random_sigma") for k in rs}
    return World(
        deviations=deviations,
        compliance=compliance,
        canonical=tuple(canonical),
        T_cmm_base=T_cmm_base,
        device=device,
        links=tuple(links),
        payload_weights_n=tuple(float(w) for w in weights),
        payload_xyz=payload_xyz,
        gravity=gravity,
        unmodeled=unmodeled,
        random_sigma=random_sigma,
        experiment=_experiment(data.get("experiment"), h),
        tool_shaft=_shaft(data.get("tool_shaft")),
        cartridges=_cartridges(data.get("cartridge", {}), kin_names, canonical),
        tool_mesh=_mesh_name(data.get("tool_mesh")),
    )


def _experiment(table, n_joints: int) -> ExperimentSettings | None:
    if table is None:
        return None
    try:
        return parse_experiment(table, n_joints)
    except ExperimentError as err:  # world_from_dict prefixes the file name
        raise WorldFileError(str(err).replace("world.toml [experiment]", "experiment", 1)) from None


def _mesh_name(value) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value.endswith(".stl") or "/" in value:
        raise WorldFileError(f"tool_mesh: expected the name of an .stl file in the scene's assets/, got {value!r}")
    return value


def _cartridges(table: dict, kin_names: list[str], canonical: list[str]) -> dict[str, dict[str, float]]:
    out = {}
    for name, devs in table.items():
        where = f"cartridge.{name}"
        if not isinstance(devs, dict):
            raise WorldFileError(f"{where}: expected a table of deviations by parameter name")
        for key in devs:
            if key not in kin_names:
                raise WorldFileError(f"{where}.{key}: not a DH parameter of this robot")
            if key in canonical and devs[key] != 0:
                raise WorldFileError(f"{where}.{key}: '{key}' is canonical (held at nominal); its deviation must be 0")
        out[name] = {k: _num(devs, k, where) for k in devs}
    return out


def _shaft(table: dict | None) -> tuple[float, float] | None:
    if table is None:
        return None
    _check_keys(table, {"length", "radius"}, "tool_shaft")
    length, radius = _num(table, "length", "tool_shaft"), _num(table, "radius", "tool_shaft")
    if length <= 0 or radius <= 0:
        raise WorldFileError("tool_shaft: length and radius must be positive")
    return length, radius


def load_world(path: str | Path, robot: Robot) -> World:
    """Read and validate ``world.toml``.

    Raises:
        WorldFileError: missing file, bad TOML, or a bad key (named).
    """
    path = Path(path)
    world = world_from_dict(read_toml(path, WorldFileError), robot, source=str(path))
    assets = path.resolve().parent / "assets"
    if world.tool_mesh is not None and not (assets / world.tool_mesh).is_file():
        raise WorldFileError(f"{path}: tool_mesh: no file {assets / world.tool_mesh}")
    return replace(world, assets_dir=assets)
