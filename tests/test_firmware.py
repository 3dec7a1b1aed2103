"""Firmware core: faults, host service, reaction laws, telemetry, robustness against any frame."""
from __future__ import annotations


import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from host_tools import builders
from joint_firmware import params as P
from joint_firmware import protocol
from joint_firmware.e2e import E2eResult
from joint_firmware.protocol import Command, FaultCode, ParamOp, State, Status, Strategy
from rig import READY_Q, Rig


def test_the_firmware_comes_up_disabled_and_enables_on_command():
    rig = Rig()
    rig.tick()
    rig.tick()
    assert rig.fw.state is State.DISABLED
    tau, en, br = rig.commands()
    assert en == [0] * 7 and br == [1] * 7 and np.all(tau == 0)
    rig.send(builders.enable(5))
    rig.tick()
    assert rig.fw.state is State.OPERATIONAL
    resp = rig.response()
    assert resp["SEQ"] == 5 and resp["CMD_ID"] == Command.ENABLE and resp["STATUS"] == Status.OK


def test_holding_torque_builds_with_the_brake_on_then_the_brake_releases():
    rig = Rig()
    rig.to_operational()
    g = rig.gravity(rig.q)
    brakes = []
    for _ in range(200):
        rig.tick()
        tau, en, br = rig.commands()
        brakes.append(br[1])
    assert brakes[0] == 1 and brakes[-1] == 0
    np.testing.assert_allclose(tau, g, atol=0.05)  # PD + gravity compensation at rest is g(q)


def test_the_residual_reports_a_static_external_torque():
    rig = Rig()
    rig.run(3)
    ext = np.array([0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0])  # below the contact threshold of joint 4 (4.5 Nm)
    rig.set_pose(READY_Q, tau_ext=ext)
    rig.run(200)
    np.testing.assert_allclose(rig.fw.r, ext, atol=0.05)


# ---- faults: each class gives its code and joint, a safe state, and stays until reset

def _operational_rig(**kw) -> Rig:
    rig = Rig(**kw)
    rig.to_operational()
    rig.run(150)  # brake released, holding
    return rig


def _expect_fault(rig: Rig, code: FaultCode, joint: int) -> None:
    assert rig.fw.state is State.FAULT, rig.fw.state
    assert rig.fw.fault_code is code and rig.fw.fault_joint == joint
    tau, en, br = rig.commands()
    assert en == [0] * rig.n and br == [1] * rig.n and np.all(tau == 0)  # stop and brake
    telem = []
    for _ in range(int(rig.fw.pv["telemetry_period_ticks"])):
        rig.tick()
        telem += Rig.decoded(rig.last_tx, "TELEM_STATE")
    assert telem and telem[-1]["STATE"] == State.FAULT
    assert (telem[-1]["FAULT_CODE"], telem[-1]["FAULT_JOINT"]) == (code, joint)  # reported to the host
    rig.run(20)
    assert rig.fw.state is State.FAULT  # kept until a reset


def _frames_without(rig: Rig, joint: int):
    return [m for m in rig.sensor_frames() if m.arbitration_id != 0x110 + joint]


def test_a_sensor_timeout_faults_with_the_joint_after_n_missed_cycles():
    rig = _operational_rig()
    n = int(rig.fw.pv["sensor_timeout_cycles"])
    for k in range(n):
        assert rig.fw.state is State.OPERATIONAL, k
        rig.tick(frames=_frames_without(rig, 3))
    _expect_fault(rig, FaultCode.SENSOR_TIMEOUT, 3)


def _mutate(rig: Rig, joint: int, fn):
    out = []
    for m in rig.sensor_frames():
        if m.arbitration_id == 0x110 + joint:
            m = can.Message(arbitration_id=m.arbitration_id, data=fn(bytearray(m.data)), is_extended_id=False)
        out.append(m)
    return out


def test_bad_crc_frames_fault_as_e2e_crc_after_the_limit():
    rig = _operational_rig()
    for _ in range(int(rig.fw.pv["e2e_error_limit"])):
        rig.tick(frames=_mutate(rig, 2, lambda d: d[:7] + bytes([d[7] ^ 0x5A])))
    _expect_fault(rig, FaultCode.E2E_CRC, 2)
    assert rig.fw.counters["frames_bad"] >= 3


def test_a_repeated_alive_counter_faults_as_e2e_counter():
    rig = _operational_rig()
    frames = rig.sensor_frames()
    stale = [m for m in frames if m.arbitration_id == 0x115]
    rig.tick(frames=frames)
    for _ in range(int(rig.fw.pv["e2e_error_limit"])):
        rig.tick(frames=[m for m in rig.sensor_frames() if m.arbitration_id != 0x115] + stale)
    _expect_fault(rig, FaultCode.E2E_COUNTER, 5)


def test_a_wrong_length_faults_as_e2e_length():
    rig = _operational_rig()
    for _ in range(int(rig.fw.pv["e2e_error_limit"])):
        rig.tick(frames=_mutate(rig, 7, lambda d: d[:6]))
    _expect_fault(rig, FaultCode.E2E_LENGTH, 7)


