"""The fault table walked code by code, and the firmware review's regressions (each fails on the old core)."""
from __future__ import annotations

import math

import can
import numpy as np
import pytest

from host_tools import builders
from joint_firmware import faults, protocol
from joint_firmware.protocol import Command, FaultCode, State, Status, Strategy
from joint_firmware.trajectory import PointToPoint
from rig import READY_Q, Rig


def _operational(**kw) -> Rig:
    rig = Rig(**kw)
    rig.to_operational()
    rig.run(150)  # brake released, holding
    return rig


def _answer(rig: Rig, seq: int, ticks: int = 30, frames=None) -> dict:
    for _ in range(ticks):
        rig.tick(frames=None if frames is None else frames(rig))
        for v in Rig.decoded(rig.last_tx, "HOST_RESP"):
            if v["SEQ"] == seq:
                return v
    raise AssertionError(f"no answer to request {seq} in {ticks} ticks")


def _sensor_id(j: int) -> int:
    return protocol.joint_frame("JOINT_SENSORS", j).frame_id


def _aux_id(j: int) -> int:
    return protocol.joint_frame("JOINT_AUX", j).frame_id


def _mutating(joint_id: int, fn):
    """A frame source for Rig.tick: the module's frames with one ID changed (None: dropped)."""
    def frames(rig: Rig):
        out = []
        for m in rig.sensor_frames():
            if m.arbitration_id == joint_id:
                data = fn(bytearray(m.data))
                if data is None:
                    continue
                m = can.Message(arbitration_id=m.arbitration_id, data=bytes(data), is_extended_id=False)
            out.append(m)
        return out
    return frames


class _Injection:
    """One fault cause that a test switches on and off; `frames` is the rig's frame source meanwhile."""

    def __init__(self, params=None):
        self.params = params or {}
        self.frames = None

    def on(self, rig):
        pass

    def off(self, rig):
        self.frames = None


class _Frames(_Injection):
    def __init__(self, joint_id, fn, params=None):
        super().__init__(params)
        self.joint_id, self.fn = joint_id, fn

    def on(self, rig):
        self.frames = _mutating(self.joint_id, self.fn)


class _RepeatCounter(_Injection):
    """Joint 5's module sends the same frame (same alive counter) again and again."""

    def on(self, rig):
        stale = {}

        def frames(r):
            out = []
            for m in r.sensor_frames():
                if m.arbitration_id == _sensor_id(5):
                    m = stale.setdefault("m", m)
                out.append(m)
            return out
        self.frames = frames


class _Jitter(_Injection):
    """Joint 4's two encoders jump together by +-50 mrad each tick (a loose encoder disk: no deflection)."""

    def on(self, rig):
        sign = [1.0]
        base_q, base_th = rig.q.copy(), rig.theta.copy()

        def frames(r):
            sign[0] = -sign[0]
            d = np.eye(r.n)[3] * 0.05 * (sign[0] > 0)
            r.q, r.theta = base_q + d, base_th + d
            return r.sensor_frames()
        self.base = (base_q, base_th)
        self.frames = frames

    def off(self, rig):
        rig.q, rig.theta = self.base
        self.frames = None


class _Deflection(_Injection):
    def __init__(self):
        super().__init__({"strain_gauge_check": 0})

    def on(self, rig):
        self.theta0 = rig.theta.copy()
        for _ in range(40):  # slowly (no jump) beyond the 20 mrad deflection limit
            rig.theta = rig.theta + np.eye(rig.n)[1] * 0.0015
            rig.tick()

    def off(self, rig):
        for _ in range(40):
            rig.theta = rig.theta - np.eye(rig.n)[1] * 0.0015
            rig.tick()
        self.frames = None


class _ModuleFault(_Injection):
    def __init__(self, attr, joint):
        super().__init__()
        self.attr, self.joint = attr, joint

    def on(self, rig):
        setattr(rig.elec.mods[self.joint - 1].faults, self.attr, True)

    def off(self, rig):
        setattr(rig.elec.mods[self.joint - 1].faults, self.attr, False)
        self.frames = None


