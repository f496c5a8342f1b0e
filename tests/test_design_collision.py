"""Self-collision veto of a design (calib.design.collision; docs/design.md, 5)."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import random_robot

from calib.design import (
    Candidates,
    DesignError,
    InformationModel,
    constraints_from_dict,
    design,
    load_constraints,
    sample_feasible,
)
from calib.design.collision import CollisionCheck
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import load_robot

ROOT = Path(__file__).resolve().parents[1]
L, R = 0.3, 0.02  # link length and capsule radius of the planar arm [m]

# Three links in the xy plane, hinges about z: link3 can fold back onto link1.
PLANAR = f"""<mujoco model="planar3">
  <worldbody>
    <geom type="plane" size="1 1 0.1" contype="0" conaffinity="0"/>
    <body name="link1_link">
      <joint name="joint1_joint" type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 {L} 0 0" size="{R}" contype="0" conaffinity="0"/>
      <body name="link2_link" pos="{L} 0 0">
        <joint name="joint2_joint" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 0 {L} 0 0" size="{R}" contype="0" conaffinity="0"/>
        <body name="link3_link" pos="{L} 0 0">
          <joint name="joint3_joint" type="hinge" axis="0 0 1"/>
          <geom type="capsule" fromto="0 0 0 {L} 0 0" size="{R}" contype="0" conaffinity="0"/>
          BODY3
        </body>
      </body>
    </body>
  </worldbody>
  CONTACT