def test_an_encoder_jump_faults():
    rig = _operational_rig()
    q = rig.q.copy()
    q[3] += 0.05  # 50 mrad in one tick, beyond encoder_jump_rad = 20 mrad
    rig.q = q
    rig.theta = rig.theta + np.eye(7)[3] * 0.05
    rig.tick()
    _expect_fault(rig, FaultCode.ENCODER_JUMP, 4)


def test_a_strain_gauge_drifting_slowly_is_followed_by_the_fusion_but_still_faults_past_the_limit():
    # GIVEN the fusion on (0.2 s, its correction bounded to the default 2 Nm) and joint 2's bridge offset
    # drifting at 10 Nm/s
    rig = _operational_rig(params={"sg_fusion_s": 0.2})
    from joint_firmware import kernels
    for k in range(3000):
        rig.elec.mods[1].faults.strain_gauge_offset_Nm = 0.01 * k
        rig.tick()
        if k == 1000:  # 10 Nm of drift: under the 15 Nm limit; the fused torque followed it to its 2 Nm bound,
            # so the residual moved by no more than that and nothing was declared
            assert rig.fw.state is State.OPERATIONAL and not [e for e in rig.fw.events if e[1] in ("contact", "collision")]
            assert rig.fw._est[kernels.EST_SG_BIAS, 1] == pytest.approx(2.0)
            assert abs(rig.fw.r[1]) < 2.2
        if rig.fw.state is State.FAULT:
            break
    # THEN the plausibility check, which compares the gauge with the double-encoder torque, faults once the
    # drift passes its 15 Nm
    _expect_fault(rig, FaultCode.TORQUE_PLAUSIBILITY, 2)
    assert 1500 <= k < 1700, k


def test_a_deflection_beyond_the_springs_range_faults():
    # the strain gauge would saturate first on a stiff joint (and report a rail); check deflection alone
    rig = _operational_rig(params={"strain_gauge_check": 0})
    for k in range(40):  # drift the rotor slowly (no jump) until |theta - q| > 0.02 rad
        rig.theta = rig.theta + np.eye(7)[1] * 0.0015
        rig.tick()
        if rig.fw.state is State.FAULT:
            break
    _expect_fault(rig, FaultCode.DEFLECTION_LIMIT, 2)


@pytest.mark.parametrize("fusion_s", [0.0, 0.2])
def test_strain_gauge_disagreement_and_a_broken_wire_fault_as_torque_plausibility(fusion_s):
    # (with the strain-gauge fusion on too: the check compares the gauge with the double-encoder torque)
    rig = _operational_rig(params={"sg_fusion_s": fusion_s})
    rig.elec.mods[1].faults.strain_gauge_offset_Nm = 20.0  # joint 2's bridge offset drifted by 20 Nm (limit: 15 Nm)
    for _ in range(60):
        rig.tick()
        if rig.fw.state is State.FAULT:
            break
    _expect_fault(rig, FaultCode.TORQUE_PLAUSIBILITY, 2)

    rig = _operational_rig(params={"sg_fusion_s": fusion_s})
    rig.elec.mods[5].faults.strain_gauge_wire_break = True
    rig.run(12)
    _expect_fault(rig, FaultCode.TORQUE_PLAUSIBILITY, 6)


def test_a_gauge_saturated_by_a_load_the_encoders_see_is_not_a_broken_wire():
    # GIVEN joint 6's spring deflected until its torque is 1.2 times the gauge's full scale (a stiff impact
    # on the wrist: seen on the impact grid, link 7 against the skull at 0.55 m/s), the rotor moved slowly
    from joint_firmware import kernels
    rig = _operational_rig()
    fw, j = rig.fw, 5
    full_scale_Nm = (kernels.SG_RAIL_HIGH - fw._jf[j, kernels.JF_SG_OFFSET]) / fw._jf[j, kernels.JF_SG_GAIN]
    target_rad = 1.2 * full_scale_Nm / fw.K[j]
    assert target_rad < fw.pv["deflection_limit_rad"]  # a legal deflection, not DEFLECTION_LIMIT's business
    railed = 0
    for k in range(120):
        rig.theta = rig.theta + np.eye(7)[j] * min(target_rad / 40, target_rad - (rig.theta[j] - rig.q[j]))
        rig.tick()
        railed += int(fw._ji[j, kernels.SG_FRESH] and fw._ji[j, kernels.SG_ADC] == kernels.SG_RAIL_HIGH)
    # THEN the gauge read its upper rail, and the firmware took it as saturation: no fault, no cause
    assert railed >= 5, railed
    assert fw.state is not State.FAULT and fw.fault_code is FaultCode.NONE, (fw.state, fw.fault_code)
    assert not fw.causes
    # AND the same rail with the spring back at its holding load is a broken wire: fault at the next reading
    rig.theta = rig.theta - np.eye(7)[j] * (rig.theta[j] - rig.q[j])  # within encoder_jump_rad
    rig.elec.mods[j].faults.strain_gauge_wire_break = True
    rig.run(12)
    _expect_fault(rig, FaultCode.TORQUE_PLAUSIBILITY, 6)


