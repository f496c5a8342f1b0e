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
from sim.devices.oct_scan import ScanImperfections, ScanSettingsError
from sim.world.settings import ExperimentError, ExperimentSettings, parse_experiment


class WorldFileError(CalibError):
    """``world.toml`` is malformed or inconsistent with the robot."""


SHAPES = ("capsule", "cylinder", "box", "sphere")  # the primitives a [[link.geom]] may be
LINK_RGBA = (0.95, 0.55, 0.1, 1.0)  # the colour of link geoms in the viewer


@dataclass(frozen=True)
class Shape:
    """One primitive of a link's body (``[[link.geom]]``), in the link's DH frame.

    Attributes:
        kind: "capsule" or "cylinder" (placed by ``fromto``), "box" or "sphere" (by ``pos``).
        size: Radius [m] (capsule, cylinder, sphere) or half sizes along x, y, z (box),
            shape (1,) or (3,).
        fromto: End points of a capsule's or cylinder's axis, shape (6,) [m], or None.
        pos: Centre of a box or sphere, shape (3,) [m], or None.
        rgba: Colour in the viewer, shape (4,).
    """

    kind: str
    size: np.ndarray
    fromto: np.ndarray | None = None
    pos: np.ndarray | None = None
    rgba: np.ndarray = field(default_factory=lambda: np.array(LINK_RGBA))


@dataclass(frozen=True)
class Lens:
    """The objective lens of an OCT-like device (``[device.lens]``), in the device frame {m}.

    The beam leaves the lens along +z of {m} and is focused at ``focus_m``; the housing is a
    cylinder coaxial with the z axis of {m} whose front face lies ``working_distance_m``
    before the focus, with the scan head (a box) on its back. A tool tip is seen only if
    the ray from it back to the front face meets no link (:mod:`sim.world.simulator`).

    Attributes:
        focus_m: Focal point in {m}, shape (3,) [m]; the lens axis passes through it.
        working_distance_m: Focus to front face, along z of {m} [m].
        diameter_m: Housing diameter [m].
        length_m: Housing length along z of {m} [m].
        head_size_m: Full sizes of the scan head box behind the housing, shape (3,) [m].
    """

    focus_m: np.ndarray
    working_distance_m: float
    diameter_m: float
    length_m: float
    head_size_m: np.ndarray

    @property
    def face_z_m(self) -> float:
        """z of the housing's front face in {m} [m]."""
        return float(self.focus_m[2] - self.working_distance_m)


@dataclass(frozen=True)
class Link:
    """Inertia and collision shape of one link (the body after joint i).

    Attributes:
        mass: [kg].
        com: Centre of mass in the link's DH frame, shape (3,) [m].
        inertia: Principal moments about the centre of mass, shape (3,) [kg m^2].
        radius: Capsule radius of the link geometry drawn from the DH [m].
        shapes: The link's body as primitives (``[[link.geom]]``); when given they replace
            the DH capsules and take part in the collision and line-of-sight checks.
    """

    mass: float
    com: np.ndarray
    inertia: np.ndarray
    radius: float
    shapes: tuple[Shape, ...] = ()


@dataclass(frozen=True)
class Bending:
    """A hidden compliant joint inside a link: the link (or the tool holder) bends there.

    Attributes:
        link: 1-based index of the link body that bends; the rest of the chain (and, for the
            last link, the tools, holder and payload) is carried by the part after the joint.
        pos: Point of the bending hinge in the link's DH frame, shape (3,) [m].
        axis: Hinge axis in the link's DH frame, shape (3,) (normalized when built).
        stiffness: Bending stiffness E I / L (or torsion G J / L) [N m/rad].
    """

    link: int
    pos: np.ndarray
    axis: np.ndarray
    stiffness: float


@dataclass(frozen=True)
class ErrorMotion:
    """A prescribed error motion inside a link: a hidden joint whose value is a function of
    one robot joint's value (guideway straightness, lead error, bearing run-out).

    Attributes:
        link: 1-based link whose body carries the hidden joint (the rest of the chain follows it).
        kind: "slide" [m] or "hinge" [rad].
        pos: Hinge point in the link's DH frame, shape (3,) [m] (unused for a slide).
        axis: Axis in the link's DH frame, shape (3,) (normalized when built).
        joint: 1-based robot joint whose (motor-side) value drives the motion.
        shape: "linear" (A u), "bow" (A 4 u (1 - u)), u = (q - low) / (high - low) over the
            joint limits, or "harmonic" (A sin(n q + phase), phase drawn per world).
        amplitude: A [m or rad].
        harmonic: n [1/rad or 1/m] ("harmonic" only).
    """

    link: int
    kind: str
    pos: np.ndarray
    axis: np.ndarray
    joint: int
    shape: str
    amplitude: float
    harmonic: float = 1.0


