"""The IRISS bodies of Figure 7.1 (issue 12): link shapes from ``[[link]] geom``, the OCT lens
from ``[device.lens]``, and the collision and line-of-sight checks that use them."""

from __future__ import annotations

import dataclasses
import hashlib
import tomllib
import warnings

import mujoco
import numpy as np
import pytest

from calib.design import constraints_from_dict
from calib.design.errors import DesignError
from calib.ik import solve_ik
from calib.kinematics import flange_transforms
from calib.parameters import ParameterLayout
from sim.studies.experiment import CubeCell, cube_settings
from sim.studies.simulate import SCENES_DIR, SimulateOptions, load_scene, scene_xml
from sim.world import Simulator, WorldFileError, load_world, world_from_dict
from sim.world.build import LENS_GEOM, link_transform, shape_geom_name

IRISS = SCENES_DIR / "iriss"
# scenes/ar607/scene.xml as committed before the IRISS shapes (the AR-607 declares none), but for
# the payload body's inertial position, written as its origin since 2026-12-25 (the mass had
# compiled to twice world.toml's offset; tests/test_sim.py checks the torque) and the joints' ranges
# (the robot file's limits, which design --gravity reads for a slide joint).
AR607_SCENE_SHA256 = "8b8b250da9f99e727fe921367cba8ccd28a2fb105a99552ce307bb842988605d"


@pytest.fixture(scope="module")
def iriss():
    return load_scene(SimulateOptions(scene="iriss"))


def _sim(robot, world, seed: int = 0) -> Simulator:
    return Simulator(robot, world, np.random.default_rng(seed))


def _frames(robot, beta_kin: np.ndarray, q: np.ndarray) -> list[np.ndarray]:
    """T_base_link_i, i = 1..h, shape (4, 4) each: (5.7) composed link by link."""
    T, out = np.eye(4), []
    for i, (joint, qi) in enumerate(zip(robot.joints, q, strict=True), start=1):
        J = np.eye(4)
        if joint.kind == "revolute":
            J[:2, :2] = [[np.cos(qi), -np.sin(qi)], [np.sin(qi), np.cos(qi)]]
        else:
            J[2, 3] = qi
        T = T @ J @ link_transform(beta_kin, robot, i)
        out.append(T)
    return out


def _centre(shape) -> np.ndarray:
    return shape.pos if shape.fromto is None else (shape.fromto[:3] + shape.fromto[3:]) / 2


def test_scene_compiles_with_every_shape_and_no_warning(iriss, capfd):
    robot, world = iriss
    path = IRISS / "scene.xml"
    assert path.read_text() == scene_xml("iriss")
    capfd.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = mujoco.MjModel.from_xml_path(str(path))
    assert capfd.readouterr() == ("", "")
    for i, link in enumerate(world.links, start=1):
        assert link.shapes, f"link {i} declares no body"
        for k in range(len(link.shapes)):
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, shape_geom_name(i, k)) >= 0
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, LENS_GEOM) >= 0


def test_each_shape_moves_with_its_link(iriss):
    robot, world = iriss
    sim = _sim(robot, world)
    layout = ParameterLayout.for_robot(robot)
    beta_true = sim.beta_true[layout.kinematic]
    beta_nom = layout.nominal(robot)[layout.kinematic]
    lengths = sum(abs(v) for n, v in world.deviations.items() if n[0] in "adb")
    angles = sum(abs(v) for n, v in world.deviations.items() if n[0] not in "adb")
    m, d = sim.scene.model, sim.data
    rng = np.random.default_rng(12)
    lo, hi = robot.joint_limits.T
    worst = 0.0
    for q in rng.uniform(lo, hi, (20, robot.n_joints)):
        d.qpos[:] = 0.0
        d.qpos[sim.scene.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        true, nominal = _frames(robot, beta_true, q), _frames(robot, beta_nom, q)
        np.testing.assert_allclose(nominal[-1], flange_transforms(robot, beta_nom, q[None])[0], atol=1e-12)
        for i, link in enumerate(world.links, start=1):
            for k, shape in enumerate(link.shapes):
                g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, shape_geom_name(i, k))
                c = np.append(_centre(shape), 1.0)
                np.testing.assert_allclose(d.geom_xpos[g], (true[i - 1] @ c)[:3], atol=1e-9)
                # the nominal DH puts it within the truth's deviations (first order, + 1 %)
                r = np.linalg.norm(c[:3]) + np.linalg.norm(true[i - 1][:3, 3])
                gap = np.linalg.norm(d.geom_xpos[g] - (nominal[i - 1] @ c)[:3])
                assert gap <= 1.01 * (lengths + angles * r) + 1e-6
                worst = max(worst, gap)
    assert 1e-4 < worst < 0.01  # the deviations show, and no shape is misplaced by centimetres


