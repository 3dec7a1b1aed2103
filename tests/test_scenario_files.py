"""Scenario, robot and URDF files: good ones load, bad ones are refused with file, key, value and what is allowed."""
from __future__ import annotations

import textwrap

import numpy as np
import pytest

from hil_sim import scenario
from hil_sim.errors import ConfigError
from arm_description import load_builtin, load_urdf_robot


@pytest.mark.parametrize("name", scenario.shipped_names())
def test_every_shipped_scenario_loads(name):
    sc = scenario.load(name)
    assert sc.duration_s > 0 and sc.commands, name
    assert sc.commands[0].cmd == "enable"


def _bad(text: str, tmp_path, match: str):
    p = tmp_path / "bad.toml"
    p.write_text(textwrap.dedent(text))
    with pytest.raises(ConfigError, match=match) as e:
        scenario.load(p)
    assert str(p) in str(e.value)  # the message names the file
    return e.value


@pytest.mark.parametrize("text, match", [
    ('duration_s = "long"', r"duration_s = 'long': expected a finite number"),
    ("duration_s = -1", r"duration_s = -1: expected a number in \(0, 3600\]"),
    ('robot = "puma"', r"robot = 'puma': expected one of lwr7, sea1"),
    ("[initial]\nq_deg = [0, 0]", r"initial.q_deg = \[0, 0\]: expected a list of 7 finite numbers"),
    ("colour = 3", r"colour = 3: expected one of the keys"),
    ("[firmware]\ndebounce_samples = 99", r"firmware.debounce_samples = 99: expected 99 outside the allowed range \[1, 50\]"),
    ("[firmware]\nno_such = 1", r"firmware.no_such = 1: expected a firmware parameter name"),
    ('[[command]]\nt_s = 0.1\ncmd = "jump"', r"command\[1\].cmd = 'jump': expected one of 'enable'"),
    ('[[command]]\nt_s = 0.1\ncmd = "move"\nq_deg = [0, 0, 0, 0, 0, 90, 0]',
     r"command\[1\].q_deg = .*expected joint 4 within \[-176.00, -4.00\] deg"),
    ('[[obstacle]]\nkind = "body_region"\nregion = "elbowz"\nlink = 4\nsurface_m = [0,0,0]\nnormal = [1,0,0]',
     r"obstacle\[1\].region = 'elbowz': expected one of 'skull'"),
    ('[[obstacle]]\nkind = "wall"\nlink = 9\nsurface_m = [0,0,0]\nnormal = [1,0,0]',
     r"obstacle\[1\].link = 9: expected an integer in \[1, 7\]"),
    ('[[force]]\nshape = "pulse"\nstart_s = 0.1\namplitude = 5\njoint = 2', r"force\[1\].duration_s.*a duration > 0"),
    ("seed = 1.5", r"seed = 1.5: expected an integer"),
    ("this is = not toml = at all", r"expected valid TOML"),
])
def test_a_bad_scenario_is_refused_with_key_value_and_what_is_allowed(tmp_path, text, match):
    _bad(text, tmp_path, match)


def test_a_missing_scenario_names_the_shipped_ones(tmp_path):
    with pytest.raises(ConfigError) as e:
        scenario.load(tmp_path / "nope.toml")
    assert "expected an existing scenario file or one of: " + ", ".join(scenario.shipped_names()) in str(e.value)


def test_set_overrides_reach_the_scenario_and_are_checked():
    sc = scenario.load("hand_impact", {"duration_s": "1.5", "collision_nominal_Nm_j4": "7"})
    assert sc.duration_s == 1.5 and sc.firmware_params["collision_nominal_Nm_j4"] == 7.0
    with pytest.raises(ConfigError, match=r"--set: k_obs_1_s_j1 = '9000': expected 9000 outside the allowed range"):
        scenario.load("hand_impact", {"k_obs_1_s_j1": "9000"})
    with pytest.raises(ConfigError, match=r"--set: colour = '1': expected one of the keys bus, command, "):
        scenario.load("hand_impact", {"colour": "1"})