INJECTIONS = {
    FaultCode.SENSOR_TIMEOUT: (lambda: _Frames(_sensor_id(3), lambda d: None), 3),
    FaultCode.E2E_CRC: (lambda: _Frames(_sensor_id(2), lambda d: d[:7] + bytes([d[7] ^ 0x5A])), 2),
    FaultCode.E2E_COUNTER: (lambda: _RepeatCounter(), 5),
    FaultCode.E2E_LENGTH: (lambda: _Frames(_sensor_id(7), lambda d: d[:6]), 7),
    FaultCode.ENCODER_JUMP: (lambda: _Jitter(), 4),
    FaultCode.DEFLECTION_LIMIT: (lambda: _Deflection(), 2),
    FaultCode.TORQUE_PLAUSIBILITY: (lambda: _ModuleFault("strain_gauge_wire_break", 6), 6),
    FaultCode.DRIVER_FAULT: (lambda: _ModuleFault("driver_fault", 1), 1),
    FaultCode.ENCODER_ERROR: (lambda: _ModuleFault("link_encoder_wire_break", 7), 7),
    FaultCode.AUX_TIMEOUT: (lambda: _Frames(_aux_id(2), lambda d: None), 2),
}


def test_every_fault_code_has_a_row_and_an_injection_here():
    assert set(faults.BY_CODE) == set(FaultCode) - {FaultCode.NONE}
    assert set(INJECTIONS) | {FaultCode.HEARTBEAT_TIMEOUT} == set(faults.BY_CODE)


@pytest.mark.parametrize("code", list(INJECTIONS), ids=lambda c: c.name)
def test_each_fault_raises_refuses_reset_while_its_cause_lasts_and_resets_once_it_is_gone(code):
    make, joint = INJECTIONS[code]
    inj = make()
    rig = _operational(params=inj.params)
    # GIVEN the cause WHEN it lasts THEN FAULT with its code and joint, every drive off and braked
    inj.on(rig)
    for _ in range(40):
        rig.tick(frames=None if inj.frames is None else inj.frames(rig))
        if rig.fw.state is State.FAULT:
            break
    assert rig.fw.state is State.FAULT and (rig.fw.fault_code, rig.fw.fault_joint) == (code, joint)
    tau, en, br = rig.commands()
    assert en == [0] * 7 and br == [1] * 7 and np.all(tau == 0)
    # WHEN the host resets while the cause is still there THEN refused, naming a cause that remains
    rig.send(builders.reset_fault(40))
    r = _answer(rig, 40, frames=inj.frames)
    assert r["STATUS"] == Status.NOT_ALLOWED and r["DETAIL"] == State.FAULT, r
    assert (FaultCode(int(r["VALUE"])), joint) in rig.fw.causes or FaultCode(int(r["VALUE"])) in {
        c for c, _ in rig.fw.causes}
    assert rig.fw.state is State.FAULT
    # WHEN the cause is gone (and the readings have settled) THEN RESET is accepted and the arm enables again
    inj.off(rig)
    rig.run(faults.ENCODER_QUIET_TICKS + 15)
    # only a module's latch may remain: it clears on the firmware's FAULT_RESET edge, which the RESET sends
    assert [c for c in rig.fw.causes if c[0] is not FaultCode.DRIVER_FAULT] == [], rig.fw.causes
    rig.send(builders.reset_fault(41))
    assert _answer(rig, 41)["STATUS"] == Status.OK
    assert rig.fw.causes == []
    rig.run(5)
    assert rig.fw.state is State.DISABLED and rig.fw.fault_code is FaultCode.NONE
    rig.send(builders.enable(42))
    rig.run(200)
    assert rig.fw.state is State.OPERATIONAL
    assert all(m.enabled for m in rig.elec.mods)


def test_a_heartbeat_timeout_resets_at_once_since_the_reset_is_the_host_talking():
    rig = Rig(params={"heartbeat_timeout_ms": 50, "heartbeat_supervision": 1})  # FROM_ENABLE
    rig.to_operational()
    rig.run(60)
    assert rig.fw.fault_code is FaultCode.HEARTBEAT_TIMEOUT
    rig.send(builders.reset_fault(7))
    assert _answer(rig, 7)["STATUS"] == Status.OK


def test_an_e2e_fault_clears_after_good_frames_although_the_monitor_latched():
    # the review's case: 3 bad CRCs on joint 2, then good frames: every RESET was NOT_ALLOWED before
    rig = _operational()
    bad = _mutating(_sensor_id(2), lambda d: d[:7] + bytes([d[7] ^ 0x5A]))
    for _ in range(3):
        rig.tick(frames=bad(rig))
    assert rig.fw.fault_code is FaultCode.E2E_CRC and rig.fw.sens_mon[1].tripped
    rig.run(100)
    rig.send(builders.reset_fault(1))
    assert _answer(rig, 1)["STATUS"] == Status.OK