def _steep_pose(robot, world) -> np.ndarray:
    """The tool along the lens axis (tip away from the lens), 12 mm beyond the RCM: the arm
    then rises straight toward the lens."""
    T_base_cmm = np.linalg.inv(world.T_cmm_base)
    target = 0.012 * T_base_cmm[:3, 2]  # the RCM is the base origin
    layout = ParameterLayout.for_robot(robot)
    ik = solve_ik(robot, layout.nominal(robot)[layout.kinematic], target, target_z=T_base_cmm[:3, 2], tool=0,
                  n_starts=8, rng=np.random.default_rng(0))
    assert ik.success
    return ik.q


def test_a_cartridge_in_the_lens_is_a_collision(iriss):
    robot, world = iriss
    sim = _sim(robot, world)
    q = _steep_pose(robot, world)
    meas = sim.measure(q, 0)
    assert meas.reading.rejected == "collision" and meas.reading.p is None
    m, d = sim.scene.model, sim.data
    lens = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, LENS_GEOM)
    cartridge = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, shape_geom_name(3, 0))
    assert mujoco.mj_geomDistance(m, d, cartridge, lens, 0.0, None) < 0
    # a lens 30 cm away leaves the arm free
    far = dataclasses.replace(world, lens=dataclasses.replace(world.lens, working_distance_m=0.3))
    assert _sim(robot, far).measure(q, 0).reading.rejected != "collision"


def test_a_link_in_the_beam_blocks_the_view(iriss):
    robot, world = iriss
    q = _steep_pose(robot, world)
    far = dataclasses.replace(world, lens=dataclasses.replace(world.lens, working_distance_m=0.3))
    # the handpiece (link 4, from 10 mm behind the imaged tip), the cartridge (link 3) and
    # the carriage (link 2, on the tool axis 120 mm behind the RCM) stand in the beam; each
    # alone blocks it, without all three the tip is seen
    assert _sim(robot, far).measure(q, 0).reading.rejected == "line of sight"

    def without(*indices: int) -> str:
        links = [dataclasses.replace(x, shapes=()) if i in indices else x for i, x in enumerate(far.links, start=1)]
        return _sim(robot, dataclasses.replace(far, links=tuple(links))).measure(q, 0).reading.rejected

    assert without(2, 3) == without(2, 4) == without(3, 4) == "line of sight"
    assert without(2, 3, 4) == ""


def test_nominal_cube_poses_are_clear(iriss):
    """The experiment's own poses (tip in the cube, phi >= phi_th) meet neither check."""
    robot, world = iriss
    sim = _sim(robot, world)
    cell = CubeCell(robot, sim, np.random.default_rng(3), cube_settings(world))
    cell.register()
    assert len(cell.random_points("calibration", 12).q) == 12
    reasons = {k for counts in cell.rejected.values() for k in counts}
    assert not reasons & {"collision", "line of sight"}, cell.rejected