def test_set_reaches_every_key_of_the_file_by_its_dotted_path_as_the_file_would():
    # GIVEN hand_impact and the same changes made once with --set and once in the file's text
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    for old, new in (('region = "hand"', 'region = "face"'), ("offset_m = [0.04, 0.0, 0.1]", "offset_m = [0.0, 0.0, 0.1]")):
        assert text.count(old) == 1
        text = text.replace(old, new)
    assert "[host]" not in text
    text += "\n[host]\nheartbeat_period_ms = 100\n"
    moves = [i for i, c in enumerate(scenario.load("hand_impact").commands, start=1) if c.cmd == "move"]
    set_sc = scenario.load("hand_impact", {"obstacle.1.region": "face", "obstacle.1.offset_m": "[0, 0, 0.1]",
                                           "host.heartbeat_period_ms": "100",
                                           f"command.{moves[0]}.q_deg": "[10, -10, 30, -100, 40, 120, 90]"})
    file_sc = scenario.parse(text)
    # THEN the scenario is the one the edited file gives (a table the file leaves out is made: [host])
    (a,), (b,) = set_sc.obstacles, file_sc.obstacles
    assert a.region.key == b.region.key == "face" and np.array_equal(a.point.offset_m, b.point.offset_m)
    assert np.array_equal(a.surface_m, b.surface_m)  # placed where the new point is, as from the file
    assert set_sc.host_heartbeat_period_s == file_sc.host_heartbeat_period_s == 0.1
    move = [c for c in set_sc.commands if c.cmd == "move"][0]
    assert np.allclose(np.rad2deg(move.q_rad), [10, -10, 30, -100, 40, 120, 90])
    assert set_sc.overrides["obstacle.1.region"] == "face"  # recorded with the run, as every --set


@pytest.mark.parametrize("key, value, says", [
    ("obstacle.1.region", "elbow", "--set: obstacle.1.region = 'elbow': expected one of 'skull', 'face'"),
    ("obstacle.2.region", "face", "obstacle.N.KEY with N from 1 to 1 (the file's [[obstacle]] entries"),
    ("obstacle.1.colour", "red", "--set: obstacle.1.colour = 'red': expected one of the keys damping_ratio"),
    ("obstacle.1.offset_m", "[0, 0]", "--set: obstacle.1.offset_m = '[0, 0]': expected a list of 3 finite numbers"),
    ("obstacle.1.link", "9", "--set: obstacle.1.link = '9': expected an integer in [1, 7]"),
    ("force.1.amplitude", "3", "expected an entry the file has: it has no [[force]]"),
    ("initial.q_deg.2", "1", "expected a key inside a table (initial.q_deg is a value)"),
    ("obstacle.1", "x", "obstacle.N.KEY with N from 1 to 1"),
    ("obstacle..region", "x", "expected a dotted key"),
])
def test_a_bad_dotted_set_is_refused_naming_the_key_and_what_is_allowed(key, value, says):
    with pytest.raises(ConfigError) as e:
        scenario.load("hand_impact", {key: value})
    assert says in str(e.value)


def test_place_at_q_puts_the_body_surface_where_the_link_point_is_at_that_pose():
    import pinocchio as pin
    sc = scenario.load("hand_impact")
    hand = sc.obstacles[0]
    m = sc.robot.model
    d = m.createData()
    pin.forwardKinematics(m, d, np.deg2rad([30, -45, 0, -135, 0, 90, 45]))
    np.testing.assert_allclose(hand.surface_m, d.oMi[7].act(hand.point.offset_m), atol=1e-12)


URDF_NO_INERTIA = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"/>
  <link name="l1"><inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <link name="l2"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="50" velocity="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="50" velocity="2"/></joint>