def test_a_driver_fault_and_an_encoder_error_fault():
    rig = _operational_rig()
    rig.elec.mods[0].faults.driver_fault = True
    rig.run(3)
    _expect_fault(rig, FaultCode.DRIVER_FAULT, 1)
    rig = _operational_rig()
    rig.elec.mods[6].faults.link_encoder_wire_break = True
    rig.run(2)
    _expect_fault(rig, FaultCode.ENCODER_ERROR, 7)


def test_a_missing_host_heartbeat_faults_when_enabled():
    rig = Rig(params={"heartbeat_timeout_ms": 50, "heartbeat_supervision": 1})  # FROM_ENABLE
    rig.to_operational()
    for k in range(40):
        rig.send(builders.heartbeat(k))
        rig.tick()
    assert rig.fw.state is State.OPERATIONAL
    rig.run(52)
    _expect_fault(rig, FaultCode.HEARTBEAT_TIMEOUT, 0)


def test_by_default_a_host_that_dies_in_the_middle_of_a_move_stops_the_arm_within_the_timeout():
    """GIVEN the default configuration (heartbeat_timeout_ms 500, supervision from the host's first
    heartbeat) and a host that sends HEARTBEAT every 100 ms WHEN it dies in the middle of a move THEN the
    arm is in FAULT with HEARTBEAT_TIMEOUT 500 ms after its last heartbeat (to the tick), drives disabled
    and brakes engaged; a host that never sent a heartbeat is not supervised; one that says goodbye is no
    longer."""
    rig = Rig()
    assert rig.fw.pv["heartbeat_timeout_ms"] == 500 and rig.fw.pv["heartbeat_supervision"] == 0
    rig.to_operational()
    rig.run(150)
    seq = 100
    for k in range(300):  # 0.3 s of a host heartbeating
        if k % 100 == 0:
            rig.send(builders.heartbeat(seq))
            seq += 1
        rig.tick()
    target = READY_Q + np.deg2rad([30, 0, 0, 0, 0, 0, 0])
    rig.send(builders.heartbeat(seq), *builders.move_frames(seq + 1, list(target), 2.0))
    rig.tick()
    last_heartbeat = rig.k - 1
    for _ in range(499):  # the host is gone mid-move: 499 ms later still moving
        rig.tick()
    assert rig.fw.state is State.OPERATIONAL and rig.fw.dq_ref[0] != 0.0
    rig.run(2)
    _expect_fault(rig, FaultCode.HEARTBEAT_TIMEOUT, 0)
    fault_tick = [t for t, label, _, _ in rig.fw.events if label == "fault:HEARTBEAT_TIMEOUT"][0]
    assert 500 <= fault_tick - last_heartbeat <= 501
    rig.run(200)
    assert all(m.brake for m in rig.elec.mods) and not any(m.enabled for m in rig.elec.mods)
    # a host that never heartbeats (jointctl's one-shot commands) is not watched
    quiet = _operational_rig()
    quiet.run(1000)
    assert quiet.fw.state is State.OPERATIONAL
    # a host that says goodbye is no longer watched
    bye = _operational_rig()
    bye.send(builders.heartbeat(1))
    bye.run(100)
    bye.send(builders.heartbeat(2, goodbye=True))
    bye.run(1000)
    assert bye.fw.state is State.OPERATIONAL


def _answer(rig: Rig, seq: int, ticks: int = 30) -> dict:
    """Tick until the HOST_RESP with this sequence number comes (a RESET may wait for the modules)."""
    for _ in range(ticks):
        rig.tick()
        for v in Rig.decoded(rig.last_tx, "HOST_RESP"):
            if v["SEQ"] == seq:
                return v
    raise AssertionError(f"no answer to request {seq} in {ticks} ticks")


def test_reset_recovers_only_when_the_cause_is_gone():
    # GIVEN a gate-driver fault latched in module 1
    rig = _operational_rig()
    rig.elec.mods[0].faults.driver_fault = True
    rig.run(3)
    assert rig.fw.state is State.FAULT
    # WHEN the host resets while the gate driver is still faulty THEN it is refused, naming the cause
    rig.send(builders.reset_fault(9))
    r = _answer(rig, 9)
    assert r["STATUS"] == Status.NOT_ALLOWED and r["VALUE"] == FaultCode.DRIVER_FAULT and rig.fw.state is State.FAULT
    assert rig.elec.mods[0].flt_gate  # the module kept its latch: its cause is there
    # WHEN the gate driver is healthy again (nothing else touched: the module's latch is still set)
    rig.elec.mods[0].faults.driver_fault = False
    rig.run(5)
    assert rig.elec.mods[0].flt_gate
    rig.send(builders.reset_fault(10))
    # THEN the firmware's FAULT_RESET edge clears the module's latch and the RESET is answered OK
    assert _answer(rig, 10)["STATUS"] == Status.OK
    assert not rig.elec.mods[0].latched_fault
    rig.run(3)
    assert rig.fw.state is State.DISABLED and rig.fw.fault_code is FaultCode.NONE
    rig.send(builders.enable(11))
    rig.run(150)
    assert rig.fw.state is State.OPERATIONAL and rig.elec.mods[0].enabled