@dataclass(frozen=True)
class Unmodeled:
    """Error sources the calibration model does not contain.

    The first four fields are the ``default`` preset; the rest are zero there and used by
    the ``thesis-like`` preset (``[unmodeled.thesis-like]`` of ``world.toml``). Arrays are
    per joint, shape (h,), unless stated.

    Attributes:
        transmission_amplitude: Per joint amplitude of a cyclic transmission error
            e_i(q) = A_i sin(n_i q_i + phase_i) between encoder and link [rad or m].
        transmission_harmonic: n_i per joint [1/rad; 1/m for a prismatic joint].
        tool_offset_sigma_m: 1-sigma machining error of each tool mount position [m].
        torque_gain_sigma: 1-sigma relative gain error of each joint's torque reading.
        hf_transmission_amplitude: Amplitude of the high-order transmission error at the
            reducer's input-shaft frequency, A sin(n q + phase), phase drawn per world [rad].
        hf_transmission_harmonic: Its n per joint (twice the gear ratio: two meshing cycles
            per wave-generator turn) [1/rad].
        lost_motion_rad: Full width of each reducer's lost motion (backlash) [rad]; the link
            rests on the flank its torque pushes it to, or, below ``flank_torque_nm``, on the
            flank the last approach motion left it on (trailing the motor that drove it).
        flank_torque_nm: Torque above which the torque sign picks the flank [N m].
        stiffness_t1_nm, stiffness_t2_nm: Three-slope stiffness thresholds T1 < T2 [N m];
            0 keeps the joint linear.
        stiffness_ratio: (K1, K3) relative to the middle slope K2 = 1/C_i, shape (2,).
        torque_friction: Friction share mu of the motor-current torque reading: the reading
            is g (tau - mu |tau| s), tau the load torque and s the sign of the last approach
            motion (the motor also overcomes the friction of that motion).
        thermal_rise_k: Final temperature rise of the links [K] (0: no drift).
        thermal_readings: Time constant of the warm-up, in readings of the acquisition order.
        thermal_alpha_per_k: Linear expansion coefficient of the links [1/K].
        smr_reseat_sigma_m: 1-sigma re-seating error of the SMR at each move between mounts,
            per axis [m].
        smr_incidence_m: Range error of the SMR at the edge of its acceptance cone, growing
            with the square of the incidence angle [m].
        holder_mass_kg: Extra permanent mass of the SMR holder on the flange [kg].
        holder_com: Its centre of mass in the flange frame, shape (3,) [m].
        bending: Hidden compliant joints inside links (:class:`Bending`).
        error_motions: Prescribed hidden joints inside links (:class:`ErrorMotion`).
        device_noise: Tracker noise settings replacing the ``[device]`` ones (same keys).
        oct_scan: Scanner imperfections of a synthetic OCT (``--cmm oct``), or None for
            the ideal raster (``[unmodeled.<name>.oct]``, :mod:`sim.devices.oct_scan`).
    """

    transmission_amplitude: np.ndarray
    transmission_harmonic: np.ndarray
    tool_offset_sigma_m: float = 0.0
    torque_gain_sigma: float = 0.0
    hf_transmission_amplitude: np.ndarray | None = None
    hf_transmission_harmonic: np.ndarray | None = None
    lost_motion_rad: np.ndarray | None = None
    flank_torque_nm: np.ndarray | None = None
    stiffness_t1_nm: np.ndarray | None = None
    stiffness_t2_nm: np.ndarray | None = None
    stiffness_ratio: np.ndarray | None = None
    torque_friction: np.ndarray | None = None
    thermal_rise_k: float = 0.0
    thermal_readings: float = 1.0
    thermal_alpha_per_k: float = 0.0
    smr_reseat_sigma_m: float = 0.0
    smr_incidence_m: float = 0.0
    holder_mass_kg: float = 0.0
    holder_com: np.ndarray | None = None
    bending: tuple[Bending, ...] = ()
    error_motions: tuple[ErrorMotion, ...] = ()
    device_noise: dict[str, float] = field(default_factory=dict)
    oct_scan: ScanImperfections | None = None

    @classmethod
    def none(cls, n_joints: int) -> Unmodeled:
        return cls(np.zeros(n_joints), np.ones(n_joints))

    @property
    def nonlinear_joints(self) -> bool:
        """True if the statics needs the lost-motion or three-slope spring law."""
        return self.lost_motion_rad is not None or self.stiffness_t1_nm is not None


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
        presets: Further named sets of unmodeled errors (``[unmodeled.<name>]``), e.g.
            "thesis-like"; :meth:`with_preset` selects one.
        random_sigma: Parameter kind -> 1-sigma of deviations drawn by ``--truth random``.
        experiment: Settings of the scene's experiment (:mod:`sim.world.settings`), or None.
        tool_shaft: (length, radius) of an instrument shaft along -z of the flange, or None.
        cartridges: Exchangeable tool cartridges: name -> deviations of the links they
            carry, replacing every deviation of those joints (7.2).
        tool_mesh: File name of the tool's mesh in ``assets_dir`` (tool frame), drawn as
            the tool geom of the MuJoCo scene, or None.
        assets_dir: The scene's ``assets/`` folder (set by :func:`load_world`).
        lens: The device's objective lens (``[device.lens]``), or None: the device is then
            drawn as a small cylinder and neither collision nor its beam is checked.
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
    presets: dict[str, Unmodeled] = field(default_factory=dict)
    lens: Lens | None = None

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
        for name, kind in zip(layout.names, layout.kinds, strict=True):
            if kind in ("length", "angle") and name not in self.canonical:
                devs[name] = float(rng.normal(0.0, self.random_sigma.get(kind, 0.0)))
        comp = self.compliance.copy()
        if "compliance" in self.random_sigma:
            for i, j in enumerate(robot.joints):
                if j.compliance and comp[i] > 0:
                    comp[i] = float(comp[i] * np.exp(rng.normal(0.0, self.random_sigma["compliance"])))
        return replace(self, deviations=devs, compliance=comp)

    def with_cartridge(self, name: str, robot: Robot) -> World:
        """The world after a tool exchange: the cartridge's links replace the current ones, and
        its tool's mesh ``<tool_mesh stem>_<name>.stl`` in ``assets_dir``, where there is one,
        the current tool's (scene.xml and the collision checks kept the 20 G tip for the 23 G
        tool the OCT images: audit I)."""
        if name not in self.cartridges:
            raise WorldFileError(f"unknown cartridge '{name}'; the world defines {sorted(self.cartridges) or 'none'}")
        cart = self.cartridges[name]
        layout = ParameterLayout.for_robot(robot)
        joint = dict(zip(layout.names, layout.joint_of, strict=True))
        joints = {joint[n] for n in cart}
        kept = {n: v for n, v in self.deviations.items() if joint[n] not in joints}
        mesh = self.tool_mesh
        exchanged = None if mesh is None else f"{Path(mesh).stem}_{name}.stl"
        if exchanged is not None and self.assets_dir is not None and (self.assets_dir / exchanged).is_file():
            mesh = exchanged
        return replace(self, deviations={**kept, **cart}, tool_mesh=mesh)

    def without_unmodeled(self, robot: Robot) -> World:
        return replace(self, unmodeled=Unmodeled.none(robot.n_joints))

    def with_preset(self, name: str) -> World:
        """The world with the named unmodeled-error preset instead of the default one.

        Raises:
            WorldFileError: the world file defines no such preset.
        """
        if name not in self.presets:
            raise WorldFileError(f"unmodeled preset '{name}' is not defined in this scene's world.toml "
                                 f"(presets: {', '.join(sorted(self.presets)) or 'none'})")
        preset = self.presets[name]
        device = self.device
        if preset.oct_scan is not None and isinstance(device, Tracker):
            raise WorldFileError(f"unmodeled.{name}.oct: OCT scanner imperfections apply to a scene the OCT measures "
                                 "(iriss --cmm oct); this scene's device is a tracker")
        if preset.device_noise:
            if not isinstance(device, Tracker):
                raise WorldFileError(f"unmodeled.{name}.tracker: the scene's device is not a tracker")
            device = replace(device, **preset.device_noise)
        return replace(self, unmodeled=preset, device=device)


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
    if not isinstance(table, dict):  # "payload = 5": a TypeError in set() was an internal error
        raise WorldFileError(f"{where}: expected a table, got {table!r}")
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
    kin_names = [n for n, k in zip(layout.names, layout.kinds, strict=True) if k in ("length", "angle")]
    truth = data.get("truth", {})
    if not isinstance(truth, dict):
        raise WorldFileError("truth: expected a table of deviations by parameter name")
    deviations = {}
    for name in truth:
        if name not in kin_names:
            raise WorldFileError(f"truth.{name}: not a DH parameter of this robot; expected one of {kin_names}")
        deviations[name] = _num(truth, name, "truth")
        _plausible(deviations[name], name, "truth", f"truth.{layout.kinds[layout.index[name]]}")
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
        _plausible(compliance[i - 1], key, "compliance", "compliance.C")

    dev = data.get("device")
    if not isinstance(dev, dict):
        raise WorldFileError("device: missing [device] table")
    kind = dev.get("kind")
    device: Device
    if kind == "tracker":
        _check_keys(dev, {"kind", "xyz", "euler_angles", "range_sigma_m", "range_sigma_per_m", "transverse_sigma_m",
                          "transverse_sigma_per_m", "acceptance_deg", "smr_radius_m"}, "device")
        t = Tracker()
        acceptance = _num(dev, "acceptance_deg", "device", 30.0)
        if not 0 < acceptance <= 90:
            raise WorldFileError(f"device.acceptance_deg: expected an angle in (0, 90] deg, got {acceptance:g}")
        device = Tracker(
            range_sigma_m=_num(dev, "range_sigma_m", "device", t.range_sigma_m),
            range_sigma_per_m=_num(dev, "range_sigma_per_m", "device", t.range_sigma_per_m),
            transverse_sigma_m=_num(dev, "transverse_sigma_m", "device", t.transverse_sigma_m),
            transverse_sigma_per_m=_num(dev, "transverse_sigma_per_m", "device", t.transverse_sigma_per_m),
            acceptance_rad=math.radians(acceptance),
            smr_radius_m=_num(dev, "smr_radius_m", "device", t.smr_radius_m),
        )
    elif kind == "ideal-pz":
        _check_keys(dev, {"kind", "xyz", "euler_angles", "lens", "sigma_p", "sigma_z"}, "device")
        d = IdealPZ()
        device = IdealPZ(_num(dev, "sigma_p", "device", d.sigma_p), _num(dev, "sigma_z", "device", d.sigma_z))
    else:
        raise WorldFileError(f"device.kind: unknown device {kind!r}; expected 'tracker' or 'ideal-pz'")
    for f in dataclasses.fields(device):
        if getattr(device, f.name) < 0:
            raise WorldFileError(f"device.{f.name}: expected a value >= 0, got {getattr(device, f.name)}")
        if f.name != "acceptance_rad":
            _plausible(getattr(device, f.name), f.name, "device")
    xyz, angles = _vec(dev, "xyz", "device", 3), _vec(dev, "euler_angles", "device", 3)
    _plausible(xyz, "xyz", "device", "device.xyz")
    _plausible(angles, "euler_angles", "device", "device.euler_angles")
    ct = np.concatenate([xyz, angles])
    T_cmm_base = transform_from_ct(ct, robot.measurement.euler)

    links_raw = data.get("link")
    if not isinstance(links_raw, list) or len(links_raw) != h:
        raise WorldFileError(f"link: expected {h} [[link]] tables, one per joint")
    links = []
    for i, lt in enumerate(links_raw):
        where = f"link[{i}]"
        if not isinstance(lt, dict):
            raise WorldFileError(f"{where}: expected a [[link]] table")
        _check_keys(lt, {"mass", "com", "inertia", "radius", "geom"}, where)
        mass = _num(lt, "mass", where)
        inertia = _vec(lt, "inertia", where, 3)
        if mass <= 0 or np.any(inertia <= 0):
            raise WorldFileError(f"{where}: mass and inertia must be positive")
        _plausible(mass, "mass", where, "link.mass")
        if 2 * inertia.max() > inertia.sum():  # what MuJoCo's compiler demands of a rigid body
            raise WorldFileError(f"{where}.inertia: principal moments must satisfy A + B >= C, got {inertia.tolist()}")
        radius = _num(lt, "radius", where)
        if radius <= 0:
            raise WorldFileError(f"{where}.radius: expected a capsule radius > 0 [m], got {radius}")
        _plausible(radius, "radius", where, "link.radius")
        com = _vec(lt, "com", where, 3)
        _plausible(com, "com", where, "link.com")
        links.append(Link(mass, com, inertia, radius, _shapes(lt.get("geom", []), where)))

    pay = data.get("payload", {})
    _check_keys(pay, {"weights_n", "xyz"}, "payload")
    weights = pay.get("weights_n", [0.0])
    if not isinstance(weights, list) or not weights or any(
        not isinstance(w, (int, float)) or isinstance(w, bool) or not math.isfinite(w) or w < 0 for w in weights
    ):
        raise WorldFileError(f"payload.weights_n: expected a list of weights >= 0 [N], got {weights!r}")
    _plausible(np.array(weights, dtype=float), "weights_n", "payload", "payload.weights_n")
    payload_xyz = _vec(pay, "xyz", "payload", 3, [0.0, 0.0, 0.0])
    _plausible(payload_xyz, "xyz", "payload", "payload.xyz")

    un = data.get("unmodeled", {})
    if not isinstance(un, dict):
        raise WorldFileError("unmodeled: expected a table")
    presets_raw = {k: v for k, v in un.items() if isinstance(v, dict)}
    unmodeled = _unmodeled({k: v for k, v in un.items() if k not in presets_raw}, h, "unmodeled", preset=False)
    presets = {}
    for name, table in presets_raw.items():
        if name not in PRESETS:
            raise WorldFileError(f"unmodeled.{name}: unknown preset; allowed presets are {list(PRESETS)}")
        presets[name] = _unmodeled(table, h, f"unmodeled.{name}", preset=True)
        for b in presets[name].bending:
            if not 1 <= b.link <= h:
                raise WorldFileError(f"unmodeled.{name}.bending.link: expected 1..{h}, got {b.link}")
        for e in presets[name].error_motions:
            for key in ("link", "joint"):
                if not 1 <= getattr(e, key) <= h:
                    raise WorldFileError(f"unmodeled.{name}.error_motion.{key}: expected 1..{h}, got {getattr(e, key)}")
    gravity = _vec(data, "gravity", "top level", 3, [0.0, 0.0, -9.81])
    if not np.any(gravity):  # payloads are given as weights, masses are weight / |g|
        raise WorldFileError("top level.gravity: expected a nonzero gravity vector [m/s^2]")
    _plausible(gravity, "gravity", "top level")
    rs = data.get("random_sigma", {})
    _check_keys(rs, {"length", "angle", "compliance"}, "random_sigma")
    random_sigma = {k: _num(rs, k, "random_sigma") for k in rs}
    for k, v in random_sigma.items():
        _plausible(v, k, "random_sigma", f"random_sigma.{k}")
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
        presets=presets,
        lens=_lens(dev.get("lens")),
    )


