"""Plant physics: each test asserts a law of mechanics, not the code's current output."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest

from hil_sim.contacts import BodyRegionContact, LinkPoint, WallContact
from hil_sim.electronics import JointElectronics, SensorSettings
from hil_sim.iso15066 import REGIONS
from hil_sim.plant import FlexibleJointPlant
from arm_description import load_builtin, override_drives
from joint_firmware import protocol

LOSSLESS = dict(damping_Nms_rad=0.0, friction_viscous_link_Nms_rad=0.0, friction_coulomb_link_Nm=0.0,
                friction_viscous_motor_Nms_rad=0.0, friction_coulomb_motor_Nm=0.0)
NO_FRICTION = {k: v for k, v in LOSSLESS.items() if k != "damping_Nms_rad"}
Q_START = np.array([0.3, -0.5, 0.2, -2.0, 0.4, 1.5, 0.6])


def _energy_drift(plant: FlexibleJointPlant, seconds: float) -> float:
    """max |E(t) - E(0)| over the run, relative to the largest kinetic energy reached."""
    e0 = plant.energy_J()["total"]
    worst, ke_max = 0.0, 0.0
    for k in range(int(round(seconds / 0.001))):
        plant.step(0.001)
        if k % 5 == 0:
            e = plant.energy_J()
            worst = max(worst, abs(e["total"] - e0))
            ke_max = max(ke_max, e["link_kinetic"] + e["rotor_kinetic"])
    assert ke_max > 1.0, "the arm must actually move for the test to mean anything"
    return worst / ke_max


def test_energy_is_conserved_over_10s_of_the_7dof_arm_released_under_gravity():
    # GIVEN D = 0, no friction, no contact, zero motor torque, the default integrator settings
    # and the arm released at rest from a non-equilibrium pose with relaxed springs
    plant = FlexibleJointPlant(override_drives(load_builtin("lwr7"), LOSSLESS), end_stops=False)
    plant.set_state(Q_START, theta_rad=Q_START)
    # THEN total energy drifts less than 1e-4 (relative) over 10 s
    assert _energy_drift(plant, 10.0) < 1e-4


def test_energy_is_conserved_from_a_violently_predeflected_start_with_four_substeps():
    # 5 mrad on every spring: a 60 Nm kick on joint 1; the documented setting for such starts
    plant = FlexibleJointPlant(override_drives(load_builtin("lwr7"), LOSSLESS), end_stops=False, substeps=4)
    plant.set_state(Q_START, theta_rad=Q_START + 0.005)
    assert _energy_drift(plant, 10.0) < 1e-4


def test_held_motors_give_the_static_deflection_K_inverse_g():
    # GIVEN rotors locked by the brakes and damped springs, no friction (Coulomb friction would leave a band)
    q = np.array([0.2, -0.6, 0.1, -1.8, 0.3, 1.4, 0.5])
    base = load_builtin("lwr7")
    M = pin.crba(base.model, base.model.createData(), q)
    # damping ratio 0.3 on each locked-rotor spring: settles in well under a second
    D = 2 * 0.3 * np.sqrt(base.array("stiffness_Nm_rad") * np.diag(M))
    robot = override_drives(base, NO_FRICTION)
    robot.drives = [dataclasses.replace(d, damping_Nms_rad=float(D[j])) for j, d in enumerate(robot.drives)]
    plant = FlexibleJointPlant(robot)
    plant.set_state(q, theta_rad=q)  # springs relaxed: the links sag until K (theta - q) = g(q)
    brake = np.ones(7)
    for _ in range(4000):
        plant.step(0.001, np.zeros(7), brake)
    # THEN theta - q equals K^-1 g(q) at the final configuration, per joint, within 1e-6 rad
    deflection = plant.theta - plant.q
    expected = plant.gravity_Nm(plant.q) / plant.K
    assert np.max(np.abs(deflection - expected)) < 1e-6
    assert np.max(np.abs(plant.dq)) < 1e-5
    assert np.max(np.abs(expected)) > 1e-4  # gravity really loads the springs


def _frequency_rad_s(signal: np.ndarray, dt_s: float) -> float:
    s = signal - signal.mean()
    idx = np.nonzero((s[:-1] < 0) & (s[1:] >= 0))[0]
    times = idx * dt_s + dt_s * (-s[idx] / (s[idx + 1] - s[idx]))  # linear interpolation of crossings
    periods = np.diff(times)
    assert len(periods) >= 5
    return 2 * math.pi / periods.mean()


def _sea_plant(**kw):
    robot = override_drives(load_builtin("sea1"), LOSSLESS)
    return robot, FlexibleJointPlant(robot, gravity=False, **kw)


def test_locked_rotor_oscillates_at_sqrt_K_over_J_link():
    robot, plant = _sea_plant()
    J = pin.crba(plant.model, plant.data, np.zeros(1))[0, 0]
    K = robot.drives[0].stiffness_Nm_rad
    plant.set_state([0.01], theta_rad=[0.0])
    qs = []
    for _ in range(1000):
        plant.step(0.001, np.zeros(1), np.ones(1))
        qs.append(plant.q[0])
    assert _frequency_rad_s(np.array(qs), 0.001) == pytest.approx(math.sqrt(K / J), rel=0.01)


def test_free_rotor_oscillates_at_the_two_mass_frequency():
    robot, plant = _sea_plant()
    J = pin.crba(plant.model, plant.data, np.zeros(1))[0, 0]
    d = robot.drives[0]
    plant.set_state([0.01], theta_rad=[0.0])
    defl = []
    for _ in range(1000):
        plant.step(0.001, np.zeros(1), np.zeros(1))
        defl.append(plant.theta[0] - plant.q[0])
    expected = math.sqrt(d.stiffness_Nm_rad * (1 / J + 1 / d.B_kgm2))
    assert _frequency_rad_s(np.array(defl), 0.001) == pytest.approx(expected, rel=0.01)
    assert expected / math.sqrt(d.stiffness_Nm_rad / J) > 1.2  # the two laws are really distinguishable


@pytest.mark.parametrize("side", [+1, -1])
def test_a_rotor_held_beyond_an_end_stop_rests_where_spring_and_stop_balance(side):
    # GIVEN the 1-DoF joint without gravity or friction (damping D only), its rotor locked 50 mrad past
    # a joint limit: the spring pulls the link into the stop
    robot = override_drives(load_builtin("sea1"), NO_FRICTION)
    plant = FlexibleJointPlant(robot, gravity=False)
    d = robot.drives[0]
    limit = d.q_max_rad if side > 0 else d.q_min_rad
    plant.set_state([limit - side * 0.01], theta_rad=[limit + side * 0.05])
    for _ in range(1000):
        plant.step(0.001, np.zeros(1), np.ones(1))
    # THEN at rest K (theta - q) = k_stop (q - limit): q - limit = 0.05 K / (K + k_stop), on either side
    K = d.stiffness_Nm_rad
    assert abs(plant.dq[0]) < 1e-6
    assert plant.q[0] - limit == pytest.approx(side * 0.05 * K / (K + plant.k_stop), rel=1e-6)


def test_a_clamped_body_region_pressed_quasi_statically_pushes_back_with_k_times_penetration():
    # GIVEN the 1-DoF pendulum (no gravity) whose tip touches a clamped chest, and a constant motor torque
    robot = override_drives(load_builtin("sea1"), dict(NO_FRICTION, damping_Nms_rad=5.0))
    chest = REGIONS["chest"]
    tip = LinkPoint(link=1, offset_m=np.array([0.0, -0.5, 0.0]))
    # at q = 0 the tip is at (0, 0, -0.5); pushing with positive q moves it along +x
    contact = BodyRegionContact("chest", tip, chest, surface_m=np.array([0.0, 0.0, -0.5]),
                                normal=np.array([-1.0, 0.0, 0.0]), mode="clamping", damping_ratio=1.0)
    plant = FlexibleJointPlant(robot, contacts=[contact], gravity=False)
    plant.set_state([0.0], theta_rad=[0.0])
    tau_m = 5.0
    for _ in range(5000):
        plant.step(0.001, np.array([tau_m]), np.zeros(1))
    # THEN at rest the force is k * penetration and balances the motor torque through the lever
    pin.forwardKinematics(plant.model, plant.kdata, plant.q)
    p = plant.kdata.oMi[1].act(tip.offset_m)
    penetration = -contact.gap_m(p)
    F = plant.truth["chest"].force_mag_N
    assert penetration > 1e-4
    assert F == pytest.approx(chest.stiffness_N_m * penetration, rel=1e-3)
    lever = 0.5 * math.cos(plant.q[0])
    assert F * lever == pytest.approx(tau_m, rel=2e-3)
    assert plant.tau_ext_Nm[0] == pytest.approx(-tau_m, rel=2e-3)


@pytest.mark.parametrize("link", range(1, 8))
def test_contact_torques_equal_J_transpose_F_from_pinocchios_frame_jacobian(link):
    robot = load_builtin("lwr7")
    point = LinkPoint(link=link, offset_m=np.array([0.03, -0.02, 0.05]))
    q = np.array([0.3, -0.4, 0.2, -1.9, 0.5, 1.6, 0.4])
    # a wall filling x < surface, its surface 5 mm beyond the link point: it pushes the point along +x
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, q)
    p0 = data.oMi[link].act(point.offset_m)
    wall = WallContact("wall", point, surface_m=p0 + np.array([0.005, 0.0, 0.0]), normal=np.array([1.0, 0, 0]))
    plant = FlexibleJointPlant(robot, contacts=[wall])
    plant.set_state(q)
    plant.update_truth()
    F = plant.truth["wall"].force_N
    assert np.linalg.norm(F) == pytest.approx(wall.stiffness_N_m * 0.005, rel=1e-6)
    assert plant.truth["wall"].force_mag_N == pytest.approx(float(np.linalg.norm(F)), rel=1e-12)
    # independent: Pinocchio's frame Jacobian at the contact frame, LOCAL_WORLD_ALIGNED
    J = pin.computeFrameJacobian(plant.model, plant.model.createData(), q, point.frame_id,
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
    np.testing.assert_allclose(plant.tau_ext_Nm, J.T @ F, atol=1e-9)
    assert np.all(plant.tau_ext_Nm[link:] == 0)  # joints beyond the link cannot feel it
    # and the plant applies what it reports: ABA with the contact as an external force equals ABA with J^T F
    x = plant.x.copy()
    a_contact = plant.derivative(0.0, x)[plant.npos:plant.npos + 7]
    tau_J = robot.array("stiffness_Nm_rad") * (plant.theta - plant.q)
    a_torque = pin.aba(plant.model, plant.model.createData(), q, np.zeros(7), tau_J + J.T @ F)
    np.testing.assert_allclose(a_contact, a_torque, rtol=1e-7, atol=1e-7)


def _decode_counts(frames, n):
    motor, link = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    for m in frames:
        codec = protocol.codec_for_id(m.arbitration_id)
        if codec.name.startswith("JOINT_SENSORS_"):
            j = int(codec.name.rsplit("_", 1)[1]) - 1
            v = codec.decode(m.data)
            motor[j], link[j] = v["MOTOR_COUNTS"], v["LINK_COUNTS"]
    return motor, link


def test_emitted_encoder_counts_reproduce_the_true_angles_within_one_count():
    robot = load_builtin("lwr7")
    elec = JointElectronics(robot, SensorSettings(motor_zero_counts=123456), seed=1)
    rng = np.random.default_rng(7)
    N, cpr = robot.array("gear_ratio"), robot.array("motor_encoder_cpr")
    for _ in range(50):
        q = rng.uniform(robot.array("q_min_rad"), robot.array("q_max_rad"))
        theta = q + rng.normal(0, 0.003, 7)
        motor, link = _decode_counts(elec.on_sync(0.0, q, theta, np.zeros(7), np.zeros(7)), 7)
        mod = protocol.MOTOR_COUNTS_MODULO
        rotor_counts = (motor - 123456) % mod
        rotor_counts = np.where(rotor_counts >= mod // 2, rotor_counts - mod, rotor_counts)
        theta_meas = rotor_counts * 2 * math.pi / (N * cpr)
        # single-turn reading mapped into the turn centred on the joint's range (joint 6 spans > pi)
        centre = 0.5 * (robot.array("q_min_rad") + robot.array("q_max_rad"))
        q_meas = centre + np.mod(link * 2 * math.pi / (1 << 20) - centre + math.pi, 2 * math.pi) - math.pi
        assert np.all(np.abs(theta_meas - theta) <= 2 * math.pi / (N * cpr))
        assert np.all(np.abs(q_meas - q) <= 2 * math.pi / (1 << 20))
        # double-encoder torque within the quantization bound of both encoders
        K = robot.array("stiffness_Nm_rad")
        bound = K * 0.5 * (2 * math.pi / (N * cpr) + 2 * math.pi / (1 << 20)) * 1.0000001
        assert np.all(np.abs(K * (theta_meas - q_meas) - K * (theta - q)) <= bound)


def test_strain_gauge_reads_the_true_joint_torque_and_a_broken_wire_reads_at_the_rail():
    robot = load_builtin("lwr7")
    s = SensorSettings(sg_noise_counts=0.0, sg_gain_drift_per_K=0.0)
    elec = JointElectronics(robot, s, seed=1)
    q = np.zeros(7)
    theta = np.full(7, 0.001)
    frames = elec.on_sync(0.0, q, theta, np.zeros(7), np.zeros(7))
    aux = {protocol.codec_for_id(m.arbitration_id).name: protocol.codec_for_id(m.arbitration_id).decode(m.data)
           for m in frames if protocol.codec_for_id(m.arbitration_id).name.startswith("JOINT_AUX")}
    gain = s.sg_gain_counts_per_Nm(robot.drives[0].tau_max_Nm)
    tau = (aux["JOINT_AUX_1"]["STRAIN_ADC"] - 32768) / gain
    assert tau == pytest.approx(robot.drives[0].stiffness_Nm_rad * 0.001, abs=1 / gain)
    elec.mods[2].faults.strain_gauge_wire_break = True
    elec.sync_count = 0
    frames = elec.on_sync(0.001, q, theta, np.zeros(7), np.zeros(7))
    v = [protocol.codec("JOINT_AUX_3").decode(m.data) for m in frames if m.arbitration_id == 0x123][0]
    assert v["STRAIN_ADC"] == 65535


def test_joint_modules_drop_bad_commands_and_fall_back_to_the_brake_after_missed_cycles():
    import can
    from joint_firmware.e2e import AliveCounterTx
    robot = load_builtin("sea1")
    elec = JointElectronics(robot, SensorSettings(cmd_timeout_cycles=3), seed=0)
    codec = protocol.codec("JOINT_CMD_1")
    alive = AliveCounterTx()

    def cmd(tau=5.0, corrupt=False, counter=None):
        data = bytearray(codec.encode({"TAU_CMD": tau, "ENABLE": 1, "BRAKE": 0, "FAULT_RESET": 0,
                                       "ALIVE": alive.next() if counter is None else counter}))
        if corrupt:
            data[0] ^= 0xFF
        return can.Message(arbitration_id=codec.frame_id, data=bytes(data), is_extended_id=False)

    for _ in range(5):
        elec.on_frame(cmd())
        tau, brake = elec.end_cycle(0.001)
    m = elec.mods[0]
    assert m.enabled and brake[0] == 0 and tau[0] > 0
    elec.on_frame(cmd(corrupt=True))  # bad CRC: dropped and counted, the driver keeps the last setpoint
    elec.end_cycle(0.001)
    assert m.cmd_dropped == 1 and m.enabled
    for _ in range(2):  # nothing valid for 3 cycles in a row (the corrupted one was the first)
        elec.end_cycle(0.001)
    tau, brake = elec.end_cycle(0.001)
    assert m.flt_cmd_timeout and not m.enabled and brake[0] == 1
    # valid commands alone do not clear it, nor does a fresh enable edge: the latch needs a fault reset
    for _ in range(3):
        elec.on_frame(cmd())
        tau, brake = elec.end_cycle(0.001)
    assert m.flt_cmd_timeout and brake[0] == 1
    off = codec.encode({"TAU_CMD": 0.0, "ENABLE": 0, "BRAKE": 1, "FAULT_RESET": 0, "ALIVE": alive.next()})
    elec.on_frame(can.Message(arbitration_id=codec.frame_id, data=off, is_extended_id=False))
    elec.end_cycle(0.001)
    elec.on_frame(cmd())
    tau, brake = elec.end_cycle(0.001)
    assert m.flt_cmd_timeout and brake[0] == 1
    reset = codec.encode({"TAU_CMD": 0.0, "ENABLE": 0, "BRAKE": 1, "FAULT_RESET": 1, "ALIVE": alive.next()})
    elec.on_frame(can.Message(arbitration_id=codec.frame_id, data=reset, is_extended_id=False))
    elec.end_cycle(0.001)
    assert not m.flt_cmd_timeout  # a FAULT_RESET edge with the cause gone (commands arrive) clears it
    elec.on_frame(cmd())
    tau, brake = elec.end_cycle(0.001)
    assert m.enabled and brake[0] == 0


def test_a_scripted_torque_on_a_joint_acts_and_has_no_force_vector():
    # GIVEN a 3 Nm step on joint 2 of the 7-DoF arm (a [[force]] with joint =, no point)
    from hil_sim.contacts import ForceProfile
    robot = load_builtin("lwr7")
    plant = FlexibleJointPlant(robot, forces=[ForceProfile(name="lean", shape="step", start_s=0.0, amplitude=3.0,
                                                           joint=2)])
    plant.set_state(np.zeros(7))
    plant.step(0.001, np.zeros(7), np.zeros(7))
    # THEN it is the true external torque on joint 2 alone, it acts, and its force is none (0 N, a zero vector)
    tr = plant.truth["lean"]
    np.testing.assert_allclose(plant.tau_ext_Nm, [0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert tr.in_contact and tr.force_mag_N == 0.0 and not np.any(tr.force_N)