</robot>
"""

PARAMS = """
[joint.j1]
gear_ratio = 100
rotor_inertia_kgm2 = 1e-5
stiffness_Nm_rad = 5000
damping_Nms_rad = 2
[joint.j2]
gear_ratio = 100
rotor_inertia_kgm2 = 1e-5
stiffness_Nm_rad = 5000
damping_Nms_rad = 2
"""


def test_a_urdf_link_without_inertia_is_named(tmp_path):
    (tmp_path / "r.urdf").write_text(URDF_NO_INERTIA)
    (tmp_path / "p.toml").write_text(PARAMS)
    with pytest.raises(ConfigError, match=r"joint j2.*the link moved by joint 'j2' needs an <inertial>"):
        load_urdf_robot(tmp_path / "r.urdf", tmp_path / "p.toml")


def test_a_parameter_file_missing_a_joint_or_a_field_is_named(tmp_path):
    urdf = URDF_NO_INERTIA.replace('<link name="l2"/>', '<link name="l2"><inertial><mass value="0.5"/>'
                                   '<inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial></link>')
    (tmp_path / "r.urdf").write_text(urdf)
    (tmp_path / "p.toml").write_text(PARAMS.split("[joint.j2]")[0])
    with pytest.raises(ConfigError, match=r"joint.j2: expected a \[joint.j2\] table \(joints in the URDF: j1, j2\)"):
        load_urdf_robot(tmp_path / "r.urdf", tmp_path / "p.toml")
    (tmp_path / "p.toml").write_text(PARAMS.replace("stiffness_Nm_rad = 5000\ndamping_Nms_rad = 2\n[joint.j2]", "[joint.j2]"))
    with pytest.raises(ConfigError, match=r"joint.j1.stiffness_Nm_rad: expected joint 'j1' needs stiffness_Nm_rad"):
        load_urdf_robot(tmp_path / "r.urdf", tmp_path / "p.toml")
    (tmp_path / "p.toml").write_text(PARAMS)
    robot = load_urdf_robot(tmp_path / "r.urdf", tmp_path / "p.toml")
    assert robot.n == 2 and robot.drives[1].stiffness_Nm_rad == 5000 and robot.drives[0].tau_max_Nm == 50


def test_a_scenario_can_bring_its_own_urdf(tmp_path):
    urdf = URDF_NO_INERTIA.replace('<link name="l2"/>', '<link name="l2"><inertial><mass value="0.5"/>'
                                   '<inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial></link>')
    (tmp_path / "r.urdf").write_text(urdf)
    (tmp_path / "p.toml").write_text(PARAMS)
    (tmp_path / "s.toml").write_text('urdf = "r.urdf"\njoint_params = "p.toml"\n[[command]]\nt_s = 0\ncmd = "enable"\n')
    sc = scenario.load(tmp_path / "s.toml")
    assert sc.robot.n == 2 and sc.robot.name == "r"


def test_builtin_robot_numbers_are_what_the_data_file_says():
    r = load_builtin("lwr7")
    assert r.n == 7 and r.drives[0].gear_ratio == 160 and r.drives[6].gear_ratio == 100
    assert r.model.inertias[1].mass == pytest.approx(4.970684)
    assert all(1e3 <= d.stiffness_Nm_rad <= 1e4 * 1.5 for d in r.drives)


def _robot_variant(tmp_path, old: str, new: str):
    from arm_description import ROBOTS_DIR, load_robot_file
    text = (ROBOTS_DIR / "lwr7.toml").read_text()
    assert old in text
    p = tmp_path / "r.toml"
    p.write_text(text.replace(old, new, 1))
    return load_robot_file, p


@pytest.mark.parametrize("old,new,says", [
    ("stiffness_Nm_rad", "stifness_Nm_rad", r"joint\[1\]\.stifness_Nm_rad = .*did you mean 'stiffness_Nm_rad'"),
    ("friction_coulomb_link_Nm", "friction_coulomb_link_N", "did you mean 'friction_coulomb_link_Nm'"),
    ("mass_kg", "mas_kg", r"joint\[1\]\.link\.mas_kg = .*did you mean 'mass_kg'"),
    ("alpha_rad", "alpha_deg", r"joint\[1\]\.dh\.alpha_deg = .*did you mean 'alpha_rad'"),
])
def test_a_robot_file_refuses_an_unknown_key_and_names_the_near_one(tmp_path, old, new, says):
    """A typo must not leave its value at the default (friction 0); entries are counted from 1, as the
    file's [[joint]] tables are."""
    load_robot_file, p = _robot_variant(tmp_path, old, new)
    with pytest.raises(ConfigError, match=says):
        load_robot_file(p)