def _shapes(items, where: str) -> tuple[Shape, ...]:
    """The ``[[link.geom]]`` tables of one link."""
    if not isinstance(items, list) or not all(isinstance(g, dict) for g in items):
        raise WorldFileError(f"{where}.geom: expected [[link.geom]] tables")
    return tuple(_shape(g, f"{where}.geom[{k}]") for k, g in enumerate(items))


def _shape(g: dict, where: str) -> Shape:
    kind = g.get("type")
    if kind not in SHAPES:
        raise WorldFileError(f"{where}.type: expected one of {list(SHAPES)}, got {kind!r}")
    placed_by = "fromto" if kind in ("capsule", "cylinder") else "pos"
    size_key = "half_size" if kind == "box" else "radius"
    _check_keys(g, {"type", placed_by, size_key, "rgba"}, where)
    size = _vec(g, size_key, where, 3) if kind == "box" else np.array([_num(g, size_key, where)])
    if np.any(size <= 0):
        raise WorldFileError(f"{where}.{size_key}: expected sizes > 0 [m], got {g[size_key]!r}")
    rgba = _vec(g, "rgba", where, 4, LINK_RGBA)
    if np.any((rgba < 0) | (rgba > 1)):
        raise WorldFileError(f"{where}.rgba: expected 4 values in [0, 1], got {g['rgba']!r}")
    if placed_by == "pos":
        return Shape(kind, size, pos=_vec(g, "pos", where, 3), rgba=rgba)
    fromto = _vec(g, "fromto", where, 6)
    if np.linalg.norm(fromto[3:] - fromto[:3]) == 0:
        raise WorldFileError(f"{where}.fromto: the two end points coincide")
    return Shape(kind, size, fromto=fromto, rgba=rgba)