# ---- host service

def test_commands_answer_with_their_sequence_number_and_status():
    rig = Rig()
    rig.run(3)
    rig.send(builders.ack(17))
    rig.tick()
    r = rig.response()
    assert (r["SEQ"], r["CMD_ID"], r["STATUS"], r["DETAIL"]) == (17, Command.ACK, Status.NOT_ALLOWED, State.DISABLED)
    rig.send(builders.command(0x0E, 18))  # a CMD_ID the protocol does not define
    rig.tick()
    assert rig.response()["STATUS"] == Status.UNKNOWN_COMMAND and rig.response()["SEQ"] == 18
    rig.send(builders.command(Command.SET_TARGET, 22, 1, 0.1))  # a target belongs to a MOVE of the enabled arm
    rig.tick()
    assert (rig.response()["STATUS"], rig.response()["DETAIL"]) == (Status.NOT_ALLOWED, State.DISABLED)
    rig.send(builders.enable(23))
    rig.run(2)
    rig.send(builders.command(Command.SET_TARGET, 19, 4, 1.0))  # joint 4's range is [-3.0718, -0.0698]
    rig.tick()
    r = rig.response()
    assert r["STATUS"] == Status.BAD_ARGUMENT and r["DETAIL"] == 2 and r["VALUE"] == pytest.approx(-0.0698, abs=1e-6)
    rig.send(builders.command(Command.SET_TARGET, 20, 9, 0.0))
    rig.tick()
    assert rig.response()["STATUS"] == Status.BAD_ARGUMENT and rig.response()["DETAIL"] == 3
    rig.send(builders.command(Command.SET_STRATEGY, 21, 9))
    rig.tick()
    # the largest strategy is the bound: RETRACT (5) since issue 20
    assert rig.response()["STATUS"] == Status.BAD_ARGUMENT and rig.response()["VALUE"] == max(Strategy) == 5


def test_a_safety_parameter_cannot_be_written_while_operational():
    rig = Rig()
    rig.run(3)
    rig.send(builders.param_write(1, "collision_nominal_Nm_j4", 7.5))
    rig.tick()
    assert rig.response(name="PARAM_RESP")["STATUS"] == Status.OK
    assert rig.fw.pv["collision_nominal_Nm_j4"] == 7.5
    rig.to_operational()
    rig.send(builders.param_write(2, "collision_nominal_Nm_j4", 20.0))
    rig.tick()
    r = rig.response(name="PARAM_RESP")
    assert r["STATUS"] == Status.NOT_ALLOWED and r["VALUE"] == State.OPERATIONAL
    assert rig.fw.pv["collision_nominal_Nm_j4"] == 7.5
    # a non-safety parameter may change at any time
    rig.send(builders.param_write(3, "telemetry_period_ticks", 5))
    rig.tick()
    assert rig.response(name="PARAM_RESP")["STATUS"] == Status.OK


def test_parameter_reads_and_out_of_range_writes_report_the_allowed_range():
    rig = Rig()
    rig.run(3)
    p = protocol.codec("PARAM_REQ")
    raw = lambda op, idx, val: can.Message(arbitration_id=p.frame_id, is_extended_id=False,  # noqa: E731
                                           data=p.encode({"OP": op, "ALIVE": op, "SEQ": 4, "INDEX": idx, "VALUE": val}))
    rig.send(raw(ParamOp.WRITE, 0x0200, 99.0))
    rig.tick()
    r = rig.response(name="PARAM_RESP")
    assert r["STATUS"] == Status.BAD_ARGUMENT and r["VALUE"] == 50.0
    for op, expected in ((ParamOp.READ_MIN, 1.0), (ParamOp.READ_MAX, 50.0), (ParamOp.READ, 3.0),
                         (ParamOp.READ_DEFAULT, 3.0)):
        rig.send(raw(op, 0x0200, 0.0))
        rig.tick()
        assert rig.response(name="PARAM_RESP")["VALUE"] == expected
    rig.send(raw(ParamOp.READ, 0x777, 0.0))  # an index the table lacks
    rig.tick()
    assert rig.response(name="PARAM_RESP")["STATUS"] == Status.UNKNOWN_COMMAND


