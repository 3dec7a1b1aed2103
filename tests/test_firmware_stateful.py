"""A stateful property test of the firmware: host requests, frame loss and corruption, module faults and
external torques in any order, with the safety invariants checked after every step.

`make test` runs a bounded number of examples; `make soak` many more (JCS_SOAK_EXAMPLES). Hypothesis keeps
its example database in .hypothesis/ (ignored by git).
"""
from __future__ import annotations

import math
import os

import can
import numpy as np
from hypothesis import settings, strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from host_tools import builders
from joint_firmware import faults, protocol
from joint_firmware.protocol import State, Status, Strategy
from rig import READY_Q, Rig

EXAMPLES = int(os.environ.get("JCS_SOAK_EXAMPLES", "12"))
SAFE_STATES = (State.INIT, State.DISABLED, State.FAULT)


class FirmwareMachine(RuleBasedStateMachine):
    @initialize()
    def start(self):
        self.rig = Rig()
        self.rig.run(3)
        self.seq = 0
        self.driver_fault_joint = None  # a module fault this test keeps on
        self.k_obs = self.rig.fw.pv["k_obs_1_s_j1"]

    # ---- helpers
    def _seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def _tick(self, frames=None):
        tx = self.rig.tick(frames=frames)
        self._check_safe_commands()
        return tx

    def _check_safe_commands(self):
        if self.rig.fw.state in SAFE_STATES:
            tau, en, br = self.rig.commands()
            assert en == [0] * self.rig.n and br == [1] * self.rig.n and np.all(tau == 0), self.rig.fw.state

    def _request(self, msg, ticks: int = 30) -> dict:
        self.rig.send(msg)
        seq = protocol.codec_for_id(msg.arbitration_id).decode(msg.data)["SEQ"]  # 8 bits, a parameter's 4
        answer = "PARAM_RESP" if msg.arbitration_id == protocol.codec("PARAM_REQ").frame_id else "HOST_RESP"
        for _ in range(ticks):
            for v in Rig.decoded(self._tick(), answer):
                if v["SEQ"] == seq:
                    return v
        raise AssertionError(f"no answer to {msg}")

    # ---- host requests
    @rule()
    def enable(self):
        self._request(builders.enable(self._seq()))
        for _ in range(150):  # the holding torque builds, the brakes open
            self._tick()

    @rule()
    def disable(self):
        self._request(builders.disable(self._seq()))

    @rule()
    def stop(self):
        self._request(builders.stop(self._seq()))

    @rule()
    def ack(self):
        self._request(builders.ack(self._seq()))

    @rule(strategy=st.sampled_from(list(Strategy)))
    def set_strategy(self, strategy):
        self._request(builders.set_strategy(self._seq(), int(strategy)))

    @rule(joint=st.integers(1, 2), dq=st.floats(-0.3, 0.3), duration=st.sampled_from([0.0, 0.5, 0.001]))
    def move(self, joint, dq, duration):
        q = float(self.rig.fw.q_ref[joint - 1] + dq)
        self._request(builders.set_target(self._seq(), joint, q))
        self._request(builders.move(self._seq(), duration))

    @rule(period=st.integers(1, 20), safety=st.booleans())
    def param_write(self, period, safety):
        if safety:  # a safety parameter: refused while enabled, and then unchanged
            before = self.rig.fw.pv["collision_nominal_Nm_j3"]
            r = self._request(builders.param_write(self._seq(), "collision_nominal_Nm_j3", before))
            assert (r["STATUS"] == Status.NOT_ALLOWED) == (self.rig.fw.state not in SAFE_STATES)
        else:
            r = self._request(builders.param_write(self._seq(), "telemetry_period_ticks", period))
            assert r["STATUS"] == Status.OK

    @rule()
    def reset(self):
        for _ in range(faults.ENCODER_QUIET_TICKS + 5):  # let transient causes settle
            self._tick()
        if self.rig.fw.state is not State.FAULT:
            return
        r = self._request(builders.reset_fault(self._seq()))
        # a RESET succeeds exactly when no fault cause remains: here, when no module fault is kept on
        assert (r["STATUS"] == Status.OK) == (self.driver_fault_joint is None), (r, self.rig.fw.causes)
        if r["STATUS"] == Status.OK:
            for _ in range(3):
                self._tick()
            assert self.rig.fw.state is State.DISABLED

    # ---- the bus and the modules
    @rule(joint=st.integers(1, 7), lost=st.integers(1, 2))
    def lose_sensor_frames(self, joint, lost):
        fid = protocol.joint_frame("JOINT_SENSORS", joint).frame_id
        was_fault = self.rig.fw.state is State.FAULT
        for _ in range(lost):
            self._tick(frames=[m for m in self.rig.sensor_frames() if m.arbitration_id != fid])
        self._tick()
        if not was_fault and self.driver_fault_joint is None:
            assert self.rig.fw.state is not State.FAULT, self.rig.fw.fault_code  # within the tolerated loss

    @rule(joint=st.integers(1, 7), bad=st.integers(1, 4))
    def corrupt_sensor_frames(self, joint, bad):
        fid = protocol.joint_frame("JOINT_SENSORS", joint).frame_id
        for _ in range(bad):
            frames = []
            for m in self.rig.sensor_frames():
                if m.arbitration_id == fid:
                    d = bytearray(m.data)
                    d[-1] ^= 0x5A
                    m = can.Message(arbitration_id=fid, data=bytes(d), is_extended_id=False)
                frames.append(m)
            self._tick(frames=frames)
        self._tick()
        if bad >= self.rig.fw.pv["e2e_error_limit"]:
            assert self.rig.fw.state is State.FAULT

    @rule(joint=st.integers(1, 7))
    def driver_fault_on(self, joint):
        if self.driver_fault_joint is None:
            self.driver_fault_joint = joint
            self.rig.elec.mods[joint - 1].faults.driver_fault = True
            for _ in range(3):
                self._tick()
            assert self.rig.fw.state is State.FAULT

    @rule()
    def driver_fault_off(self):
        if self.driver_fault_joint is not None:
            self.rig.elec.mods[self.driver_fault_joint - 1].faults.driver_fault = False
            self.driver_fault_joint = None

    @rule(joint=st.integers(1, 4), factor=st.floats(1.5, 2.5), sign=st.sampled_from([-1.0, 1.0]))
    def push(self, joint, factor, sign):
        fw = self.rig.fw
        thr = max(fw.pv[f"collision_accel_Nm_j{joint}"], fw.pv[f"collision_nominal_Nm_j{joint}"])
        ext = np.zeros(self.rig.n)
        ext[joint - 1] = sign * factor * thr
        armed = fw.state in (State.OPERATIONAL, State.CONTACT)
        strategy = fw.strategy
        # r = tau_ext (1 - e^(-K_O t)) crosses the threshold at -ln(1 - 1/factor) / K_O; then the debounce
        bound = int(math.ceil(-math.log(1 - 1 / factor) / self.k_obs / fw.dt)) + int(fw.pv["debounce_samples"]) + 5
        self.rig.set_pose(READY_Q, tau_ext=ext)
        reacted = collided = False
        for _ in range(bound):
            tx = self._tick()
            collided = collided or any(e["EVENT"] == 3 for e in Rig.decoded(tx, "TELEM_EVENT"))
            reacted = reacted or fw.state is State.REACTION
        if armed and fw.state is not State.FAULT:
            if strategy != Strategy.NONE:
                assert reacted, (fw.state, fw.r, bound)
            assert collided  # with NONE the collision is still reported
        self.rig.set_pose(READY_Q)
        for _ in range(200):  # the residual decays, the episode ends
            self._tick()

    @invariant()
    def brakes_in_safe_states(self):
        if hasattr(self, "rig") and getattr(self.rig, "last_tx", None) is not None:
            self._check_safe_commands()


FirmwareMachine.TestCase.settings = settings(max_examples=EXAMPLES, stateful_step_count=25, deadline=None)
test_the_firmware_keeps_its_safety_invariants_under_any_sequence = FirmwareMachine.TestCase
