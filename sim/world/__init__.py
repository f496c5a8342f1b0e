"""The simulated world: what only the simulator knows (the truth), compiled in MuJoCo.

``world`` reads ``world.toml``; ``build`` makes the MjSpec of the true geometry;
``statics`` solves the static equilibrium under gravity and joint springs; ``simulator``
puts the robot at rest pose by pose and lets the device (:mod:`sim.devices`) measure.
The world imports ``calib`` only for the robot file and the parameter names, never its
kinematics.
"""

from sim.world.build import SceneModel, compile_scene
from sim.world.settings import CubeExperiment, ExperimentError, TrackerSectorExperiment, parse_experiment
from sim.world.simulator import PoseMeasurement, Simulator
from sim.world.world import Link, Unmodeled, World, WorldFileError, load_world, world_from_dict

__all__ = [
    "CubeExperiment",
    "ExperimentError",
    "Link",
    "PoseMeasurement",
    "SceneModel",
    "Simulator",
    "TrackerSectorExperiment",
    "Unmodeled",
    "World",
    "WorldFileError",
    "compile_scene",
    "load_world",
    "parse_experiment",
    "world_from_dict",
]