def test_a_read_only_write_and_a_parameter_of_a_missing_joint_get_statuses_that_say_so():
    """A write of a read-only parameter answers READ_ONLY with the value it keeps (not NOT_ALLOWED, whose
    VALUE is a state); a parameter of joint 7 on the 1-DoF controller answers NO_SUCH_JOINT with the
    controller's joint count, for a read as for a write; the DBC names both statuses."""
    rig = Rig("sea1")
    rig.run(3)
    p = protocol.codec("PARAM_REQ")
    raw = lambda op, name, val: can.Message(arbitration_id=p.frame_id, is_extended_id=False,  # noqa: E731
                                            data=p.encode({"OP": op, "ALIVE": op, "SEQ": 5, "INDEX": P.lookup(name).index,
                                                           "VALUE": val}))
    rig.send(raw(ParamOp.WRITE, "aux_period_ticks", 5.0))
    rig.tick()
    r = rig.response(name="PARAM_RESP")
    assert (r["STATUS"], r["VALUE"]) == (Status.READ_ONLY, 10.0) and rig.fw.pv["aux_period_ticks"] == 10.0
    for op in (ParamOp.READ, ParamOp.WRITE):
        rig.send(raw(op, "collision_nominal_Nm_j7", 20.0))
        rig.tick()
        r = rig.response(name="PARAM_RESP")
        assert (r["STATUS"], r["VALUE"]) == (Status.NO_SUCH_JOINT, 1.0)
    names = protocol.choices("PARAM_RESP", "STATUS")
    assert names[Status.READ_ONLY] == "READ_ONLY" and names[Status.NO_SUCH_JOINT] == "NO_SUCH_JOINT"


def test_a_malformed_or_damaged_host_frame_is_dropped_counted_and_not_answered():
    """A request too short for its layout, one whose CRC fails and the exact repeat of the previous request
    are dropped and counted, and answered by nothing (none of their fields can be trusted); the next good
    request is served."""
    rig = Rig()
    rig.run(3)
    rig.send(can.Message(arbitration_id=0x601, data=bytes([1, 33, 0]), is_extended_id=False))
    rig.tick()
    assert Rig.decoded(rig.last_tx, "HOST_RESP") == [] and rig.fw.counters["host_malformed"] == 1
    bad = bytearray(builders.enable(34).data)
    bad[7] ^= 0x01  # the CRC byte
    rig.send(can.Message(arbitration_id=0x601, data=bytes(bad), is_extended_id=False))
    rig.tick()
    assert Rig.decoded(rig.last_tx, "HOST_RESP") == [] and rig.fw.counters["host_e2e_crc"] == 1
    rig.send(builders.get_state(35))
    rig.tick()
    assert rig.response()["SEQ"] == 35
    rig.send(builders.get_state(35))  # the same frame again: a stuck or replayed sender
    rig.tick()
    assert Rig.decoded(rig.last_tx, "HOST_RESP") == [] and rig.fw.counters["host_e2e_repeated"] == 1
    rig.send(builders.restamp(builders.get_state(35), 36 & 0x0F))  # a retry with its next ALIVE: served
    rig.tick()
    assert rig.response()["SEQ"] == 35
    assert rig.fw.state is State.DISABLED


def _host_requests(n: int) -> list[can.Message]:
    """One of every host request kind, as a host sends them."""
    return [builders.enable(1), builders.disable(2), builders.stop(3), builders.ack(4), builders.reset_fault(5),
            builders.heartbeat(6), builders.get_state(7), builders.set_target(8, min(3, n), 0.25),
            builders.move(9, 1.5), builders.set_strategy(10, Strategy.NONE), builders.command(0x0E, 11),
            builders.param_read(12, "collision_nominal_Nm_j1"), builders.param_write(13, "telemetry_period_ticks", 10),
            builders.param_read(14, "collision_nominal_Nm_j1", ParamOp.READ_DEFAULT)]


def test_every_single_bit_flip_of_every_host_request_is_rejected_and_changes_nothing():
    """GIVEN an OPERATIONAL core WHEN any one of the 64 payload bits of any host request kind (every command,
    parameter reads and writes) is flipped THEN the frame is dropped and counted as an E2E CRC error,
    nothing answers it, and the core's state, strategy, targets and parameters are as before; the unflipped
    frames of the same kinds are answered."""
    rig = _operational_rig()
    before = (rig.fw.state, rig.fw.strategy, dict(rig.fw.pv), rig.fw.q_ref.copy())
    crc0, flips = rig.fw.counters["host_e2e_crc"], 0
    for msg in _host_requests(rig.n):
        for bit in range(8 * len(msg.data)):
            data = bytearray(msg.data)
            data[bit // 8] ^= 1 << (bit % 8)
            rig.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(data)))
            flips += 1
            rig.tick()
            assert not Rig.decoded(rig.last_tx, "HOST_RESP") and not Rig.decoded(rig.last_tx, "PARAM_RESP"), \
                (msg, bit)
    assert rig.fw.counters["host_e2e_crc"] - crc0 == flips == 14 * 64
    after = (rig.fw.state, rig.fw.strategy, dict(rig.fw.pv), rig.fw.q_ref.copy())
    assert before[:3] == after[:3] and np.array_equal(before[3], after[3])
    answered = 0
    for msg in _host_requests(rig.n)[6:8]:  # GET_STATE and a SET_TARGET, intact: served
        rig.send(msg)
        rig.tick()
        answered += len(Rig.decoded(rig.last_tx, "HOST_RESP"))
    assert answered == 2