# ---- 1. the reflex re-arms

def _push(rig: Rig, joint: int, torque_Nm: float, ticks: int = 200) -> list:
    ext = np.zeros(rig.n)
    ext[joint - 1] = torque_Nm
    rig.set_pose(READY_Q, tau_ext=ext)
    events = []
    for _ in range(ticks):
        rig.tick()
        events += Rig.decoded(rig.last_tx, "TELEM_EVENT")
    return events


def test_a_collision_after_reaction_hold_disable_and_enable_reacts_again():
    rig = _operational()
    _push(rig, 2, 25.0, 50)
    assert rig.fw.state is State.REACTION
    rig.set_pose(READY_Q)
    rig.run(400)
    assert rig.fw.state is State.HOLD
    rig.send(builders.disable(1))
    rig.run(3)
    rig.send(builders.enable(2))
    rig.run(150)
    assert rig.fw.state is State.OPERATIONAL and rig.fw.collision_latched_mask == 0
    events = _push(rig, 2, 25.0, 200)
    assert any(e["EVENT"] == 3 for e in events)  # COLLISION
    assert State.REACTION in [s for _, s in rig.fw.sm.history[-4:]]


def test_under_strategy_none_every_collision_episode_is_reported_and_the_telemetry_clears_between():
    rig = _operational(params={"reflex_strategy": int(Strategy.NONE)})
    first = _push(rig, 2, 25.0)
    assert rig.fw.collision_joint == 2
    rig.set_pose(READY_Q)
    telem = []
    for _ in range(300):
        telem += Rig.decoded(rig.tick(), "TELEM_STATE")
    st = telem[-1]
    assert st["COLLISION_MASK"] == 0 and st["COLLISION_JOINT"] == 0 and st["ISOLATED_LINK"] == 0
    second = _push(rig, 2, 25.0)
    assert [e["EVENT"] for e in first].count(3) == 1 and [e["EVENT"] for e in second].count(3) == 1
    assert rig.fw.state in (State.OPERATIONAL, State.CONTACT)


def test_a_strategy_chosen_while_a_collision_lasts_reacts():
    rig = _operational(params={"reflex_strategy": int(Strategy.NONE)})
    _push(rig, 2, 25.0, 60)
    assert rig.fw.collision_latched_mask and rig.fw.state is not State.REACTION
    rig.send(builders.set_strategy(3, int(Strategy.REFLEX)))
    rig.run(3)
    assert rig.fw.state is State.REACTION


# ---- 3. a lost frame costs one frame

def test_one_lost_sensor_frame_costs_one_sample_and_two_cost_no_fault():
    rig = _operational()
    drop = _mutating(_sensor_id(3), lambda d: None)
    rig.tick(frames=drop(rig))
    rig.tick()  # the next frame's counter jumped by 2: accepted, its data used
    assert rig.fw.fresh[2] and rig.fw.missing[2] == 0 and rig.fw.sens_mon[2].consecutive_bad == 0
    for _ in range(2):
        rig.tick(frames=drop(rig))
    rig.run(5)
    assert rig.fw.state is State.OPERATIONAL
    assert rig.fw.sens_mon[2].lost == 3 and rig.fw.frames_lost == 3
    for _ in range(3):
        rig.tick(frames=drop(rig))
    assert rig.fw.fault_code is FaultCode.SENSOR_TIMEOUT  # sensor_timeout_cycles = 3


def test_two_lost_command_frames_do_not_latch_the_modules_command_timeout():
    rig = _operational()
    cmd6 = protocol.joint_frame("JOINT_CMD", 6).frame_id
    for _ in range(2):
        tx = rig.fw.step(rig.sensor_frames(), rig.k)
        for m in tx:
            if m.arbitration_id != cmd6:  # lost on the way to module 6
                rig.elec.on_frame(m)
        rig.elec.end_cycle(rig.cfg.dt_s)
        rig.k += 1
    rig.run(50)
    assert not rig.elec.mods[5].latched_fault and rig.elec.mods[5].enabled
    assert rig.fw.state is State.OPERATIONAL