def _lens(table) -> Lens | None:
    if table is None:
        return None
    where = "device.lens"
    if not isinstance(table, dict):
        raise WorldFileError(f"{where}: expected a table")
    _check_keys(table, {"focus_m", "working_distance_m", "diameter_m", "length_m", "head_size_m"}, where)
    lens = Lens(_vec(table, "focus_m", where, 3), _num(table, "working_distance_m", where),
                _num(table, "diameter_m", where), _num(table, "length_m", where),
                _vec(table, "head_size_m", where, 3))
    if min(lens.working_distance_m, lens.diameter_m, lens.length_m, *lens.head_size_m) <= 0:
        raise WorldFileError(f"{where}: working distance and sizes must be positive [m]")
    return lens


PRESETS = ("thesis-like",)  # named [unmodeled.<name>] tables a world file may define
_DEFAULT_KEYS = {"transmission_amplitude", "transmission_harmonic", "tool_offset_sigma_m", "torque_gain_sigma"}
_PER_JOINT = ("hf_transmission_amplitude", "hf_transmission_harmonic", "lost_motion_rad", "flank_torque_nm",
              "stiffness_t1_nm", "stiffness_t2_nm", "torque_friction")
_SCALARS = ("thermal_rise_k", "thermal_readings", "thermal_alpha_per_k", "smr_reseat_sigma_m", "smr_incidence_m",
            "holder_mass_kg")