def test_move_runs_a_synchronised_trajectory_and_refuses_an_infeasible_duration():
    rig = _operational_rig()
    target = READY_Q + np.deg2rad([20, 10, 0, 0, 0, 0, 0])
    for j, q in enumerate(target):
        rig.send(builders.set_target(j, j + 1, q))
    rig.send(builders.move(8, 0.05))
    rig.tick()
    (r,) = [v for v in Rig.decoded(rig.last_tx, "HOST_RESP") if v["SEQ"] == 8]
    assert r["STATUS"] == Status.BAD_ARGUMENT and r["VALUE"] > 0.05  # the minimum feasible duration
    for j, q in enumerate(target):  # the refused MOVE took its targets with it: set them again
        rig.send(builders.set_target(20 + j, j + 1, q))
    rig.send(builders.move(9, 0.0))
    rig.tick()
    (r,) = [v for v in Rig.decoded(rig.last_tx, "HOST_RESP") if v["SEQ"] == 9]
    T = r["VALUE"]
    assert r["STATUS"] == Status.OK and T > 0
    # peak velocity within the limit: joint 1 moves 20 deg, v_max 1.0875 rad/s, a_max 4 rad/s^2
    vmax = 0.0
    for _ in range(int(T / 0.001) + 5):
        rig.tick()
        vmax = max(vmax, abs(rig.fw.dq_ref[0]))
    assert vmax <= 1.0875 + 1e-9
    np.testing.assert_allclose(rig.fw.q_ref, target, atol=1e-12)


# ---- reaction laws

def _collide(strategy: Strategy, params: dict | None = None) -> Rig:
    rig = Rig(params=dict(params or {}, reflex_strategy=int(strategy)))
    rig.to_operational()
    rig.run(150)
    ext = np.array([0, 0, 0, 15.0, 0, 0, 0])  # above joint 4's collision threshold (9 Nm at constant velocity)
    rig.set_pose(READY_Q, tau_ext=ext)
    for _ in range(100):
        rig.tick()
        if rig.fw.state is State.REACTION:
            break
    return rig


def test_reflex_torque_is_gravity_plus_K_R_r():
    rig = _collide(Strategy.REFLEX)
    assert rig.fw.state is State.REACTION and rig.fw.collision_joint == 4
    rig.tick()
    tau, en, br = rig.commands()
    expected = rig.gravity(rig.fw.q) + rig.fw.pv["k_reflex"] * rig.fw.r
    np.testing.assert_allclose(tau, expected, atol=0.006)  # 0.01 Nm command resolution
    assert br == [0] * 7


def test_zero_g_commands_gravity_compensation_only():
    rig = _collide(Strategy.ZERO_G)
    rig.tick()
    tau, _, _ = rig.commands()
    np.testing.assert_allclose(tau, rig.gravity(rig.fw.q), atol=0.006)


def test_stop_holds_position_then_brakes_and_waits_for_acknowledge():
    rig = _collide(Strategy.STOP)
    q_hold = rig.fw.q_ref.copy()
    rig.tick()
    np.testing.assert_allclose(rig.fw.q_ref, q_hold)
    rig.run(int(rig.fw.pv["reaction_time_s"] / 0.001) + 2)
    assert rig.fw.state is State.HOLD
    _, en, br = rig.commands()
    assert br == [1] * 7  # braked
    rig.send(builders.ack(3))
    rig.tick()
    assert rig.fw.state is State.OPERATIONAL


def test_admittance_moves_the_reference_along_the_residual():
    rig = _collide(Strategy.ADMITTANCE)
    before = rig.fw.q_ref.copy()
    rig.tick()
    step = rig.fw.q_ref - before
    np.testing.assert_allclose(step, rig.fw.pv["k_admittance_rad_Nms"] * rig.fw.r * 0.001, atol=1e-12)
    assert step[3] > 0  # joint 4 yields in the direction of the external torque


def test_strategy_none_reports_the_collision_but_keeps_going():
    rig = _collide(Strategy.NONE)
    assert rig.fw.state in (State.OPERATIONAL, State.CONTACT)
    assert rig.fw.collision_latched_mask & (1 << 3)


def test_ack_during_the_reaction_is_busy_and_auto_recovery_clears_a_latched_collision():
    rig = _collide(Strategy.REFLEX)
    rig.send(builders.ack(4))
    rig.tick()
    assert rig.response()["STATUS"] == Status.BUSY
    rig = _collide(Strategy.STOP, {"auto_recovery": 1, "auto_recovery_delay_s": 0.2})
    rig.set_pose(READY_Q)  # the obstacle is gone
    rig.run(int(0.3 / 0.001) + 5)
    assert rig.fw.state is State.HOLD
    rig.run(int(0.25 / 0.001) + 40)
    assert rig.fw.state is State.OPERATIONAL


def test_telemetry_comes_at_the_rate_the_parameter_sets():
    rig = Rig(params={"telemetry_period_ticks": 4})
    counts = 0
    for _ in range(40):
        rig.tick()
        states = Rig.decoded(rig.last_tx, "TELEM_STATE")
        joints = sorted(m.arbitration_id for m in rig.last_tx if 0x311 <= m.arbitration_id <= 0x317)
        if rig.fw.tick % 4 == 0:  # a telemetry tick: the state and one TELEM_JOINT_j per joint, once each
            assert len(states) == 1 and joints == list(range(0x311, 0x318))
        else:  # no telemetry at all in between
            assert not states and not joints
        counts += len(states)
    assert counts == 10