def test_a_joint_parameter_file_refuses_unknown_keys_and_joints_the_urdf_lacks(tmp_path):
    from pathlib import Path
    data = Path(__file__).parent / "data"
    text = (data / "tree_arm_joints.toml").read_text()
    key = next(k for k in ("stiffness_Nm_rad", "gear_ratio") if k in text)
    (tmp_path / "typo.toml").write_text(text.replace(key, key[:-1], 1))
    with pytest.raises(ConfigError, match=f"did you mean '{key}'"):
        load_urdf_robot(data / "tree_arm.urdf", tmp_path / "typo.toml")
    (tmp_path / "extra.toml").write_text(text + "\n[joint.no_such_joint]\ngear_ratio = 100\n")
    with pytest.raises(ConfigError, match="joint.no_such_joint = .*one of the keys"):
        load_urdf_robot(data / "tree_arm.urdf", tmp_path / "extra.toml")


@pytest.mark.parametrize("name, value, says", [
    ("sensor_deadline_us", 5000, r"command\[2\].value = 5000.0: expected a deadline below the cycle time: at most "
                                 r"900 us \(0.9 of the 1000 us cycle\)"),
    ("debounce_samples", 99, r"command\[2\].value = 99.0: expected .*\[1, 50\]"),
    ("aux_period_ticks", 5, r"command\[2\].name = 'aux_period_ticks': expected a writable parameter "
                            r"\(aux_period_ticks is read-only\)"),
])
def test_a_parameter_written_by_a_command_is_checked_as_set_checks_it(tmp_path, name, value, says):
    """GIVEN hand_impact (timed bus) with a [[command]] that writes a parameter the firmware would refuse
    WHEN the scenario loads THEN it is refused there, naming the entry as the file counts it (the second
    [[command]], though it runs first), as --set refuses the same value."""
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    second = text.index("[[command]]", text.index("[[command]]") + 1)
    f = tmp_path / "s.toml"
    f.write_text(text[:second] + f'[[command]]\nt_s = 0.01\ncmd = "param"\nname = "{name}"\nvalue = {value}\n\n'
                 + text[second:])
    with pytest.raises(ConfigError, match=says):
        scenario.load(f)
    if name != "aux_period_ticks":  # --set refuses the same value (the deadline when the loop is configured)
        from hil_sim.loop import firmware_config
        with pytest.raises(ConfigError):
            firmware_config(scenario.load("hand_impact", {name: str(value)}))


def test_a_scripted_host_heartbeat_slower_than_the_firmware_timeout_is_refused(tmp_path):
    """A scenario's host that heartbeats is supervised from its first heartbeat: a period of 600 ms against
    the default 500 ms timeout would fault the arm between two heartbeats, so the file is refused, naming both;
    with the timeout raised to 1000 ms it loads."""
    text = scenario.SCENARIOS_DIR.joinpath("sea_impact.toml").read_text() + "\n[host]\nheartbeat_period_ms = 600\n"
    f = tmp_path / "s.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=r"host.heartbeat_period_ms = 600.0: expected a heartbeat period shorter "
                                          r"than the firmware's heartbeat_timeout_ms \(500 ms\)"):
        scenario.load(f)
    assert scenario.load(f, {"heartbeat_timeout_ms": "1000"}).host_heartbeat_period_s == 0.6
    with pytest.raises(ConfigError, match=r"--set: heartbeat_timeout_ms = 400"):
        scenario.load(f, {"heartbeat_timeout_ms": "400"})