# ---- 4. valid requests never crash the core

def test_a_tiny_move_over_a_long_time_has_a_nonzero_accelerating_phase():
    p = PointToPoint(1)
    T = p.start([0.0], [1e-12], np.array([1.0]), np.array([4.0]), 600.0)
    assert T == 600.0 and p.ta > 0 and math.isclose(p.ta * (T - p.ta), 1e-12 / 4.0, rel_tol=1e-12)
    for _ in range(5):
        q, dq, ddq, _ = p.sample(0.001)
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq)) and np.all(np.isfinite(ddq))


def test_set_target_1e_minus_12_then_move_600_is_answered_ok():
    rig = _operational()
    assert rig.fw.q_ref[0] == 0.0
    rig.send(builders.set_target(1, 1, 1e-12), builders.move(2, 600.0))
    rig.run(3)
    assert rig.fw.traj.active and rig.fw.state is State.OPERATIONAL


# ---- 6. a silent joint is held, not extrapolated

def test_a_joint_that_stays_silent_is_held_at_its_last_reading_and_flagged_stale():
    rig = _operational(params={"sensor_timeout_cycles": 50})
    q3 = rig.fw.q[2]
    drop = _mutating(_sensor_id(3), lambda d: None)
    telem = []
    for _ in range(40):
        rig.tick(frames=drop(rig))
        telem += Rig.decoded(rig.last_tx, "TELEM_JOINT_3")
    assert abs(rig.fw.q[2] - q3) < 1e-6 and rig.fw.dq[2] == 0.0
    assert telem and all(v["STALE"] == 1 for v in telem)
    telem = []
    for _ in range(20):
        telem += Rig.decoded(rig.tick(), "TELEM_JOINT_3")
    assert telem and telem[-1]["STALE"] == 0


# ---- 7. the receive window's deadline against the cycle

def test_a_deadline_write_beyond_the_cycle_is_refused_with_the_bound():
    rig = Rig()
    rig.run(3)
    rig.send(builders.param_write(1, "sensor_deadline_us", 5000))
    rig.tick()
    r = rig.response(name="PARAM_RESP")
    assert r["STATUS"] == Status.BAD_ARGUMENT and r["VALUE"] == 900.0
    rig.send(builders.param_write(2, "sensor_deadline_us", 800))
    rig.tick()
    assert rig.response(name="PARAM_RESP")["STATUS"] == Status.OK and rig.fw.pv["sensor_deadline_us"] == 800


# ---- 8. targets belong to one MOVE

def test_a_refused_move_leaves_no_target_for_a_later_one():
    rig = _operational()
    rig.send(builders.set_target(1, 1, 0.8), builders.move(2, 0.01))  # infeasible duration: refused
    rig.tick()
    assert [v["STATUS"] for v in Rig.decoded(rig.last_tx, "HOST_RESP")] == [Status.OK, Status.BAD_ARGUMENT]
    rig.run(1000)
    q1 = rig.fw.q_ref[0]
    rig.send(builders.set_target(3, 2, -0.6), builders.move(4, 0.0))
    rig.tick()
    assert rig.fw.traj.active and rig.fw.traj.q1[0] == q1 and rig.fw.traj.q1[1] == pytest.approx(-0.6)


def test_set_target_while_disabled_is_not_allowed():
    rig = Rig()
    rig.run(3)
    rig.send(builders.set_target(1, 1, 0.5))
    rig.tick()
    assert (rig.response()["STATUS"], rig.response()["DETAIL"]) == (Status.NOT_ALLOWED, State.DISABLED)


# ---- 9. wire ranges cover what the system produces

@pytest.mark.parametrize("name", ["lwr7", "sea1"])
def test_telemetry_and_aux_ranges_cover_every_robot_and_the_modules(name):
    from arm_description import load_builtin
    from hil_sim.electronics import SensorSettings
    from joint_firmware import params
    robot = load_builtin(name)
    q_lo, q_hi = protocol.signal_range("TELEM_JOINT_1", "Q")
    assert q_lo <= min(robot.array("q_min_rad")) and max(robot.array("q_max_rad")) <= q_hi
    dq_lo, dq_hi = protocol.signal_range("TELEM_JOINT_1", "DQ")
    v_max = params.BY_NAME["v_max_rad_s_j1"].maximum
    assert dq_hi >= 5 * v_max and dq_lo <= -5 * v_max  # room for the estimate's overshoot in an impact
    t_lo, t_hi = protocol.signal_range("JOINT_CMD_1", "TAU_CMD")
    assert t_hi >= params.BY_NAME["tau_max_Nm_j1"].maximum and max(robot.array("tau_max_Nm")) <= t_hi
    assert protocol.signal_range("JOINT_AUX_1", "TEMPERATURE")[1] >= SensorSettings().overtemp_C + 20
    assert protocol.signal_range("JOINT_AUX_1", "MOTOR_CURRENT")[1] >= max(robot.array("current_max_A"))