def test_a_late_sensor_frame_keeps_the_alive_counter_in_step_but_its_data_is_not_used():
    rig = Rig()
    rig.run(20)
    q3 = rig.fw.q[2]
    sid = protocol.joint_frame("JOINT_SENSORS", 3).frame_id
    rig.set_pose(rig.q + np.array([0, 0, 0.01, 0, 0, 0, 0]))  # joint 3 moved 10 mrad ...
    frames = rig.sensor_frames()
    on_time = [m for m in frames if m.arbitration_id != sid]
    late = [m for m in frames if m.arbitration_id == sid]  # ... but its frame missed the deadline
    rig.fw.step(on_time, rig.k, late)
    rig.k += 1
    assert rig.fw.missing[2] == 1 and rig.fw.counters["frames_late"] == 1
    assert abs(rig.fw.q[2] - q3) < 1e-4  # held (predicted at rest), not the late reading
    rig.tick()  # the next frame, on time, carries the next counter: no E2E error
    mon = rig.fw.sens_mon[2]
    assert mon.counts[E2eResult.COUNTER_SKIPPED] == 0 and mon.consecutive_bad == 0
    assert rig.fw.missing[2] == 0 and rig.fw.q[2] - q3 > 0.005  # now the new reading counts (filtered)
    assert rig.fw.state is not State.FAULT


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans()), max_size=12))
def test_no_frame_ever_crashes_the_firmware(frames):
    rig = _FUZZ_RIG
    msgs = [can.Message(arbitration_id=i, data=d, is_extended_id=False, is_remote_frame=rtr) for i, d, rtr in frames]
    rx = rig.sensor_frames() + msgs
    before = rig.fw.counters["frames_rx"]
    rig.tick(frames=rx)  # must not raise, whatever arrives
    assert rig.fw.counters["frames_rx"] - before == len(rx)  # and every frame is accounted for


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0x110, 0x12F), st.binary(max_size=8)), max_size=12))
def test_no_late_frame_ever_crashes_the_firmware_either(frames):
    rig = _FUZZ_RIG
    late = [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]
    before = rig.fw.counters["frames_late"]
    rig.fw.step(rig.sensor_frames(), rig.k, late)  # the receive window's rejects: E2E-checked only
    rig.k += 1
    assert rig.fw.counters["frames_late"] - before == len(late)


_FUZZ_RIG = Rig()

_TAKEN_IDS = {protocol.joint_frame(f, j).frame_id for f in ("JOINT_SENSORS", "JOINT_AUX") for j in range(1, 8)}
_HOST_IDS = {protocol.codec("HOST_REQ").frame_id, protocol.codec("PARAM_REQ").frame_id}
_INPUT_FAULTS = {FaultCode.E2E_CRC, FaultCode.E2E_COUNTER, FaultCode.E2E_LENGTH, FaultCode.SENSOR_TIMEOUT,
                 FaultCode.ENCODER_JUMP, FaultCode.ENCODER_ERROR, FaultCode.DEFLECTION_LIMIT,
                 FaultCode.TORQUE_PLAUSIBILITY, FaultCode.AUX_TIMEOUT}  # a bad frame on a joint's stream
_fuzz_op: list[Rig] = []


def _fuzz_frame():
    # half of them on the joints' own stream IDs: bad CRCs, counters and lengths reach the E2E checks
    ids = st.one_of(st.sampled_from(sorted(_TAKEN_IDS)), st.integers(0, 0x7FF).filter(lambda i: i not in _HOST_IDS))
    std = st.tuples(st.just(False), ids)
    ext = st.tuples(st.just(True), st.integers(0, 0x1FFFFFFF))
    return st.tuples(st.one_of(std, ext), st.binary(max_size=64), st.booleans(), st.booleans())