_NOISE_KEYS = {"range_sigma_m", "range_sigma_per_m", "transverse_sigma_m", "transverse_sigma_per_m"}


def _unmodeled(un: dict, h: int, where: str, preset: bool) -> Unmodeled:
    """One set of unmodeled errors; a preset may use every field, the default table the first four."""
    allowed = _DEFAULT_KEYS | ({*_PER_JOINT, *_SCALARS, "stiffness_ratio", "holder_com", "bending", "error_motion",
                                "tracker", "oct"} if preset else set())
    _check_keys(un, allowed, where)
    kw: dict = {}
    for key in _PER_JOINT:
        if key in un:
            kw[key] = _vec(un, key, where, h)
            if np.any(kw[key] < 0):
                raise WorldFileError(f"{where}.{key}: expected values >= 0, got {un[key]!r}")
    for key in _SCALARS:
        if key in un:
            kw[key] = _num(un, key, where)
            if kw[key] < 0:
                raise WorldFileError(f"{where}.{key}: expected a value >= 0, got {kw[key]}")
            _plausible(kw[key], key, where)
    if "thermal_readings" in kw and kw["thermal_readings"] <= 0:
        raise WorldFileError(f"{where}.thermal_readings: expected a time constant > 0 [readings]")
    if ("hf_transmission_amplitude" in kw) != ("hf_transmission_harmonic" in kw):
        raise WorldFileError(f"{where}: hf_transmission_amplitude and hf_transmission_harmonic go together")
    if "lost_motion_rad" in kw and "flank_torque_nm" not in kw:
        raise WorldFileError(f"{where}: lost_motion_rad needs flank_torque_nm")
    slope = {"stiffness_t1_nm", "stiffness_t2_nm", "stiffness_ratio"}
    if slope & set(un) and not slope <= set(un):
        raise WorldFileError(f"{where}: stiffness_t1_nm, stiffness_t2_nm and stiffness_ratio go together")
    if "stiffness_ratio" in un:
        kw["stiffness_ratio"] = _vec(un, "stiffness_ratio", where, 2)
        if np.any(kw["stiffness_ratio"] <= 0):
            raise WorldFileError(f"{where}.stiffness_ratio: expected (K1/K2, K3/K2) > 0, got {un['stiffness_ratio']!r}")
        if np.any(kw["stiffness_t1_nm"] > kw["stiffness_t2_nm"]):
            raise WorldFileError(f"{where}.stiffness_t1_nm: expected T1 <= T2 per joint")
    if "holder_com" in un:
        kw["holder_com"] = _vec(un, "holder_com", where, 3)
        _plausible(kw["holder_com"], "holder_com", where)
    bends = un.get("bending", [])
    if not isinstance(bends, list) or not all(isinstance(b, dict) for b in bends):
        raise WorldFileError(f"{where}.bending: expected [[{where}.bending]] tables")
    out = []
    for k, b in enumerate(bends):
        w = f"{where}.bending[{k}]"
        _check_keys(b, {"link", "pos", "axis", "stiffness"}, w)
        link = b.get("link")
        if isinstance(link, bool) or not isinstance(link, int):
            raise WorldFileError(f"{w}.link: expected a link number, got {link!r}")
        axis = _vec(b, "axis", w, 3)
        if np.linalg.norm(axis) == 0:
            raise WorldFileError(f"{w}.axis: expected a nonzero axis")
        stiffness = _num(b, "stiffness", w)
        if stiffness <= 0:
            raise WorldFileError(f"{w}.stiffness: expected a stiffness > 0 [N m/rad], got {stiffness}")
        pos = _vec(b, "pos", w, 3)
        _plausible(pos, "pos", w, "bending.pos")
        out.append(Bending(link, pos, axis, stiffness))
    kw["bending"] = tuple(out)
    kw["error_motions"] = _error_motions(un.get("error_motion", []), where)
    noise = un.get("tracker", {})
    if not isinstance(noise, dict):
        raise WorldFileError(f"{where}.tracker: expected a table of tracker noise settings")
    _check_keys(noise, _NOISE_KEYS, f"{where}.tracker")
    kw["device_noise"] = {k: _num(noise, k, f"{where}.tracker") for k in noise}
    for k, v in kw["device_noise"].items():
        _plausible(v, k, f"{where}.tracker")
    for k, v in kw["device_noise"].items():
        if v < 0:
            raise WorldFileError(f"{where}.tracker.{k}: expected a value >= 0, got {v}")
    if "oct" in un:
        try:
            kw["oct_scan"] = ScanImperfections.from_table(un["oct"], f"{where}.oct")
        except ScanSettingsError as err:
            raise WorldFileError(str(err)) from None
    base: dict = {
        "transmission_amplitude": _vec(un, "transmission_amplitude", where, h, [0.0] * h),
        "transmission_harmonic": _vec(un, "transmission_harmonic", where, h, [1.0] * h),
        "tool_offset_sigma_m": _num(un, "tool_offset_sigma_m", where, 0.0),
        "torque_gain_sigma": _num(un, "torque_gain_sigma", where, 0.0),
    }
    for key, value in {**base, **kw}.items():
        _plausible(value, key, where)
    return Unmodeled(**base, **kw)