</mujoco>
"""


def _scene(tmp_path: Path, name: str = "arm.xml", body3: str = "", contact: str = "", joint: str = "_joint") -> Path:
    text = PLANAR.replace("BODY3", body3).replace("CONTACT", contact).replace("_joint", joint)
    path = tmp_path / name
    path.write_text(text)
    return path


def _seg_dist(p, q, a, b) -> float:
    """Distance between 2-D segments pq and ab."""

    def cross(o, u, v):
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

    def point_seg(x, s, e):
        d = e - s
        t = np.clip(np.dot(x - s, d) / np.dot(d, d), 0.0, 1.0)
        return float(np.linalg.norm(x - (s + t * d)))

    d1, d2, d3, d4 = cross(a, b, p), cross(a, b, q), cross(p, q, a), cross(p, q, b)
    if d1 * d2 < 0 and d3 * d4 < 0:
        return 0.0
    return min(point_seg(p, a, b), point_seg(q, a, b), point_seg(a, p, q), point_seg(b, p, q))


def exact_distance(q: np.ndarray) -> float:
    """Signed distance of the link1 and link3 capsules by plane geometry [m]."""
    q2, q3 = q[1], q[2]
    start = np.array([L + L * math.cos(q2), L * math.sin(q2)])
    end = start + L * np.array([math.cos(q2 + q3), math.sin(q2 + q3)])
    return _seg_dist(start, end, np.zeros(2), np.array([L, 0.0])) - 2 * R


LIMITS = np.array([[-2.5, 2.5], [1.0, 2.5], [1.0, 2.5]])  # elbows bent: link3 often folds onto link1
LIMITS_TOML = "[joints]\nlimits = [[-2.5, 2.5], [1.0, 2.5], [1.0, 2.5]]\n"
FOLDED = np.array([0.3, 2.0, 2.5])  # link3 points down-left and crosses link1 near x = 0.12
APART = np.array([0.0, 2.0, 1.0])  # link3 points left, 0.27 m above link1


@pytest.fixture()
def robot3():
    return random_robot(np.random.default_rng(3), "RRR", n_tools=1, compliance=False)


# --- the check against plane geometry -------------------------------------------------------


def test_known_poses_collide_or_not(tmp_path):
    check = CollisionCheck(_scene(tmp_path), LIMITS)
    assert check.pairs == (("link1_link", "link3_link"),)  # adjacent pairs and the floor are never checked
    assert check.auto_ignored == ()
    assert exact_distance(FOLDED) == pytest.approx(-2 * R)  # the segments cross
    assert exact_distance(APART) > 0.2
    assert np.all((FOLDED >= LIMITS[:, 0]) & (FOLDED <= LIMITS[:, 1]))
    assert check.collides(np.array([FOLDED, APART, np.zeros(3)])).tolist() == [True, False, False]
    assert check.distances(FOLDED, distmax=1.0)[0, 0] == pytest.approx(-2 * R, abs=1e-9)
    assert check.contacts(FOLDED) == (("link1_link", "link3_link"),)
    assert check.contacts(APART) == ()
    # joint 1 moves the whole arm: no effect on self-collision
    assert check.collides(FOLDED + [2.0, 0, 0])[0]


def test_signed_distance_and_margin_match_geometry(tmp_path):
    check = CollisionCheck(_scene(tmp_path), LIMITS)
    rng = np.random.default_rng(0)
    q = rng.uniform(LIMITS[:, 0], LIMITS[:, 1], size=(400, 3))
    exact = np.array([exact_distance(x) for x in q])
    got = check.distances(q, distmax=10.0)[:, 0]
    sep = exact > 0  # separated capsules: exact distance (MuJoCo's penetration depth is not the segment formula)
    assert sep.sum() > 100 and (~sep).sum() > 20
    np.testing.assert_allclose(got[sep], exact[sep], atol=1e-9)
    assert np.all(got[~sep] <= 1e-12)
    np.testing.assert_array_equal(check.collides(q), exact < 0)
    for margin in (0.01, 0.05):
        wide = CollisionCheck(_scene(tmp_path), LIMITS, margin=margin)
        clear = np.abs(exact - margin) > 1e-9
        np.testing.assert_array_equal(wide.collides(q)[clear], (exact < margin)[clear])
        assert (wide.collides(q) & ~(exact < 0)).any()  # the margin adds near misses


def test_welded_excluded_and_ignored_pairs(tmp_path):
    tip = f'<body name="tip_link" pos="{L} 0 0"><geom type="sphere" size="{2 * R}"/></body>'
    check = CollisionCheck(_scene(tmp_path, body3=tip), LIMITS)
    # tip is welded to link3: never checked against link3, adjacent to link2 like link3
    assert set(check.pairs) == {("link1_link", "link3_link"), ("link1_link", "tip_link")}
    check = CollisionCheck(_scene(tmp_path, body3=tip), LIMITS, ignore=[("link3_link", "link1_link")])
    assert check.pairs == (("link1_link", "tip_link"),)
    exclude = '<contact><exclude body1="link1_link" body2="link3_link"/></contact>'
    check = CollisionCheck(_scene(tmp_path, contact=exclude), LIMITS)
    assert check.pairs == () and not check.collides(FOLDED)[0]
    assert "never rejects" in check.notes[0]


def test_always_overlapping_pair_is_reported_not_checked(tmp_path):
    # link4 starts where link3 ends, through a geometry-less body: their capsules always overlap.
    wrist = (
        f'<body name="wrist_link" pos="{L} 0 0"><joint name="joint4_joint" axis="0 1 0"/>'
        '<inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>'
        f'<body name="hand_link"><joint name="joint5_joint" axis="0 0 1"/>'
        f'<geom type="capsule" fromto="0 0 0 {L} 0 0" size="{R}"/></body></body>'
    )
    lim5 = np.array([[-2.5, 2.5]] * 5)
    check = CollisionCheck(_scene(tmp_path, body3=wrist), lim5)
    assert check.auto_ignored == (("link3_link", "hand_link"),)
    assert ("link1_link", "link3_link") in check.pairs and ("link1_link", "hand_link") in check.pairs
    assert "link3_link/hand_link" in check.notes[0]
    assert not check.collides(np.zeros(5))[0]
    silent = CollisionCheck(_scene(tmp_path, body3=wrist), lim5, ignore=[("link3_link", "hand_link")])
    assert silent.auto_ignored == () and silent.notes == ()


def test_default_joint_names_fall_back_to_export_naming(tmp_path):
    check = CollisionCheck(_scene(tmp_path, joint=""), LIMITS)  # joint1, joint2, joint3
    assert check.joints == ("joint1", "joint2", "joint3")
    assert check.collides(FOLDED)[0]


# --- design.toml ------------------------------------------------------------------------------


def _toml(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "design.toml"
    path.write_text("format = 1\n" + body)
    return path


def test_design_toml_collision_table(tmp_path, robot3, monkeypatch):
    sub = tmp_path / "cfg"
    sub.mkdir()
    _scene(sub)
    path = _toml(sub, '[collision]\nscene = "arm.xml"\nmargin_m = 0.005\nignore = []\n')
    monkeypatch.chdir(tmp_path)  # the scene is found next to design.toml, not in the working directory
    con = load_constraints(path, robot3)
    assert isinstance(con.collision, CollisionCheck)
    assert con.collision.scene == sub / "arm.xml" and con.collision.margin == 0.005
    assert con.collision.joints == ("joint1_joint", "joint2_joint", "joint3_joint")
    assert con.collides(np.array([FOLDED, APART])).tolist() == [True, False]
    assert load_constraints(_toml(sub, ""), robot3).collision is None


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ('[collision]\nscene = "arm.xml"\nmargins = 0.1\n', r"unknown key 'margins'"),
        ("[collision]\nmargin_m = 0.1\n", r"collision: missing key 'scene'"),
        ('[collision]\nscene = "nothere.xml"\n', r"nothere\.xml.*file not found"),
        ('[collision]\nscene = "broken.xml"\n', r"broken\.xml.*does not load as MJCF"),
        (
            '[collision]\nscene = "arm.xml"\njoints = ["joint1_joint", "elbow", "joint3_joint"]\n',
            r"'elbow' is not a joint of arm\.xml; its joints are \['joint1_joint', 'joint2_joint', 'joint3_joint'\]",
        ),
        ('[collision]\nscene = "arm.xml"\njoints = ["joint1_joint"]\n', r"collision\.joints: expected 3"),
        ('[collision]\nscene = "arm.xml"\nmargin_m = -0.01\n', r"collision\.margin_m: expected a distance >= 0"),
        ('[collision]\nscene = "arm.xml"\nignore = ["link1_link"]\n', r"collision\.ignore: expected a list"),
        ('[collision]\nscene = "arm.xml"\nignore = [["link1_link", "base"]]\n', r"'base' is not a body of the robot"),
        ("[collision]\nscene = 3\n", r"collision\.scene: expected an MJCF file name"),
    ],
)
def test_design_toml_collision_errors(tmp_path, robot3, body, match):
    _scene(tmp_path)
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><body></worldbody></mujoco>")
    path = _toml(tmp_path, body)
    with pytest.raises(DesignError, match=match) as err:
        load_constraints(path, robot3)
    assert str(path) in str(err.value)


def test_joint_kind_must_match_the_robot(tmp_path):
    robot = random_robot(np.random.default_rng(3), "RPR", n_tools=1, compliance=False)
    with pytest.raises(DesignError, match=r"'joint2_joint' is a hinge joint but robot joint 2 is prismatic"):
        constraints_from_dict({"collision": {"scene": "arm.xml"}}, robot, base=_scene(tmp_path).parent)


# --- wired into the design ----------------------------------------------------------------------


@pytest.fixture()
def planar(tmp_path, robot3):
    _scene(tmp_path)
    con = load_constraints(_toml(tmp_path, LIMITS_TOML + '[collision]\nscene = "arm.xml"\n'), robot3)
    beta = nominal_vector(robot3)
    info = InformationModel(robot3, beta, ParameterLayout.for_robot(robot3).names, None)
    return robot3, con, info


def test_satisfied_includes_the_veto(planar):
    robot, con, info = planar
    q = np.array([FOLDED, APART])
    cand = Candidates(q, np.zeros(2, dtype=int))
    assert np.all(con.evaluate(q, info.features(cand)) >= 0)  # within every other constraint
    assert con.satisfied(q, info.features(cand)).tolist() == [False, True]
    plain = dataclasses.replace(con, collision=None)
    assert plain.satisfied(q, info.features(cand)).tolist() == [True, True]


def test_sampler_returns_only_non_colliding_poses(planar):
    robot, con, info = planar
    got = sample_feasible(info, con, 300, np.random.default_rng(1))
    assert got.n == 300
    assert all(exact_distance(x) >= 0 for x in got.q)
    free = sample_feasible(info, dataclasses.replace(con, collision=None), 300, np.random.default_rng(1))
    assert sum(exact_distance(x) < 0 for x in free.q) > 15  # the veto had something to reject


def test_pool_filter_keeps_only_non_colliding_poses(planar):
    robot, con, info = planar
    rng = np.random.default_rng(2)
    pool = Candidates(rng.uniform(LIMITS[:, 0], LIMITS[:, 1], size=(600, 3)), np.zeros(600, dtype=int))
    hit = np.array([exact_distance(x) < 0 for x in pool.q])
    assert 20 < hit.sum() < 300
    res = design(robot, 12, method="pool", constraints=con, pool=pool, seed=0)
    assert res.n_candidates == int((~hit).sum())
    assert any(
        f"{hit.sum()} of 600 pool poses violate the constraints ({hit.sum()} of them self-collide)" in w
        for w in res.warnings
    )
    assert all(exact_distance(x) >= 0 for x in res.poses.q)
    assert all(res.constraints_satisfied)


class _HalfSpace:
    """A stand-in veto: q1 > 0 'collides'. Counts the vetoed single poses (polished optima)."""

    notes = ()

    def __init__(self):
        self.vetoed_optima = 0

    def collides(self, q):
        q = np.asarray(q)
        out = q[:, 0] > 0
        if q.shape[0] == 1:
            self.vetoed_optima += int(out[0])
        return out


def test_point_search_rejects_colliding_optima(planar):
    robot, con, info = planar
    veto = _HalfSpace()
    res = design(robot, 8, method="point", constraints=dataclasses.replace(con, collision=veto), seed=0)
    assert np.all(res.poses.q[:, 0] <= 0)
    assert veto.vetoed_optima > 0  # SLSQP did leave the allowed half; those optima were rejected
    assert all(res.constraints_satisfied)


def test_point_design_with_the_mujoco_veto(planar):
    robot, con, info = planar
    res = design(robot, 8, method="point", constraints=con, seed=0)
    assert all(exact_distance(x) >= 0 for x in res.poses.q)
    assert all(res.constraints_satisfied)


# --- the bench scenes ---------------------------------------------------------------------------


def test_ar607_scene_loads_and_most_poses_pass():
    robot = load_robot(ROOT / "scenes/ar607/robot.toml")
    con = constraints_from_dict({"collision": {"scene": "scene.xml"}}, robot, base=ROOT / "scenes/ar607")
    check = con.collision
    assert check.joints == tuple(f"joint{i}_joint" for i in range(1, 7))
    # the capsules of link2/link4 (through the short elbow link3) and link4/link6 (through the
    # geometry-less link5) overlap at every pose: built-in overlaps, reported, not vetoed
    assert set(check.auto_ignored) == {("link2_link", "link4_link"), ("link4_link", "link6_link")}
    assert ("link1_link", "link4_link") in check.pairs
    q = np.random.default_rng(5).uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], size=(500, 6))
    assert check.collides(q).mean() < 0.4  # most random poses pass
    assert not check.collides(np.zeros(6))[0]
    folded = np.array([-1.7555, -1.0868, 1.6514, -1.4493, -0.0592, 5.9611])  # forearm against the column
    assert ("link1_link", "link4_link") in check.contacts(folded)


def test_iriss_scene_loads_and_no_pose_collides():
    robot = load_robot(ROOT / "scenes/iriss/robot.toml")
    con = constraints_from_dict({"collision": {"scene": "scene.xml"}}, robot, base=ROOT / "scenes/iriss")
    # the bodies of Figure 7.1 (world.toml [[link]] geom): arc guide, stage, cartridge, handpiece
    assert ("link2_link", "link4_link") in con.collision.pairs
    q = np.random.default_rng(5).uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], size=(200, 4))
    assert not con.collides(q).any()


def test_import_calib_does_not_import_mujoco():
    code = (
        "import sys, calib, calib.design, calib.design.collision\n"
        "from calib.design import load_constraints\n"
        "assert 'mujoco' not in sys.modules, 'mujoco imported'\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=ROOT)
