"""Bring your own robot: URDF arms from example-robot-data (a test dependency, pip install
example-robot-data) with the joint-parameter files shipped in examples/, and the checks on what a user
writes: locked joints, refused joint types, named frames, the motor counter's reach, multi-turn joints."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from arm_description import ConfigError, load_urdf_robot
from hil_sim import scenario
from hil_sim.run import run_scenario

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PANDA = "package://example-robot-data/robots/panda_description/urdf/panda.urdf"
UR5 = "package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"


def _urdf(uri: str) -> Path:
    return scenario._package_path(uri, None, "urdf")


def test_the_panda_hand_impact_runs_on_the_timed_bus_with_its_fingers_locked():
    sc = scenario.load(str(EXAMPLES / "panda" / "hand_impact.toml"))
    assert sc.robot.n == 7 and sc.bus.model == "timed" and sc.command_frames == "fd"
    # the fingers' masses stay (welded to the hand), their joints go
    assert [sc.robot.model.names[i] for i in range(1, 8)] == [f"panda_joint{j}" for j in range(1, 8)]
    res = run_scenario(sc)
    (c,) = res.contacts
    assert c.link == 7 and c.peak_force_N > 50
    kinds = [d["kind"] for d in res.to_json()["detections"]]
    assert "collision" in kinds and res.faults == [] and res.verdict()["ok"], (kinds, res.faults)


def test_the_ur5_hand_impact_runs_on_the_timed_fd_bus_from_past_the_half_turn():
    # GIVEN 6 joints (the FD command frame carries them in its first 6 slots) and the base at 200 degrees,
    # a legal pose of a +-2 pi joint that a single-turn link reading would place at -160 degrees
    sc = scenario.load(str(EXAMPLES / "ur5" / "hand_impact.toml"))
    assert sc.robot.n == 6 and sc.command_frames == "fd" and np.degrees(sc.q0_rad[0]) == pytest.approx(200)
    res = run_scenario(sc)
    # THEN no fault at start-up (it was DEFLECTION_LIMIT at t = 0) nor later, and the impact on link 6 is
    # declared a collision within 10 ms of its onset, isolated to link 6
    assert res.faults == [], res.faults
    (c,) = res.contacts
    j = res.to_json()
    first = next(d for d in j["detections"] if d["kind"] == "collision")
    assert c.link == 6 and 0 < first["t_s"] - c.onset_s <= 0.010, (first, c.onset_s)
    assert first["isolated_link"] == 6 and res.verdict()["ok"]


def test_the_firmware_reads_a_multi_turn_joint_in_the_turn_the_rotor_is_in():
    from hil_sim.loop import Loop
    sc = scenario.load(str(EXAMPLES / "ur5" / "hand_impact.toml"), {"duration_s": "0.05"})
    loop = Loop(sc)
    loop.run()
    # the base at 200 degrees: the link encoder's single-turn reading (-160) placed in the rotor's turn
    assert loop.fw.q[0] == pytest.approx(np.radians(200), abs=1e-3)
    assert abs(loop.fw.q[0] - loop.plant.q[0]) < 1e-4 and loop.fw.fault_code.name == "NONE"


def test_a_prismatic_joint_is_refused_by_name_with_the_lock_joints_hint(tmp_path):
    params = EXAMPLES / "panda" / "panda_joints.toml"
    with pytest.raises(ConfigError, match=r"joint panda_finger_joint1 = 'prismatic': expected a revolute joint.*"
                                          r"lock_joints = \[\"panda_finger_joint1\"\]"):
        load_urdf_robot(_urdf(PANDA), params)
    with pytest.raises(ConfigError, match=r"lock_joints.panda_finger_joint3: expected a joint of the URDF: .*"
                                          r"did you mean 'panda_finger_joint[12]'"):
        load_urdf_robot(_urdf(PANDA), params, ["panda_finger_joint3"])
    with pytest.raises(ConfigError, match=r"lock_joints.panda_finger_joint1 = 0.5: expected a position within the "
                                          r"joint's limits \[0, 0.04\]"):
        load_urdf_robot(_urdf(PANDA), params, {"panda_finger_joint1": 0.5, "panda_finger_joint2": 0.0})
    robot = load_urdf_robot(_urdf(PANDA), params, ["panda_finger_joint1", "panda_finger_joint2"])
    full = pin.buildModelFromUrdf(str(_urdf(PANDA)))
    # locked, the fingers' mass rides on link 7: the arm's total mass is the URDF's
    mass = lambda m: sum(m.inertias[i].mass for i in range(1, m.njoints))
    assert robot.n == 7 and mass(robot.model) == pytest.approx(mass(full), rel=1e-12)


CONTINUOUS = """<?xml version="1.0"?>
<robot name="spin">
  <link name="base"/>
  <link name="l1"><inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="turntable" type="continuous"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/></joint>