# Bounds [lo, hi] of values no real robot or device comes near, with their unit: beyond them a
# world file holds a typo (a unit mistake, a missing minus or decimal point), not a bench.
PLAUSIBLE = {
    "transmission_amplitude": (0.0, 0.05, "rad or m"),
    "transmission_harmonic": (0.0, 1e5, "1/rad, or 1/m on a prismatic joint (a 0.5 mm lead: 12566)"),
    "hf_transmission_amplitude": (0.0, 0.05, "rad or m"),
    "hf_transmission_harmonic": (0.0, 1e5, "1/rad"),
    "tool_offset_sigma_m": (0.0, 0.01, "m"),
    "torque_gain_sigma": (0.0, 1.0, "relative"),
    "random_sigma.length": (0.0, 0.1, "m"),
    "random_sigma.angle": (0.0, 0.5, "rad"),
    "random_sigma.compliance": (0.0, 5.0, "log-normal sigma"),
    "link.radius": (0.0, 1.0, "m"),
    "link.com": (-10.0, 10.0, "m"),
    "link.mass": (0.0, 1000.0, "kg"),
    "device.acceptance_deg": (0.0, 90.0, "deg"),
    # The bench audit of 2026-12-24: these ran (a 30 m payload arm, a 9 t link, 1000 g, 3000 K) or
    # failed far from the key ("static equilibrium did not converge", "outside the field of view").
    "payload.weights_n": (0.0, 2e4, "N"),
    "payload.xyz": (-2.0, 2.0, "m"),
    "gravity": (-100.0, 100.0, "m/s^2"),
    "truth.length": (-0.1, 0.1, "m"),
    "truth.angle": (-0.5, 0.5, "rad"),
    "compliance.C": (0.0, 0.01, "rad/(N m)"),
    "range_sigma_m": (0.0, 0.01, "m"),
    "transverse_sigma_m": (0.0, 0.01, "m"),
    "range_sigma_per_m": (0.0, 1e-3, "m/m"),
    "transverse_sigma_per_m": (0.0, 1e-3, "m/m"),
    "smr_radius_m": (0.0, 0.1, "m"),
    "sigma_p": (0.0, 0.01, "m"),
    "sigma_z": (0.0, 0.5, "rad"),
    "thermal_rise_k": (0.0, 100.0, "K"),
    "thermal_alpha_per_k": (0.0, 1e-3, "1/K"),
    "holder_mass_kg": (0.0, 100.0, "kg"),
    "smr_reseat_sigma_m": (0.0, 0.01, "m"),
    "smr_incidence_m": (0.0, 0.01, "m"),
    "error_motion.amplitude": (-0.05, 0.05, "m or rad"),
    # The bench audit of 2026-12-24: in mm or degrees these ran (a tracker 3.4 km away, a bending hinge
    # 275 m out: 58 mm residuals) or failed far from the key ("registration gave up", "inverse kinematics").
    "device.xyz": (-100.0, 100.0, "m"),
    "device.euler_angles": (-2 * math.pi - 1e-9, 2 * math.pi + 1e-9, "rad"),
    "holder_com": (-2.0, 2.0, "m"),
    "bending.pos": (-5.0, 5.0, "m"),
    "error_motion.pos": (-5.0, 5.0, "m"),
}