def test_a_random_moves_workload_fills_the_run_with_moves_at_the_firmwares_limits():
    from joint_firmware import params as P
    from joint_firmware.trajectory import PointToPoint
    sc = scenario.load("free_motion_long")
    moves = [c for c in sc.commands if c.cmd == "move"]
    lo, hi = sc.robot.array("q_min_rad"), sc.robot.array("q_max_rad")
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * 0.7
    v = np.array(P.per_joint(P.defaults(), "v_max_rad_s", 7))
    a = np.array(P.per_joint(P.defaults(), "a_max_rad_s2", 7))
    # every target inside the middle 70 % of each joint's range, each move sent once the one before has
    # had its minimum duration at the firmware's limits, until the run's end
    assert len(moves) > 20 and moves[0].t_s == pytest.approx(0.2) and 55.0 < moves[-1].t_s < 60.0
    q = sc.q0_rad
    for prev, nxt in zip(moves, moves[1:]):
        assert np.all(np.abs(np.array(prev.q_rad) - mid) <= half + 1e-12)
        gap = nxt.t_s - prev.t_s
        assert gap == pytest.approx(PointToPoint.min_duration_s(q, prev.q_rad, v, a) + 0.01)
        q = prev.q_rad
    # the targets come from the seed (and --set seed changes them), the duration from --set as well
    again = scenario.load("free_motion_long")
    other = scenario.load("free_motion_long", {"seed": "2", "duration_s": "10"})
    assert [c.q_rad for c in again.commands] == [c.q_rad for c in sc.commands]
    assert other.commands[1].q_rad != sc.commands[1].q_rad and max(c.t_s for c in other.commands) < 10.0


def test_the_arm_keeps_moving_for_the_whole_workload_and_nothing_is_declared():
    from hil_sim.loop import Loop
    sc = scenario.load("free_motion_long", {"duration_s": "12"})
    loop = Loop(sc)
    speeds = []
    loop.run(on_tick=lambda lp: speeds.append(float(np.max(np.abs(lp.plant.dq)))))
    windows = np.array(speeds[500:]).reshape(-1, 500).max(axis=1)  # every half second from 0.5 s on
    assert np.all(windows > 0.2), windows  # never at rest for half a second
    assert not [e for e in loop.fw.events if e[1] in ("contact", "collision")]


def test_a_body_placed_against_the_points_travel_faces_its_approach_and_one_the_arm_starts_in_is_refused():
    import pinocchio as pin
    # GIVEN hand_impact's hand moved to link 3, whose point (off the link's axis) lies behind the base axis
    # and so travels the other way under the base rotation: with hand_impact's own normal the arm would
    # start 79 mm inside the hand (the point on link 3's capsule that faces it; 133 mm at the point as given)
    with pytest.raises(ConfigError, match=r"obstacle\[1\] = 'hand': expected an obstacle the arm starts outside of: "
                                          r"link 3's point is 79 mm inside it at the initial pose"):
        scenario.load("hand_impact", {"obstacle.1.link": "3"})
    with pytest.raises(ConfigError, match=r"link 3's point is 133 mm inside it"):
        scenario.load("hand_impact", {"obstacle.1.link": "3", "obstacle.1.on_surface": "false"})
    # WHEN the normal is 'against_travel'
    sc = scenario.load("hand_impact", {"obstacle.1.link": "3", "obstacle.1.normal": "against_travel"})
    (hand,) = sc.obstacles
    # THEN it is minus the velocity of the point as given (projected on link 3's surface) along the
    # joint-space line from the start to place_at_q (finite differences of Pinocchio's forward kinematics),
    # the contact is the point of link 3's surface that faces the hand, and it starts outside the hand
    from arm_description import surfaces
    model, data = sc.robot.model, sc.robot.model.createData()
    q0, q1 = sc.q0_rad, np.deg2rad([30, -45, 0, -135, 0, 90, 45])

    def point(q, offset_m=hand.point.offset_m):
        pin.forwardKinematics(model, data, q)
        return data.oMi[3].act(np.asarray(offset_m, float))
    given = surfaces.project(sc.robot.surfaces[2], [0.04, 0.0, 0.1])
    h = 1e-6
    v = (point(q1 + h * (q1 - q0), given) - point(q1 - h * (q1 - q0), given)) / (2 * h)
    assert np.allclose(hand.normal, -v / np.linalg.norm(v), atol=1e-8)
    assert abs(surfaces.distance_m(sc.robot.surfaces[2], hand.point.offset_m)) < 1e-9
    assert abs(hand.gap_m(point(q1))) < 1e-9 and hand.gap_m(point(q0)) > 0.01
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    text = text.replace("place_at_q_deg = [30, -45, 0, -135, 0, 90, 45]", "surface_m = [0.5, 0.3, 0.6]")
    with pytest.raises(ConfigError, match="'against_travel' with place_at_q_deg"):
        scenario.parse(text, overrides={"obstacle.1.normal": "against_travel"})
