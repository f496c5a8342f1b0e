"""``fkcal simulate``: run a scene's experiment and write what a user would get.

Writes ``robot.toml`` (nominal), ``calibration.csv``, ``validation.csv``,
``registration.csv``, ``truth.json``, ``scene.xml`` (the true world) and
``manifest.json`` (last: it marks a complete set), all into a staging folder that is
renamed into place at the end (:mod:`sim.studies.output`). The same seed gives
byte-identical files.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path

import mujoco
import numpy as np

from calib.data import measurements_to_csv
from calib.errors import CalibError, RobotFileError
from calib.io import atomic_write_bytes, atomic_write_text, json_text
from calib.parameters import ParameterLayout
from calib.robot import Robot, load_robot, robot_to_toml
from scenes import SCENES, scene_provenance
from scenes import scenes_dir as current_scenes_dir
from sim.devices import IdealPZ
from sim.devices.oct_medium import BACKGROUNDS
from sim.studies.experiment import Experiment, Poses, run_experiment
from sim.studies.output import check_output_folder, staged_folder
from sim.world import CubeExperiment, Simulator, World, load_world
from sim.world.settings import with_overrides

SCENES_DIR = current_scenes_dir()  # the scenes folder when imported; the functions read scenes_dir() on each call
CMMS = {"ar607": ("tracker", "ideal-pz"), "iriss": ("ideal-pz", "oct")}
UNMODELED = ("default", "none", "thesis-like")  # "--unmodeled": world.toml [unmodeled], none, [unmodeled.<name>]
# --background tissue: the eye wall's nearest point this far below the cube's bottom face, under
# its centre (assumed): the measured tips reach ~0.7 mm beyond the cube (sim/devices/oct.py) and
# the 0.9 mm tool's rounded end another 0.3 mm lower, while the wall stays 0.8 mm inside the
# scanned depth, so it fills ~87 % of the 8 mm field before the tool's shadow
TISSUE_BELOW_CUBE_M = 1.2e-3


@dataclass(frozen=True)
class SimulateOptions:
    scene: str
    seed: int = 0
    truth: str = "table"
    unmodeled: str = "default"
    cmm: str | None = None
    cartridge: str | None = None
    keep_volumes: bool = False
    poses: str | None = None  # a poses.csv (q1..qh, tool): measure these as the calibration set
    tip_model: str = "hemisphere"  # --cmm oct: the pipeline's step 4 ("thesis": its view-dependent bias)
    background: str = "none"  # --cmm oct: "tissue" puts a volume-scattering eye wall under the cube

    def __post_init__(self):
        if self.scene not in SCENES:
            raise CalibError(f"unknown scene '{self.scene}'; expected one of {', '.join(SCENES)}")
        if self.truth not in ("table", "random"):
            raise CalibError(f"--truth: expected table or random, got '{self.truth}'")
        if self.unmodeled not in UNMODELED:
            raise CalibError(f"--unmodeled: expected {', '.join(UNMODELED)}, got '{self.unmodeled}'")
        if self.cmm is not None and self.cmm not in CMMS[self.scene]:
            raise CalibError(f"--cmm: scene {self.scene} supports {', '.join(CMMS[self.scene])}, not '{self.cmm}'")
        if self.tip_model not in ("hemisphere", "thesis"):
            raise CalibError(f"--tip-model: expected hemisphere or thesis, got '{self.tip_model}'")
        if self.tip_model != "hemisphere" and self.cmm != "oct":
            raise CalibError("--tip-model is for --cmm oct (the tool localization pipeline)")
        if self.background not in BACKGROUNDS:
            raise CalibError(f"--background: expected {', '.join(BACKGROUNDS)}, got '{self.background}'")
        if self.background != "none" and self.cmm != "oct":
            raise CalibError("--background is for --cmm oct (the synthetic OCT's scans)")


def load_scene(options: SimulateOptions, scenes_dir: Path | None = None) -> tuple[Robot, World]:
    """The nominal robot and the world the options ask for."""
    folder = (scenes_dir or current_scenes_dir()) / options.scene
    robot = load_robot(folder / "robot.toml")
    world = load_world(folder / "world.toml", robot)
    rng = np.random.default_rng([options.seed, 1])  # truth draws, independent of the noise stream
    if options.truth == "random":
        world = world.with_random_truth(robot, rng)
    if options.cartridge is not None:
        world = world.with_cartridge(options.cartridge, robot)
    if options.unmodeled == "none":
        world = world.without_unmodeled(robot)
    elif options.unmodeled != "default":
        world = world.with_preset(options.unmodeled)
    if options.cmm == "oct":
        from sim.devices.oct import DEPTH_M, FIELD_M, OCTDevice
        from sim.devices.oct_render import OCTSettings

        exp = world.experiment
        center = exp.cube_center_m if isinstance(exp, CubeExperiment) else OCTSettings().center_m
        tool = "ia_tip_exchanged" if options.cartridge == "exchanged" else "ia_tip"
        settings = OCTSettings(center_m=center, field_m=FIELD_M, depth_m=DEPTH_M)
        if world.unmodeled.oct_scan is not None:  # the preset's scanner imperfections
            settings = replace(settings, scan=world.unmodeled.oct_scan)
        medium = None
        if options.background == "tissue":
            from sim.devices.oct_medium import eye_wall

            if not isinstance(exp, CubeExperiment):
                raise CalibError(f"--background tissue: scene {options.scene} has no measurement cube to put it under")
            c = exp.cube_center_m
            medium = eye_wall((c[0], c[1], c[2] + exp.cube_size_m / 2 + TISSUE_BELOW_CUBE_M))
        device = OCTDevice(settings=settings, tool=tool, medium=medium)
        if options.tip_model != device.localization.tip_model:
            device = replace(device, localization=replace(device.localization, tip_model=options.tip_model))
        world = replace(world, device=device)
    if options.cmm == "ideal-pz" and not isinstance(world.device, IdealPZ):
        world = replace(world, device=IdealPZ())
        robot = robot.with_measurement(kind="PZ", sigma_p=IdealPZ().sigma_p, sigma_z=IdealPZ().sigma_z)
    kind, reads = str(robot.measurement.kind), world.device.kind
    if kind != reads and not (kind == "P" and reads == "PZ"):  # a PZ device's points serve a P file
        # A T (or PZ) robot file in a --scenes copy of the tracker's scene simulated every pose, then
        # ended in an internal error writing the CSV (audit I).
        raise RobotFileError(f"{folder / 'robot.toml'}: measurement.kind {kind!r}: the scene's device "
                             f"({type(world.device).__name__}) reads {reads} only; use kind = {reads!r}")
    return robot, world


def simulate(
    options: SimulateOptions,
    out: str | Path,
    scenes_dir: Path | None = None,
    experiment_overrides: dict | None = None,
    force: bool = False,
) -> tuple[Simulator, Experiment]:
    """Run the experiment and write the data set into ``out``, whole or not at all.

    Args:
        options: Scene, seed, truth, unmodeled errors, device.
        out: Output folder: absent or empty, or replaced as a whole with ``force``.
        scenes_dir: Where the scene folders are; None: :func:`scenes.scenes_dir`.
        experiment_overrides: Settings replacing the world's ``[experiment]`` entries
            (e.g. fewer configurations for a quick run).
        force: Replace an existing non-empty ``out``.

    Raises:
        OutputError: ``out`` is not empty and ``force`` is not set (checked before simulating).
    """
    folder = (scenes_dir or current_scenes_dir()) / options.scene
    inputs = (folder / "robot.toml", folder / "world.toml") + (() if options.poses is None else (options.poses,))
    check_output_folder(out, force, inputs)
    with staged_folder(out, force, inputs) as stage:
        return _simulate_into(options, stage, scenes_dir, experiment_overrides)


def _simulate_into(
    options: SimulateOptions, out: Path, scenes_dir: Path | None, experiment_overrides: dict | None
) -> tuple[Simulator, Experiment]:
    robot, world = load_scene(options, scenes_dir)
    if options.keep_volumes:
        if options.cmm != "oct":
            raise CalibError("--keep-volumes needs --cmm oct")
        from sim.devices.oct import OCTDevice

        assert isinstance(world.device, OCTDevice)  # load_scene put it there for --cmm oct
        world = replace(world, device=replace(world.device, keep_volumes=Path(out) / "volumes"))
    rng = np.random.default_rng([options.seed, 0])
    if world.experiment is None:
        raise CalibError(f"scene {options.scene}: world.toml has no [experiment] table")
    settings = with_overrides(world.experiment, experiment_overrides)
    poses = None
    if options.poses is not None:
        from calib.design import load_pool

        pool = load_pool(options.poses, robot)
        poses = Poses(pool.q, pool.tool)
    sim, exp = run_experiment(options.scene, robot, world, rng, settings, poses)
    if exp.calibration.n_poses == 0:  # every pose of --poses rejected: nothing to calibrate from
        reasons = ", ".join(f"{k}: {v}" for k, v in exp.rejected["calibration"].items())
        raise CalibError(f"--poses {options.poses}: none of its poses could be measured ({reasons}); expected "
                         f"poses the robot holds and the device sees (fkcal design plans them)")
    atomic_write_text(out / "robot.toml", robot_to_toml(robot))
    for name in ("calibration", "validation", "registration"):
        data = getattr(exp, name)
        if data is not None:
            atomic_write_text(out / f"{name}.csv",
                              measurements_to_csv(data, robot, extra={"payload_n": exp.payload_n[name]}))
    atomic_write_text(out / "truth.json", json_text("truth", truth_json(robot, sim), sort_keys=True))
    if world.tool_mesh is not None and world.assets_dir is not None:  # scene.xml refers to assets/<mesh>
        atomic_write_bytes(out / "assets" / world.tool_mesh, (world.assets_dir / world.tool_mesh).read_bytes())
    atomic_write_text(out / "scene.xml", sim.scene.spec.to_xml())
    manifest = manifest_json(options, robot, exp) | scene_provenance(options.scene, scenes_dir)
    atomic_write_text(out / "manifest.json", json_text("manifest", manifest, sort_keys=True))
    return sim, exp


def truth_json(robot: Robot, sim: Simulator) -> dict:
    layout = ParameterLayout.for_robot(robot)
    return {
        "params": {n: float(v) for n, v in zip(layout.names, sim.beta_true, strict=True)},
        "T_cmm_base": sim.world.T_cmm_base.tolist(),
        "T_flange_tool": {t.name: sim.T_flange_tools[k].tolist() for k, t in enumerate(robot.tools)},
        "torque_gain": sim.torque_gain.tolist(),
        "canonical": list(sim.world.canonical),
        "note": "params in SI; DH parameters in 'canonical' are held at nominal (no physical meaning, 5.3)",
    }


def manifest_json(options: SimulateOptions, robot: Robot, exp: Experiment) -> dict:
    versions = {"fkcal": metadata.version("fkcal"), "numpy": np.__version__, "mujoco": mujoco.__version__}
    import scipy

    versions["scipy"] = scipy.__version__
    return {
        "scene": options.scene,
        "seed": options.seed,
        "options": {"truth": options.truth, "unmodeled": options.unmodeled, "cartridge": options.cartridge,
                    "tip_model": options.tip_model if options.cmm == "oct" else None,
                    "background": options.background if options.cmm == "oct" else None,
                    "cmm": options.cmm or ("tracker" if robot.measurement.kind == "P" else "ideal-pz"),
                    "poses": None if options.poses is None else Path(options.poses).name,
                    "keep_volumes": bool(options.keep_volumes)},
        "versions": versions,
        "counts": {name: getattr(exp, name).n_poses for name in ("registration", "calibration", "validation")},
        "rejected": exp.rejected,
        "T_cmm_base_registration_estimate": exp.T_cmm_base_estimate.tolist(),
    }


def scene_xml(scene: str, scenes_dir: Path | None = None) -> str:
    """The committed ``scenes/<scene>/scene.xml``: the default true world, seed 0."""
    robot, world = load_scene(SimulateOptions(scene=scene), scenes_dir)
    return Simulator(robot, world, np.random.default_rng([0, 0])).scene.spec.to_xml()