def test_a_value_the_wire_cannot_carry_is_saturated_and_counted_never_raised():
    rig = _operational()
    rig.fw.observer.k = np.full(rig.n, np.nan)  # a residual that is not a number
    period = int(rig.fw.pv["telemetry_period_ticks"])
    out = []
    for _ in range(period):
        out += Rig.decoded(rig.tick(), "TELEM_JOINT_1")
    assert out and out[-1]["RESIDUAL"] == 0.0 and rig.fw.counters["values_saturated"] > 0


# ---- 13. one definition of the counter width; torque against an engaged brake; the current loop's lag

def test_the_rotor_counter_width_comes_from_the_dbc():
    from hil_sim import electronics
    from joint_firmware import kernels
    width = protocol.codec("JOINT_SENSORS_1").signal("MOTOR_COUNTS").length
    assert electronics.MOTOR_COUNTS_MODULO == kernels.MOTOR_MOD == 1 << width


def test_an_enabled_driver_builds_torque_against_an_engaged_brake():
    rig = Rig()
    m = rig.elec.mods[1]
    c = protocol.joint_frame("JOINT_CMD", 2)
    for k in range(5):
        rig.elec.on_frame(can.Message(arbitration_id=c.frame_id, is_extended_id=False, data=c.encode(
            {"TAU_CMD": 20.0, "ENABLE": 1, "BRAKE": 1, "FAULT_RESET": 0, "ALIVE": k})))
        tau, brake = rig.elec.end_cycle(0.001)
    assert m.enabled and brake[1] == 1.0 and tau[1] == pytest.approx(20.0, rel=1e-3)


def test_the_current_loop_lag_starts_when_the_command_acts():
    rig = Rig()
    lag = rig.sensors.current_lag_s
    c = protocol.joint_frame("JOINT_CMD", 1)
    rig.elec.on_frame(can.Message(arbitration_id=c.frame_id, is_extended_id=False, data=c.encode(
        {"TAU_CMD": 10.0, "ENABLE": 1, "BRAKE": 0, "FAULT_RESET": 0, "ALIVE": 0})))
    act, dt = 0.0005, 0.001
    tau, _ = rig.elec.end_cycle(dt, act)
    span = dt - act
    reached = 1.0 - math.exp(-span / lag)
    assert tau[0] == pytest.approx(10.0 * (1.0 - lag / span * reached), rel=1e-9)  # the mean over [act, dt]
    kt = rig.robot.array("motor_kt_Nm_A")[0] * rig.robot.array("gear_ratio")[0]
    assert rig.elec.mods[0].current_A * kt == pytest.approx(10.0 * reached, rel=1e-9)


def test_a_reset_is_busy_while_one_waits_for_the_modules():
    rig = _operational()
    rig.elec.mods[0].faults.driver_fault = True
    rig.run(3)
    rig.elec.mods[0].faults.driver_fault = False
    rig.send(builders.reset_fault(1), builders.reset_fault(2))
    rig.tick()
    (r,) = Rig.decoded(rig.last_tx, "HOST_RESP")  # the first is answered when the modules have
    assert (r["SEQ"], r["CMD_ID"], r["STATUS"]) == (2, Command.RESET_FAULT, Status.BUSY)
    cmd = Rig.decoded(rig.last_tx, "JOINT_CMD_1")[0]
    assert cmd["FAULT_RESET"] == 1 and cmd["ENABLE"] == 0 and cmd["BRAKE"] == 1
    assert _answer(rig, 1)["STATUS"] == Status.OK


def test_generated_fault_doc_is_in_step_with_the_table():
    from pathlib import Path
    doc = Path(__file__).resolve().parents[1] / "docs" / "FAULTS.md"
    assert doc.read_text() == faults.markdown(), "regenerate: make docs"