@settings(max_examples=150, deadline=None)
@given(st.lists(_fuzz_frame(), max_size=10))
def test_an_operational_core_accounts_for_every_bad_or_foreign_frame_and_never_commands_unsafely(frames):
    """GIVEN an enabled arm holding its pose WHEN any frames (classic and FD lengths, standard and extended IDs,
    remote) arrive beside its sensor frames THEN every frame is counted, those the core does not take as
    foreign, no command is acted on (it never leaves the enabled states but for an input fault), the torque
    sent is finite and within its limit, and a fault means every joint disabled and braked."""
    if not _fuzz_op or _fuzz_op[0].fw.state is not State.OPERATIONAL:
        _fuzz_op[:] = [_operational_rig()]
    rig = _fuzz_op[0]
    msgs = []
    for (extended, fid), data, remote, fd in frames:
        fd = fd and not remote
        data = b"" if remote else (data if fd else data[:8])
        msgs.append(can.Message(arbitration_id=fid, is_extended_id=extended, is_remote_frame=remote, is_fd=fd,
                                bitrate_switch=fd, data=data, dlc=len(data) if not remote else 0, check=False))
    c0 = dict(rig.fw.counters)
    own = rig.sensor_frames()  # the modules' sensor (and on some ticks aux) frames of this cycle
    rig.tick(frames=own + msgs)
    c1 = rig.fw.counters
    assert c1["frames_rx"] - c0["frames_rx"] == len(own) + len(msgs)
    foreign = sum(1 for m in msgs if m.is_extended_id or m.arbitration_id not in _TAKEN_IDS)
    assert c1["frames_foreign"] - c0["frames_foreign"] >= foreign  # (a frame on a stream's ID may be foreign too)
    assert c1["host_requests"] == c0["host_requests"]  # nothing of this reached the host service
    tau, en, br = rig.commands()
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= rig.fw._pj("tau_max_Nm") + 1e-3)
    st_ = rig.fw.state
    assert st_ in (State.OPERATIONAL, State.CONTACT, State.REACTION, State.HOLD, State.FAULT), st_
    if st_ is State.FAULT:
        assert rig.fw.fault_code in _INPUT_FAULTS, rig.fw.fault_code
        assert en == [0] * rig.n and br == [1] * rig.n and np.all(tau == 0)


def test_torque_commands_respect_the_rate_limit_outside_a_reaction():
    # thresholds out of the way: the pose step below must not turn into a collision (a reaction bypasses
    # the rate limit on purpose, see test_reflex_torque_is_gravity_plus_K_R_r)
    high = {f"{k}_Nm_j{j}": 300.0 for k in ("contact_accel", "contact_nominal", "collision_accel",
                                            "collision_nominal") for j in range(1, 8)}
    rig = _operational_rig(params=high)
    step = rig.fw.pv["dtau_max_Nm_s_j1"] * 0.001
    rig.set_pose(READY_Q + np.eye(7)[0] * 0.01)  # a 10 mrad error on joint 1: the PD asks 6 Nm at once
    prev, _, _ = rig.commands()
    deltas = []
    for _ in range(20):
        rig.tick()
        tau, _, _ = rig.commands()
        deltas.append(np.abs(tau - prev))
        prev = tau
    deltas = np.array(deltas)
    assert np.all(deltas <= step + 0.011)  # + the 0.01 Nm command resolution
    assert np.sum(deltas[:, 0] >= step - 0.011) >= 3  # the limit was binding for several ticks on joint 1
    assert rig.fw.state is State.OPERATIONAL


def test_the_contact_force_estimate_recovers_a_force_from_its_joint_torques():
    import pinocchio as pin
    from joint_firmware.detection import contact_force_estimate
    rig = Rig()
    model, data = rig.model, rig.model.createData()
    q = READY_Q
    F = np.array([12.0, -30.0, 7.0])
    offset = np.array([0.0, 0.05, 0.02])
    for link in (4, 6, 7):  # links with at least three joints before them: J_p^T has full column rank
        frame = model.addFrame(pin.Frame(f"p{link}", link, 0, pin.SE3(np.eye(3), offset), pin.FrameType.OP_FRAME))
        J = pin.computeFrameJacobian(model, model.createData(), q, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        r = J.T @ F
        np.testing.assert_allclose(contact_force_estimate(model, data, q, r, link, offset), F, atol=1e-9)


def test_the_state_telemetry_is_the_dbc_s_encoding_of_the_core_s_state_and_a_value_out_of_range_is_clipped():
    """GIVEN a core with a collision latched on joint 3, contacts on joints 2 and 3, isolation to link 3 WHEN
    it sends TELEM_STATE (packed by the compiled wire.pack) THEN its bytes are cantools' encoding of those
    fields; a fault joint outside the signal's 4 bits (9) goes at its bound 7 and is counted, never raised."""
    import cantools
    from joint_firmware.detection import Detection
    db = cantools.database.load_file(str(protocol.DBC_PATH))
    rig = Rig()
    rig.to_operational()
    fw = rig.fw
    fw.collision_joint, fw.collision_latched_mask, fw.isolated_link = 3, 0b100, 3
    fw.det = Detection(0b110, 0b100, 3, 3)
    fw.tick = 70_000  # TICK is 16 bits: 70000 & 0xFFFF = 4464
    fw.fault_joint = 9
    saturated = fw.counters["values_saturated"]
    fw.tx_count = 0
    fw._telemetry()
    rows = {int(fw.tx_ids[i]): bytes(fw.tx_data[i, :fw.tx_len[i]]) for i in range(fw.tx_count)}
    want = db.encode_message("TELEM_STATE", {
        "STATE": int(fw.sm.state), "FAULT_CODE": int(fw.fault_code), "FAULT_JOINT": 7, "COLLISION_JOINT": 3,
        "CONTACT_MASK": 0b110, "PHASE_ACCEL": int(fw.accelerating), "COLLISION_MASK": 0b100,
        "STRATEGY": int(fw.strategy), "ISOLATED_LINK": 3, "TICK": 70_000 & 0xFFFF})
    assert rows[0x300] == want
    assert fw.counters["values_saturated"] == saturated + 1