</robot>
"""


def test_a_continuous_joint_is_refused_by_name_with_why(tmp_path):
    (tmp_path / "spin.urdf").write_text(CONTINUOUS)
    (tmp_path / "spin.toml").write_text("[joint.turntable]\ngear_ratio = 100\nrotor_inertia_kgm2 = 1e-5\n"
                                        "stiffness_Nm_rad = 5000\ndamping_Nms_rad = 2\n")
    with pytest.raises(ConfigError, match=r"joint turntable = 'continuous': expected a revolute joint with <limit "
                                          r"lower=\.\.\. upper=\.\.\.>: .*\(cos, sin\).*more than one turn is fine"):
        load_urdf_robot(tmp_path / "spin.urdf", tmp_path / "spin.toml")


def _scenario_file(tmp_path, head: str, obstacle: str = "") -> Path:
    p = tmp_path / "s.toml"
    p.write_text("duration_s = 0.1\n" + head + "\n" + obstacle)
    return p


def test_robot_and_urdf_together_and_urdf_keys_without_a_urdf_are_refused(tmp_path):
    params = EXAMPLES / "ur5" / "ur5_joints.toml"
    with pytest.raises(ConfigError, match="robot = 'lwr7': expected either robot .* or urdf with joint_params, "
                                          "not both"):
        scenario.load(str(_scenario_file(tmp_path, f'robot = "lwr7"\nurdf = "{UR5}"\njoint_params = "{params}"')))
    with pytest.raises(ConfigError, match="lock_joints = .*expected no such key without urdf"):
        scenario.load(str(_scenario_file(tmp_path, 'lock_joints = ["a"]')))
    with pytest.raises(ConfigError, match=r"robot = 'arm.urdf': .*robot \.toml file \(a URDF goes in the urdf key"):
        scenario.load(str(_scenario_file(tmp_path, 'robot = "arm.urdf"')))
    with pytest.raises(ConfigError, match="urdf = 'package://no-such-pkg/x.urdf': expected a package:// path to an "
                                          "installed package"):
        scenario.load(str(_scenario_file(tmp_path, f'urdf = "package://no-such-pkg/x.urdf"\njoint_params = "{params}"')))


OBSTACLE = """
[[obstacle]]
name = "hand"
kind = "body_region"
region = "hand"
{where}
offset_m = [0.0, 0.04, 0.0]
surface_m = [0.5, 0.0, 0.3]
normal = [0.0, 0.0, 1.0]
"""


def test_a_contact_point_on_a_named_frame_is_that_frame_s_point(tmp_path):
    params = EXAMPLES / "ur5" / "ur5_joints.toml"
    head = f'urdf = "{UR5}"\njoint_params = "{params}"\n[initial]\nq_deg = [200, -90, 90, -90, -90, 0]'
    sc = scenario.load(str(_scenario_file(tmp_path, head, OBSTACLE.format(where='frame = "tool0"'))))
    (ob,) = sc.obstacles
    model = sc.robot.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, sc.q0_rad)
    fid = model.getFrameId("tool0")
    # the link that carries tool0 (wrist 3, a fixed frame on it), and the point where Pinocchio puts it
    assert ob.point.link == model.frames[fid].parentJoint == 6
    want = data.oMf[fid].act(np.array([0.0, 0.04, 0.0]))
    got = data.oMi[ob.point.link].act(np.asarray(ob.point.offset_m, float))
    np.testing.assert_allclose(got, want, atol=1e-12)
    for where, says in (('frame = "tool"', r"obstacle\[1\]\.frame = 'tool': expected a frame of the robot: .*did you "
                                          r"mean 'tool0'"),
                        ('frame = "base_link"', "expected a frame on a moving link"),
                        ('frame = "tool0"\nlink = 6', "either link or frame, not both")):
        with pytest.raises(ConfigError, match=says):
            scenario.load(str(_scenario_file(tmp_path, head, OBSTACLE.format(where=where))))


def test_a_link_whose_collision_is_partly_a_mesh_gets_a_guessed_capsule_and_keeps_its_given_contact_point(tmp_path):
    """UR5's wrist 3 has a mesh for itself and a 1 cm box for its ee_link: the box alone would be its whole
    surface. It gets the stand-in capsule too, from the joint to tool0 (its farthest frame), marked guessed;
    an obstacle there stays at the point given (on a guess, on_surface is asked, not defaulted)."""
    from arm_description import surfaces
    params = EXAMPLES / "ur5" / "ur5_joints.toml"
    head = f'urdf = "{UR5}"\njoint_params = "{params}"\n[initial]\nq_deg = [200, -90, 90, -90, -90, 0]'
    sc = scenario.load(str(_scenario_file(tmp_path, head, OBSTACLE.format(where='frame = "tool0"'))))
    prims = sc.robot.surfaces[5]
    assert [(p.kind, p.guessed) for p in prims] == [("box", False), ("capsule", True)]
    X = sc.robot.model.frames[sc.robot.model.getFrameId("tool0")].placement  # in wrist 3's joint frame
    tool0 = X.translation
    cap = prims[1]
    ends = [cap.T[:3, 3] + s * cap.dims[1] / 2 * cap.T[:3, 2] for s in (-1, 1)]
    np.testing.assert_allclose(sorted(ends, key=np.linalg.norm), [np.zeros(3), tool0], atol=1e-12)
    (ob,) = sc.obstacles
    np.testing.assert_allclose(ob.point.offset_m, X.act(np.array([0.0, 0.04, 0.0])), atol=1e-12)
    asked = scenario.load(str(_scenario_file(tmp_path, head, OBSTACLE.format(where='frame = "tool0"\non_surface = true'))))
    assert abs(surfaces.distance_m(prims, asked.obstacles[0].point.offset_m)) < 1e-9


def test_a_joint_range_the_rotor_counter_cannot_reach_is_refused(tmp_path):
    text = (EXAMPLES / "ur5" / "ur5_joints.toml").read_text().replace(
        "[joint.elbow_joint]\ngear_ratio = 101", "[joint.elbow_joint]\ngear_ratio = 400\nq_min_rad = -6.2\nq_max_rad = 6.2")
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"joint.elbow_joint.q_min_rad = -6.2: expected \|q\| < 4.02 rad: the rotor "
                                          r"counter \(23 bits, 16384 counts a turn, gear ratio 400\)"):
        load_urdf_robot(_urdf(UR5), tmp_path / "p.toml")