def _world_data() -> dict:
    return tomllib.loads((IRISS / "world.toml").read_text())


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["link"][1]["geom"][0].update(colour=[1, 0, 0, 1]), "link[1].geom[0]: unknown key 'colour'"),
    (lambda d: d["link"][0]["geom"][0].update(type="cone"), "link[0].geom[0].type"),
    (lambda d: d["link"][2]["geom"][0].update(half_size=[0.01, -0.01, 0.01]), "link[2].geom[0].half_size"),
    (lambda d: d["link"][3]["geom"][0].update(fromto=[0, 0, 0, 0, 0, 0]), "link[3].geom[0].fromto"),
    (lambda d: d["link"][0]["geom"][1].update(radius=0.01), "link[0].geom[1]: unknown key 'radius'"),
    (lambda d: d["device"]["lens"].update(diameter=0.03), "device.lens: unknown key 'diameter'"),
])
def test_a_bad_shape_entry_is_a_one_line_error(iriss, tmp_path, edit, key):
    robot, _ = iriss
    data = _world_data()
    edit(data)
    with pytest.raises(WorldFileError) as err:
        world_from_dict(data, robot, source="scenes/iriss/world.toml")
    msg = str(err.value)
    assert msg.startswith("scenes/iriss/world.toml: ") and key in msg and len(msg.splitlines()) == 1


def test_the_world_file_round_trips(iriss):
    robot, world = iriss
    again = load_world(IRISS / "world.toml", robot)
    assert [len(link.shapes) for link in again.links] == [len(link.shapes) for link in world.links] == [8, 2, 2, 2]


def test_the_ar607_scene_is_unchanged():
    path = SCENES_DIR / "ar607" / "scene.xml"
    assert scene_xml("ar607") == path.read_text()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == AR607_SCENE_SHA256


def test_the_design_veto_reads_the_iriss_bodies(iriss):
    robot, _ = iriss
    con = constraints_from_dict({"collision": {"scene": "scene.xml"}}, robot, base=IRISS)
    assert ("link1_link", "link3_link") in con.collision.pairs and ("link2_link", "link4_link") in con.collision.pairs
    assert con.collision.auto_ignored == ()
    # the arms never reach each other: a self-collision veto of this robot rejects nothing
    q = np.random.default_rng(5).uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], size=(200, 4))
    assert not con.collides(q).any()
    d = con.collision.distances(q, distmax=1.0)
    assert d.min() > 0.001


def test_the_design_veto_keeps_the_arm_out_of_the_lens(iriss):
    robot, world = iriss
    table = {"collision": {"scene": "scene.xml", "obstacles": ["device_link"]}}
    con = constraints_from_dict(table, robot, base=IRISS)
    assert ("link3_link", "device_link") in con.collision.pairs
    sim = _sim(robot, world)
    cell = CubeCell(robot, sim, np.random.default_rng(3), cube_settings(world))
    cell.register()
    q = np.array(cell.random_points("calibration", 8).q)
    assert not con.collides(q).any()  # the experiment's poses pass ...
    steep = _steep_pose(robot, world)
    assert con.collides(steep)[0]  # ... the arm in the lens does not
    assert ("link3_link", "device_link") in con.collision.contacts(steep)
    assert not constraints_from_dict({"collision": {"scene": "scene.xml"}}, robot, base=IRISS).collides(steep)[0]


def test_an_unknown_obstacle_is_named(iriss):
    robot, _ = iriss
    with pytest.raises(DesignError, match="obstacles: 'link2_link' is not a body outside the robot"):
        constraints_from_dict({"collision": {"scene": "scene.xml", "obstacles": ["link2_link"]}}, robot, base=IRISS)


def test_the_exchanged_cartridge_shows_and_checks_its_own_tool():
    """--cartridge exchanged: scene.xml and the collision checks kept the 20 G tip for the 23 G
    tool the OCT images (audit I); the world now takes <tool_mesh stem>_<cartridge>.stl."""
    robot, world = load_scene(SimulateOptions("iriss", cartridge="exchanged"))
    assert world.tool_mesh == "ia_tip_exchanged.stl"
    xml = Simulator(robot, world, np.random.default_rng([0, 0])).scene.spec.to_xml()
    assert 'file="ia_tip_exchanged.stl"' in xml and 'file="ia_tip.stl"' not in xml
    assert load_scene(SimulateOptions("iriss"))[1].tool_mesh == "ia_tip.stl"