def _plausible(value, key: str, where: str, bound: str | None = None) -> None:
    """Refuse a value outside :data:`PLAUSIBLE` (keys without a bound pass)."""
    limits = PLAUSIBLE.get(bound or key)
    if limits is None:
        return
    lo, hi, unit = limits
    v = np.atleast_1d(np.asarray(value, dtype=float))
    if np.any((v < lo) | (v > hi)):
        shown = value.tolist() if isinstance(value, np.ndarray) else value
        raise WorldFileError(f"{where}.{key}: {shown} is not plausible; expected {lo:g} <= x <= {hi:g} [{unit}]")


def _error_motions(items, where: str) -> tuple[ErrorMotion, ...]:
    if not isinstance(items, list) or not all(isinstance(e, dict) for e in items):
        raise WorldFileError(f"{where}.error_motion: expected [[{where}.error_motion]] tables")
    out = []
    for k, e in enumerate(items):
        w = f"{where}.error_motion[{k}]"
        _check_keys(e, {"link", "kind", "pos", "axis", "joint", "shape", "amplitude", "harmonic"}, w)
        for key in ("link", "joint"):
            if isinstance(e.get(key), bool) or not isinstance(e.get(key), int):
                raise WorldFileError(f"{w}.{key}: expected a link or joint number, got {e.get(key)!r}")
        if e.get("kind") not in ("slide", "hinge"):
            raise WorldFileError(f"{w}.kind: expected 'slide' or 'hinge', got {e.get('kind')!r}")
        if e.get("shape") not in ("linear", "bow", "harmonic"):
            raise WorldFileError(f"{w}.shape: expected 'linear', 'bow' or 'harmonic', got {e.get('shape')!r}")
        axis = _vec(e, "axis", w, 3)
        if np.linalg.norm(axis) == 0:
            raise WorldFileError(f"{w}.axis: expected a nonzero axis")
        amplitude = _num(e, "amplitude", w)
        _plausible(amplitude, "amplitude", w, "error_motion.amplitude")
        pos = _vec(e, "pos", w, 3, [0.0, 0.0, 0.0])
        _plausible(pos, "pos", w, "error_motion.pos")
        out.append(ErrorMotion(e["link"], e["kind"], pos, axis, e["joint"], e["shape"], amplitude,
                               _num(e, "harmonic", w, 1.0)))
    return tuple(out)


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
    if not isinstance(table, dict):
        raise WorldFileError(f"cartridge: expected a table of cartridges by name, got {table!r}")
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
        for key, value in out[name].items():  # deviations, as [truth]'s (a d3 of -0.42 m: "outside the view")
            kind = "angle" if key.rstrip("0123456789") in ("theta", "alpha", "beta") else "length"
            if key.rstrip("0123456789") != "C":
                _plausible(value, key, where, f"truth.{kind}")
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
