"""The firmware core: `Firmware(config).step(rx_frames, tick) -> tx_frames`.

Pure and deterministic: everything it knows arrives as frames, everything it
does leaves as frames; no clock (time is tick * dt_s), no I/O, no randomness.
State is allocated at configuration. `sync(tick)` builds the SYNC frame that
opens cycle `tick` (the runtime or loop sends it at the cycle start; the joint
modules answer with their sensor frames, which then reach `step`).

One tick (DESIGN.md, "Firmware pipeline"):
 1. receive: decode and E2E-check every frame (bad ones are counted, never raised)
 2. fault checks first: timeouts, E2E, encoder jumps and errors, deflection,
    strain gauge vs double encoder, driver faults, host heartbeat
 3. host requests (commands, parameters), answered with their sequence number
 4. sensing: unwrap, angles, tau_J; Kalman velocities; momentum observer
 5. detection (contact/collision, isolation) and the state machine
 6. control for the state: trajectory + motor PD with gravity compensation,
    or the reflex strategy; torque and rate limits
 7. encode commands, responses and (at its period) telemetry
"""
from __future__ import annotations

import math

import can
import numpy as np

from arm_description import rbd
from . import kernels
from . import params as P
from . import protocol
from .config import FirmwareConfig
from .detection import Detection, Detector
from .e2e import AliveCounterTx, E2eMonitor, E2eResult
from .faults import ENCODER_QUIET_TICKS, SG_PLAUSIBILITY_SAMPLES
from .estimator import VelocityEstimator
from .observer import MomentumObserver
from .protocol import Command, FaultCode, ParamOp, State, Status, Strategy

EventKind = protocol._enum("EventKind", "TELEM_EVENT", "EVENT")
from .sensing import EncoderSensing
from .statemachine import ENABLED_STATES, Context, Event, StateMachine
from .trajectory import PointToPoint

DETAIL_BELOW_MIN, DETAIL_ABOVE_MAX, DETAIL_BAD_INDEX, DETAIL_BAD_LENGTH = 1, 2, 3, 4
MODULE_RESET_SLACK_TICKS = 3  # a module's answer to FAULT_RESET: its next sensor frame, its next aux frame
AUX_SLACK_TICKS = 2  # a JOINT_AUX frame may come this many ticks after its period before it is missing
E2E_FAULT = {E2eResult.CRC: FaultCode.E2E_CRC, E2eResult.COUNTER_REPEATED: FaultCode.E2E_COUNTER,
             E2eResult.COUNTER_SKIPPED: FaultCode.E2E_COUNTER, E2eResult.LENGTH: FaultCode.E2E_LENGTH,
             E2eResult.MISSING: FaultCode.AUX_TIMEOUT}
_FD_TAU = tuple(f"TAU_CMD_{j}" for j in range(1, 8))
_FD_ENABLE = tuple(f"ENABLE_{j}" for j in range(1, 8))
_FD_BRAKE = tuple(f"BRAKE_{j}" for j in range(1, 8))
_FD_RESET = tuple(f"FAULT_RESET_{j}" for j in range(1, 8))
# what the wire can carry, from the DBC: outgoing values are saturated to these and counted, never raised
_TAU_RANGE = protocol.signal_range("JOINT_CMD_1", "TAU_CMD")
_TELEM_RANGE = {s: protocol.signal_range("TELEM_JOINT_1", s) for s in ("RESIDUAL", "TAU_J", "Q", "DQ")}
_TELEM_DIGITS = {"RESIDUAL": 2, "TAU_J": 2, "Q": 4, "DQ": 3}  # the signals' resolutions (0.01, 0.01, 0.0002, 0.001)


class Firmware:
    def __init__(self, config: FirmwareConfig):
        self.cfg = cfg = config
        n = self.n = cfg.n
        self.dt = cfg.dt_s
        self.fd_bus = cfg.command_frames == "fd"
        self.pv = cfg.values()  # parameter values by name (the parameter table's, plus overrides)
        self._pj_cache: dict[str, np.ndarray | list[float]] = {}
        self.model = cfg.model
        self.sensing = EncoderSensing(cfg)
        lsb_link = np.array([2 * math.pi / (1 << j.link_bits) for j in cfg.joints])
        lsb_motor = 2 * math.pi / (cfg.array("gear_ratio") * cfg.array("motor_cpr"))
        self.estimator = VelocityEstimator(cfg.dt_s, np.concatenate([lsb_link, lsb_motor]),
                                           cfg.encoder_noise_counts, cfg.kalman_jerk_psd)
        self.observer = MomentumObserver(cfg.model, self._pj("k_obs_1_s"), cfg.dt_s)
        self._ctl_work = rbd.Work(n)  # the control law's scratch arrays (g of the reference)
        self._ctl_g = np.zeros(n)
        self.detector = Detector(n)
        self.traj = PointToPoint(n)
        self.sm = StateMachine()
        self.K = cfg.array("stiffness_Nm_rad")
        self._K_list = self.K.tolist()
        self.sg_gain = cfg.array("sg_gain_counts_per_Nm")
        self.sg_offset = cfg.array("sg_offset_counts")
        self.q_min, self.q_max = cfg.array("q_min_rad"), cfg.array("q_max_rad")
        # codecs, looked up once
        self.sens_codecs = [protocol.joint_frame("JOINT_SENSORS", j + 1) for j in range(n)]
        self.aux_codecs = [protocol.joint_frame("JOINT_AUX", j + 1) for j in range(n)]
        self.sens_codec = {c.frame_id: j for j, c in enumerate(self.sens_codecs)}
        self.aux_codec = {c.frame_id: j for j, c in enumerate(self.aux_codecs)}
        self.cmd_codecs = [protocol.joint_frame("JOINT_CMD", j + 1) for j in range(n)]
        self.fd_codec = protocol.codec("JOINT_CMD_FD")
        self.telem_state = protocol.codec("TELEM_STATE")
        self.telem_joint = [protocol.joint_frame("TELEM_JOINT", j + 1) for j in range(n)]
        self.sync_codec = protocol.codec("SYNC")
        self.host_req = protocol.codec("HOST_REQ")
        self.host_resp = protocol.codec("HOST_RESP")
        self.param_req = protocol.codec("PARAM_REQ")
        self.param_resp = protocol.codec("PARAM_RESP")
        # one lookup per received frame: ID -> (handler, joint); handler None queues a host request
        self._dispatch = {c.frame_id: (self._rx_sensor, j) for j, c in enumerate(self.sens_codecs)}
        self._dispatch.update({c.frame_id: (self._rx_aux, j) for j, c in enumerate(self.aux_codecs)})
        self._dispatch[self.host_req.frame_id] = (None, 0)
        self._dispatch[self.param_req.frame_id] = (None, 0)
        self.cmd_alive = [AliveCounterTx() for _ in range(n)]
        self.fd_alive = AliveCounterTx()
        limit, delta = int(self.pv["e2e_error_limit"]), int(self.pv["e2e_max_delta_counter"])
        self.sens_mon = [E2eMonitor(limit, delta) for _ in range(n)]
        self.aux_mon = [E2eMonitor(limit, delta) for _ in range(n)]
        # per-tick inputs
        self.motor_raw = [0] * n
        self.link_raw = [0] * n
        self.enc_err = [False] * n  # ENC_MOTOR_ERR or ENC_LINK_ERR in the joint's latest sensor frame
        self.drv_fault = [False] * n  # the module reports a latched driver fault (sensor or aux frame)
        self.flag_bad = [False] * n  # either of the two
        self._rejected_since_reset = False
        self.fresh = [False] * n
        self.missing = [0] * n
        self.ever_seen = [False] * n
        self.stale = [False] * n  # no valid sensor frame this tick: the joint's estimate is predicted or held
        self.sg_adc = [None] * n
        self.sg_fresh = [False] * n
        self.sg_bad = [0] * n
        self.aux_age = [0] * n  # ticks since the joint's last JOINT_AUX frame (its stream is supervised)
        self.last_jump_tick = [None] * n  # the tick of the joint's latest encoder jump
        self.causes: list[tuple[FaultCode, int]] = []  # every fault cause present this tick (code, joint)
        self.module_reset = False  # send FAULT_RESET to the modules in this tick's commands
        self.pending_reset = None  # (seq, last tick) of a RESET_FAULT waiting for the modules to clear
        self.host_queue: list[can.Message] = []
        # estimates
        self.q = np.zeros(n)
        self.theta = np.zeros(n)
        self.dq = np.zeros(n)
        self.dtheta = np.zeros(n)
        self.tau_J = np.zeros(n)
        self.r = np.zeros(n)
        self.sensors_valid = False
        # control
        self.q_ref = np.zeros(n)
        self.dq_ref = np.zeros(n)
        self.accelerating = False
        self.pending_target = None
        self.tau_cmd = np.zeros(n)
        self.brake_release_pending = False
        self.hold_q = np.zeros(n)
        self.brake_in_hold = False
        self.reaction_start_tick = 0
        self.quiet_since_tick = None
        # detection and faults
        self.det = Detection(0, 0, 0, 0)
        self.contact_flag = False
        self.collision_latched_mask = 0
        self.collision_joint = 0
        self.isolated_link = 0
        self.fault_code = FaultCode.NONE
        self.fault_joint = 0
        self.last_heartbeat_tick = 0
        self.tick = 0
        self.strategy = int(self.pv["reflex_strategy"])
        self.counters = {"frames_rx": 0, "frames_foreign": 0, "frames_bad": 0, "host_malformed": 0,
                         "host_requests": 0, "frames_late": 0, "values_saturated": 0}
        self.events: list[tuple[int, str, int, int]] = []  # (tick, kind, joint, isolated_link), also sent
        self.telem_event = protocol.codec("TELEM_EVENT")
        self.event_tx: list[can.Message] = []

    # ---- helpers
    def _pj(self, base: str) -> np.ndarray:
        """Per-joint parameter values as an array, cached until a parameter write."""
        a = self._pj_cache.get(base)
        if a is None:
            a = self._pj_cache[base] = np.array(P.per_joint(self.pv, base, self.n))
        return a

    def _pj_list(self, base: str) -> list[float]:
        """The same as a list of floats (for the per-joint loops), cached alike."""
        key = base + "[]"
        a = self._pj_cache.get(key)
        if a is None:
            a = self._pj_cache[key] = [float(x) for x in P.per_joint(self.pv, base, self.n)]
        return a

    def _ctx(self) -> Context:
        return Context(strategy=self.strategy, auto_recovery=bool(self.pv["auto_recovery"]),
                       fault_active=bool(self.causes))

    @property
    def frames_lost(self) -> int:
        """Sensor and aux frames whose loss an alive-counter step showed (accepted gaps up to the max delta)."""
        return sum(m.lost for m in self.sens_mon) + sum(m.lost for m in self.aux_mon)

    def _fire(self, ev: Event) -> bool:
        before = self.sm.state
        changed = self.sm.fire(ev, self._ctx(), self.tick)
        if changed:
            self._on_enter(before, self.sm.state)
        return changed

    def _event(self, kind: EventKind, joint: int = 0, isolated: int = 0, code: int = 0) -> None:
        """Record an event and send it as TELEM_EVENT in this tick."""
        label = {EventKind.STATE_CHANGE: f"state:{self.sm.state.name}", EventKind.FAULT: f"fault:{FaultCode(code).name}",
                 EventKind.CONTACT: "contact", EventKind.COLLISION: "collision",
                 EventKind.ISOLATION: "isolation"}[kind]
        self.events.append((self.tick, label, joint, isolated))
        self.event_tx.append(self._msg(self.telem_event, self.telem_event.encode({
            "EVENT": int(kind), "STATE": int(self.sm.state), "CODE": int(code), "JOINT": joint,
            "ISOLATED_LINK": isolated, "TICK": self.tick & 0xFFFFFFFF})))

    @property
    def state(self) -> State:
        return self.sm.state

    def t_s(self) -> float:
        return self.tick * self.dt

    def _msg(self, codec, data: bytes) -> can.Message:
        # on a CAN FD bus every controller frame goes as FD with bit-rate switch (same layouts): a
        # classic 8-byte frame takes 2.5x the bus time and would push the joints' sensor frames late
        return protocol.message(codec.frame_id, data, self.tick * self.dt, codec.is_fd or self.fd_bus)

    # ---- SYNC
    def sync(self, tick: int) -> can.Message:
        """The SYNC frame opening cycle `tick`."""
        data = self.sync_codec.encode({"SYNC_TICK": tick & 0xFFFF, "PROTOCOL_VERSION": protocol.PROTOCOL_VERSION})
        return protocol.message(self.sync_codec.frame_id, data, tick * self.dt, self.fd_bus)

    # ---- 1. receive
    def _receive(self, msg: can.Message) -> None:
        self.counters["frames_rx"] += 1
        entry = self._dispatch.get(msg.arbitration_id)
        if entry is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.counters["frames_foreign"] += 1  # SYNC echoes, our own frames on a shared bus, other nodes
            return
        handler, j = entry
        if handler is None:
            self.host_queue.append(msg)
        else:
            handler(j, msg)

    def _checked(self, codec, mon: E2eMonitor, msg: can.Message) -> dict | None:
        """Decode a protected frame and judge it (length, CRC, alive counter); None when rejected."""
        try:
            v = codec.decode(msg.data)
        except protocol.CrcError:
            self._reject(mon, E2eResult.CRC)
            return None
        except protocol.ProtocolError:
            self._reject(mon, E2eResult.LENGTH)
            return None
        if not mon.accept_counter(v["ALIVE"]).accepted:  # the monitor has counted it already
            self.counters["frames_bad"] += 1
            self._rejected_since_reset = True
            return None
        return v

    def _rx_sensor(self, j: int, msg: can.Message) -> None:
        v = self._checked(self.sens_codecs[j], self.sens_mon[j], msg)
        if v is None:
            return
        self.motor_raw[j] = v["MOTOR_COUNTS"]
        self.link_raw[j] = v["LINK_COUNTS"]
        # the sensor frame is the module's latest word on its latched faults (the aux frame's detail bits
        # come at a tenth of the rate)
        enc, drv = bool(v["ENC_MOTOR_ERR"] or v["ENC_LINK_ERR"]), bool(v["DRIVER_FAULT"])
        self.enc_err[j], self.drv_fault[j], self.flag_bad[j] = enc, drv, enc or drv
        self.fresh[j] = True

    def _rx_aux(self, j: int, msg: can.Message) -> None:
        self.aux_age[j] = 0  # the stream is alive (a bad frame is the monitor's business)
        v = self._checked(self.aux_codecs[j], self.aux_mon[j], msg)
        if v is None:
            return
        self.sg_adc[j] = v["STRAIN_ADC"]
        self.sg_fresh[j] = True
        if v["FLT_OVERTEMP"] or v["FLT_GATE_DRIVER"] or v["FLT_OVERCURRENT"] or v["FLT_CMD_TIMEOUT"]:
            self.drv_fault[j] = self.flag_bad[j] = True

    def _reject(self, mon: E2eMonitor, result: E2eResult) -> None:
        self.counters["frames_bad"] += 1
        self._rejected_since_reset = True
        mon.report(result)

    # ---- 2. fault checks
    def _check_faults(self, q_meas: np.ndarray | None, theta_meas: np.ndarray | None
                      ) -> tuple[tuple[FaultCode, int] | None, list[tuple[FaultCode, int]]]:
        """Every fault check of this tick (joint_firmware/faults.py has the table).

        Returns (the first condition that raises a fault now, every fault cause present now). A cause
        can outlast the condition that raised it (E2E streams that are still bad, a strain gauge that
        still disagrees, an encoder that jumped within the last ENCODER_QUIET_TICKS) and RESET is
        refused while any cause remains; each check runs every tick, in FAULT too, so the causes are
        known when a RESET arrives."""
        pv = self.pv
        n = self.n
        raised: tuple[FaultCode, int] | None = None
        causes: list[tuple[FaultCode, int]] = []
        timeout = int(pv["sensor_timeout_cycles"])
        started = self.sm.state is not State.INIT or any(self.ever_seen)
        if self._rejected_since_reset or any(self.flag_bad) or (started and max(self.missing) > 0) \
                or (self.cfg.aux_stream and max(self.aux_age) > int(pv["aux_period_ticks"])):
            for j in range(n):
                for mon in (self.sens_mon[j], self.aux_mon[j]):
                    if mon.consecutive_bad:
                        code = E2E_FAULT.get(mon.last_error, FaultCode.E2E_CRC)
                        causes.append((code, j + 1))
                        if mon.tripped and raised is None:
                            raised = code, j + 1
                if started and self.missing[j] > 0:
                    causes.append((FaultCode.SENSOR_TIMEOUT, j + 1))
                    if self.missing[j] >= timeout and raised is None:
                        raised = FaultCode.SENSOR_TIMEOUT, j + 1
                if self.enc_err[j]:
                    causes.append((FaultCode.ENCODER_ERROR, j + 1))
                    raised = raised or (FaultCode.ENCODER_ERROR, j + 1)
                if self.drv_fault[j]:
                    causes.append((FaultCode.DRIVER_FAULT, j + 1))
                    raised = raised or (FaultCode.DRIVER_FAULT, j + 1)
        if q_meas is not None:
            # per joint in plain floats: for 7 values cheaper than the dozen numpy calls it would take
            qm, thm = q_meas.tolist(), theta_meas.tolist()
            if self.sensors_valid:
                # jump against the prediction, so fast but smooth motion is not a jump; a joint without a
                # fresh frame holds its last reading: no jump
                jump, dt, fresh = pv["encoder_jump_rad"], self.dt, self.fresh
                q, dq, th, dth = self.q.tolist(), self.dq.tolist(), self.theta.tolist(), self.dtheta.tolist()
                for j in range(n):
                    if fresh[j] and (abs(qm[j] - (q[j] + dq[j] * dt)) > jump
                                     or abs(thm[j] - (th[j] + dth[j] * dt)) > jump):
                        self.last_jump_tick[j] = self.tick
                        raised = raised or (FaultCode.ENCODER_JUMP, j + 1)
            for j in range(n):
                last = self.last_jump_tick[j]
                if last is not None and self.tick - last < ENCODER_QUIET_TICKS:
                    causes.append((FaultCode.ENCODER_JUMP, j + 1))
            limit = pv["deflection_limit_rad"]
            for j in range(n):
                if abs(thm[j] - qm[j]) > limit:
                    causes.append((FaultCode.DEFLECTION_LIMIT, j + 1))
                    raised = raised or (FaultCode.DEFLECTION_LIMIT, j + 1)
        if pv["strain_gauge_check"]:
            for j in range(n):
                if self.sg_gain[j] <= 0 or self.sg_adc[j] is None:
                    continue
                adc = self.sg_adc[j]
                rail = adc <= 0 or adc >= 65535  # an ADC at a rail is a broken wire
                if self.sg_fresh[j] and self.sensors_valid and not rail:
                    tau_sg = (adc - self.sg_offset[j]) / self.sg_gain[j]
                    self.sg_bad[j] = self.sg_bad[j] + 1 if abs(tau_sg - self.tau_J[j]) > pv["torque_plausibility_Nm"] else 0
                if rail or self.sg_bad[j]:
                    causes.append((FaultCode.TORQUE_PLAUSIBILITY, j + 1))
                    if rail or self.sg_bad[j] >= SG_PLAUSIBILITY_SAMPLES:
                        raised = raised or (FaultCode.TORQUE_PLAUSIBILITY, j + 1)
        hb = pv["heartbeat_timeout_ms"]
        if hb > 0 and self.sm.state in ENABLED_STATES and (self.tick - self.last_heartbeat_tick) * self.dt * 1e3 > hb:
            causes.append((FaultCode.HEARTBEAT_TIMEOUT, 0))
            raised = raised or (FaultCode.HEARTBEAT_TIMEOUT, 0)
        return raised, causes

    def _enter_fault(self, code: FaultCode, joint: int) -> None:
        if self.sm.state is State.FAULT:
            return
        self.fault_code, self.fault_joint = code, joint
        self._event(EventKind.FAULT, joint, 0, int(code))
        self._fire(Event.FAULT)

    # ---- state entry actions
    def _on_enter(self, old: State, new: State) -> None:
        self._event(EventKind.STATE_CHANGE)
        if new not in (State.OPERATIONAL, State.CONTACT):
            self.pending_target = None  # targets belong to a MOVE of the operational arm
        if new is State.OPERATIONAL and old in (State.DISABLED, State.HOLD):
            self.q_ref = self.q.copy()
            self.traj.stop_at(self.q_ref)
            self.pending_target = None
            if old is State.DISABLED or self.brake_in_hold:
                # build the holding torque with the brake still engaged, then release it
                self.tau_cmd = np.zeros(self.n)
                self.brake_release_pending = True
            if old is State.HOLD:
                self._clear_collision()
                self.detector.reset()
                self.observer.reset(self.q, self.dq)
            self.brake_in_hold = False
        elif new is State.REACTION:
            self.reaction_start_tick = self.tick
            self.q_ref = self.q.copy()
            self.traj.stop_at(self.q_ref)
        elif new is State.HOLD:
            self.hold_q = self.q.copy()
            self.q_ref = self.hold_q.copy()
            self.brake_in_hold = self.strategy == Strategy.STOP
            self.quiet_since_tick = None
        elif new is State.DISABLED or new is State.FAULT:
            self.traj.stop_at(self.q)
            self.tau_cmd = np.zeros(self.n)
            if new is State.DISABLED:
                # disabling ends the collision episode: the next enable starts armed (a latch kept across
                # DISABLE -> ENABLE would disarm every later reaction)
                self._clear_collision()
        elif new is State.INIT:
            self._restart_sensing()

    def _restart_sensing(self) -> None:
        self.sensing.reset()
        self.sensors_valid = False
        for mon in self.sens_mon + self.aux_mon:
            mon.reset()
        self.missing = [0] * self.n
        self.ever_seen = [False] * self.n
        self.stale = [False] * self.n
        self.sg_bad = [0] * self.n
        self.sg_adc = [None] * self.n
        self.aux_age = [0] * self.n
        self.last_jump_tick = [None] * self.n
        self.enc_err = [False] * self.n
        self.drv_fault = [False] * self.n
        self.flag_bad = [False] * self.n
        self._rejected_since_reset = False
        self.observer.initialized = False
        self.detector.reset()
        self._clear_collision()
        self.fault_code, self.fault_joint = FaultCode.NONE, 0

    def _clear_collision(self) -> None:
        self.collision_latched_mask = 0
        self.collision_joint = 0
        self.isolated_link = 0

    # ---- the tick
    def step(self, rx_frames, tick: int, late_frames=()) -> list[can.Message]:
        """One control tick. late_frames: sensor frames the receive window refused for this tick
        (they arrived after the deadline): E2E-checked, so the alive counter stays in step, but their
        data is not used and the joint counts as missing."""
        self.tick = tick
        n = self.n
        self.fresh = [False] * n
        self.sg_fresh = [False] * n
        for msg in late_frames:
            entry = self._dispatch.get(msg.arbitration_id)
            self.counters["frames_late"] += 1
            if entry is not None and entry[0] == self._rx_sensor and not msg.is_extended_id:
                self._checked(self.sens_codecs[entry[1]], self.sens_mon[entry[1]], msg)
        for msg in rx_frames:
            self._receive(msg)
        for j in range(n):
            if self.fresh[j]:
                self.missing[j] = 0
                self.ever_seen[j] = True
        anyone = any(self.ever_seen)
        for j in range(n):
            if not self.fresh[j]:
                self.missing[j] += 1
                if not anyone and self.sm.state is State.INIT:
                    # nothing to miss before the bus is up; once any module talks, a silent one is missing
                    self.missing[j] = 0
        self.stale = [not f for f in self.fresh]
        if self.cfg.aux_stream and all(self.ever_seen):
            self._supervise_aux()
        q_meas = theta_meas = None
        if all(self.ever_seen):
            motor_acc = np.array([self.sensing.unwrap(j, self.motor_raw[j]) if self.fresh[j] else self.sensing.acc[j]
                                  for j in range(n)], dtype=float)
            theta_meas, q_meas = self.sensing.angles(motor_acc, np.array(self.link_raw, dtype=float))
        # 2. fault checks first
        self.module_reset = False
        fault, self.causes = self._check_faults(q_meas, theta_meas)
        if fault:
            self._enter_fault(*fault)
        tx: list[can.Message] = []
        if self.pending_reset is not None:
            tx.extend(self._resolve_reset())
        # 3. host requests
        for msg in self.host_queue:
            resp = self._host(msg)
            if resp is not None:
                tx.append(resp)
        self.host_queue.clear()
        # 4. sensing, estimation, observer
        if q_meas is not None:
            self._sense(q_meas, theta_meas)
        # 5. detection and state machine; none in FAULT (the data that caused the fault is not to be
        # trusted, and a timed-out joint's extrapolated angles leak through the coupled model into
        # every residual)
        if (self.sensors_valid and self.sm.state is not State.FAULT
                and max(self.missing) < self.pv["sensor_timeout_cycles"]):
            self._detect()
        if self.sm.state is State.INIT and self.sensors_valid and not self.causes:
            self._fire(Event.SENSORS_READY)
        self._timers()
        # 6./7. control and commands
        tx.extend(self._control())
        if self.event_tx:
            tx.extend(self.event_tx)
            self.event_tx = []
        if tick % int(self.pv["telemetry_period_ticks"]) == 0:
            tx.extend(self._telemetry())
        return tx

    def _resolve_reset(self) -> list[can.Message]:
        """The answer to a RESET_FAULT that waits for the modules (see _command): OK once no cause is left,
        NOT_ALLOWED with the remaining cause's code when one appears or the modules do not clear in time."""
        seq, last_tick = self.pending_reset
        if self.sm.state is not State.FAULT:
            self.pending_reset = None
            return []
        others = [c for c in self.causes if c[0] is not FaultCode.DRIVER_FAULT]
        if not self.causes:
            self.pending_reset = None
            self._fire(Event.RESET)
            return [self._response(Command.RESET_FAULT, seq, Status.OK, 0, 0.0)]
        if others or self.tick >= last_tick:
            self.pending_reset = None
            code = (others or self.causes)[0][0]
            return [self._response(Command.RESET_FAULT, seq, Status.NOT_ALLOWED, int(State.FAULT), float(int(code)))]
        return []

    def _supervise_aux(self) -> None:
        """A JOINT_AUX stream that falls silent is a missing frame each period it owes (one E2E outcome
        per expected frame), so e2e_error_limit silent periods trip AUX_TIMEOUT: strain-gauge, current
        and temperature supervision never stop quietly."""
        period = int(self.pv["aux_period_ticks"])
        for j in range(self.n):
            self.aux_age[j] += 1
            if self.aux_age[j] > period + AUX_SLACK_TICKS:
                self.aux_mon[j].report(E2eResult.MISSING)
                self._rejected_since_reset = True
                self.aux_age[j] -= period

    def _sense(self, q_meas: np.ndarray, theta_meas: np.ndarray) -> None:
        z = np.concatenate([q_meas, theta_meas])
        n = self.n
        held = []
        if not self.sensors_valid:
            self.estimator.reset(z)
            self.sensors_valid = True
        else:
            # a joint without a fresh frame: its first missed cycle is predicted (zero innovation: one tick
            # of the constant-acceleration model); from the second on it holds its last good reading at
            # rest, so a joint that stays silent is never extrapolated (STALE in its telemetry either way)
            if not all(self.fresh):
                pred = self.estimator.predict()
                for j in range(n):
                    if not self.fresh[j]:
                        if self.missing[j] <= 1:
                            z[j], z[n + j] = pred[j], pred[n + j]
                        else:
                            held.append(j)
            self.estimator.step(z)
            for j in held:
                for col in (j, n + j):
                    self.estimator.x[:, col] = (z[col], 0.0, 0.0)
        x = self.estimator.x
        self.q, self.theta = x[0, :n].copy(), x[0, n:].copy()
        self.dq, self.dtheta = x[1, :n].copy(), x[1, n:].copy()
        # torque from the measured (not filtered) angles: the double-encoder measurement itself
        self.q_meas, self.theta_meas = q_meas, theta_meas
        self.tau_J = self.sensing.torque_Nm(theta_meas, q_meas)
        self.r = self.observer.step(q_meas, self.dq, self.tau_J)

    def _thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.accelerating:
            return self._pj("contact_accel_Nm"), self._pj("collision_accel_Nm")
        return self._pj("contact_nominal_Nm"), self._pj("collision_nominal_Nm")

    def _detect(self) -> None:
        c_thr, x_thr = self._thresholds()
        det = self.detector.step(self.r, c_thr, x_thr, int(self.pv["debounce_samples"]),
                                 self.pv["isolation_fraction"])
        self.det = det
        st = self.sm.state
        # isolation: every joint that becomes significant proves the contact is on that link or beyond,
        # so the bound only tightens during an episode (cleared when the contact ends or is acknowledged).
        # It is frozen once a reaction moves the arm: residuals of a reflex motion are no evidence.
        if det.isolated_link > self.isolated_link and st in (State.OPERATIONAL, State.CONTACT):
            if self.isolated_link:
                self._event(EventKind.ISOLATION, det.isolated_link, det.isolated_link)
            self.isolated_link = det.isolated_link
        elif not det.contact_mask and not det.collision_mask and st in (State.OPERATIONAL, State.CONTACT):
            # the episode is over without a reaction (strategy NONE, or a contact that never collided): the
            # latch and the isolation go, so the next collision is reported, and reacted to, again
            self._clear_collision()
        if det.collision_mask and st in (State.OPERATIONAL, State.CONTACT):
            if not self.collision_latched_mask:
                self.collision_latched_mask = det.collision_mask
                self.collision_joint = det.first_collision_joint
                self._event(EventKind.COLLISION, det.first_collision_joint, self.isolated_link)
            # every tick the collision lasts: a strategy chosen while it lasts (NONE -> REFLEX) still reacts
            self._fire(Event.COLLISION)
        if det.contact_mask and not self.contact_flag:
            self.contact_flag = True
            j = int(np.argmax(np.abs(self.r) / c_thr)) + 1
            self._event(EventKind.CONTACT, j, self.isolated_link)
            self._fire(Event.CONTACT_ON)
        elif not det.contact_mask and self.contact_flag:
            self.contact_flag = False
            self._fire(Event.CONTACT_OFF)

    def _timers(self) -> None:
        st = self.sm.state
        if st is State.REACTION and (self.tick - self.reaction_start_tick) * self.dt >= self.pv["reaction_time_s"]:
            self._fire(Event.REACTION_DONE)
        elif st is State.HOLD and self.pv["auto_recovery"]:
            quiet = not self.det.contact_mask
            if quiet and self.quiet_since_tick is None:
                self.quiet_since_tick = self.tick
            elif not quiet:
                self.quiet_since_tick = None
            if self.quiet_since_tick is not None and \
                    (self.tick - self.quiet_since_tick) * self.dt >= self.pv["auto_recovery_delay_s"]:
                self._fire(Event.AUTO_RECOVER)

    # ---- 6. control
    def _gravity(self, q: np.ndarray) -> np.ndarray:
        fm, g = self.observer.flat, np.zeros(self.n)
        rbd.gravity(fm.mi, fm.mf, fm.grav, np.ascontiguousarray(q, dtype=float), *self._ctl_work.arrays[:3], g)
        return g

    def _pd(self, q_ref: np.ndarray, dq_ref: np.ndarray) -> np.ndarray:
        """Motor-side PD with gravity compensation: theta_ref = q_ref + K^-1 g(q_ref) (compiled)."""
        fm, out = self.observer.flat, np.zeros(self.n)
        kernels.pd_gravity(fm.mi, fm.mf, fm.grav, np.ascontiguousarray(q_ref, dtype=float),
                           np.ascontiguousarray(dq_ref, dtype=float), self.theta, self.dtheta, self.K,
                           self._pj("kp_Nm_rad"), self._pj("kd_Nms_rad"), *self._ctl_work.arrays[:3],
                           self._ctl_g, out)
        return out

    def _control(self) -> list[can.Message]:
        st = self.sm.state
        n = self.n
        enable, brake = False, True
        target = np.zeros(n)
        self.accelerating = False
        if self.sensors_valid and st in ENABLED_STATES:
            enable, brake = True, False
            if st in (State.OPERATIONAL, State.CONTACT):
                q_ref, dq_ref, _, acc = self.traj.sample(self.dt)
                self.q_ref, self.dq_ref, self.accelerating = q_ref, dq_ref, acc
                target = self._pd(q_ref, dq_ref)
            elif st is State.REACTION:
                target = self._reaction()
            elif st is State.HOLD:
                target = self._pd(self.hold_q, np.zeros(n))
                brake = self.brake_in_hold
        if enable and not brake:
            # torque and torque-rate limits per joint in plain floats (7 values: cheaper than numpy calls)
            limited = [hi if x > hi else (-hi if x < -hi else x)
                       for x, hi in zip(target.tolist(), self._pj_list("tau_max_Nm"))]
            if st is State.REACTION:
                tau_l = limited  # a reflex must act at once: only the torque limit applies
            else:
                dt = self.dt
                tau_l = []
                for x, prev, rate in zip(limited, self.tau_cmd.tolist(), self._pj_list("dtau_max_Nm_s")):
                    step, d = rate * dt, x - prev
                    tau_l.append(prev + (step if d > step else (-step if d < -step else d)))
            if self.brake_release_pending:
                # keep the brake while the rate-limited torque builds up to the holding torque
                brake = True
                if max(abs(x - y) for x, y in zip(limited, tau_l)) < 0.5:
                    self.brake_release_pending = False
            tau = np.array(tau_l)
        else:
            tau = np.zeros(n)
        self.tau_cmd = tau
        return self._encode_commands(tau, enable, brake)

    def _reaction(self) -> np.ndarray:
        s = self.strategy
        n = self.n
        if s == Strategy.STOP:
            return self._pd(self.q_ref, np.zeros(n))
        if s == Strategy.ZERO_G:
            return self._gravity(self.q).copy()
        if s == Strategy.REFLEX:
            return self._gravity(self.q) + self.pv["k_reflex"] * self.r
        if s == Strategy.ADMITTANCE:
            self.q_ref = np.minimum(np.maximum(self.q_ref + self.pv["k_admittance_rad_Nms"] * self.r * self.dt,
                                               self.q_min), self.q_max)
            return self._pd(self.q_ref, self.pv["k_admittance_rad_Nms"] * self.r)
        return self._pd(self.q_ref, np.zeros(n))  # NONE never reacts; kept total for safety

    def _encode_commands(self, tau: np.ndarray, enable: bool, brake: bool) -> list[can.Message]:
        en, br, rs = int(enable), int(brake), int(self.module_reset)
        tau_l, clipped = protocol.saturate(tau.round(2).tolist(), *_TAU_RANGE)
        if clipped:
            self.counters["values_saturated"] += 1
            if any(x != x for x in tau.tolist()):
                tau_l, enable, en = [0.0] * self.n, False, 0  # a torque that is not a number drives nothing
        if self.cfg.command_frames == "fd":
            v = dict(zip(_FD_TAU, tau_l))
            v.update(dict.fromkeys(_FD_ENABLE, en))
            v.update(dict.fromkeys(_FD_BRAKE, br))
            v.update(dict.fromkeys(_FD_RESET, rs))
            v["ALIVE"] = self.fd_alive.next()
            return [self._msg(self.fd_codec, self.fd_codec.encode(v))]
        return [self._msg(c, c.encode({"TAU_CMD": tau_l[j], "ENABLE": en, "BRAKE": br, "FAULT_RESET": rs,
                                       "ALIVE": self.cmd_alive[j].next()}))
                for j, c in enumerate(self.cmd_codecs)]

    # ---- 7. telemetry
    def _telemetry(self) -> list[can.Message]:
        det = self.det
        out = [self._msg(self.telem_state, self.telem_state.encode({
            "STATE": int(self.sm.state), "FAULT_CODE": int(self.fault_code), "FAULT_JOINT": self.fault_joint,
            "COLLISION_JOINT": self.collision_joint, "CONTACT_MASK": det.contact_mask,
            "PHASE_ACCEL": int(self.accelerating), "COLLISION_MASK": self.collision_latched_mask,
            "STRATEGY": self.strategy, "ISOLATED_LINK": self.isolated_link, "TICK": self.tick & 0xFFFF}))]
        cols = {}
        for name, arr in (("RESIDUAL", self.r), ("TAU_J", self.tau_J), ("Q", self.q), ("DQ", self.dq)):
            cols[name], clipped = protocol.saturate(arr.round(_TELEM_DIGITS[name]).tolist(), *_TELEM_RANGE[name])
            if clipped:
                self.counters["values_saturated"] += 1
        r, tj, q, dq = cols["RESIDUAL"], cols["TAU_J"], cols["Q"], cols["DQ"]
        for j, c in enumerate(self.telem_joint):
            out.append(self._msg(c, c.encode({"RESIDUAL": r[j], "TAU_J": tj[j], "Q": q[j], "DQ": dq[j],
                                              "STALE": int(self.stale[j])})))
        return out

    # ---- 3. host service
    def _host(self, msg: can.Message) -> can.Message | None:
        """The answer to one host request; None when it comes in a later tick (a RESET that waits for the
        modules to clear their latched faults)."""
        self.counters["host_requests"] += 1
        data = bytes(msg.data)
        is_param = msg.arbitration_id == self.param_req.frame_id
        codec = self.param_req if is_param else self.host_req
        try:
            v = codec.decode(data)
        except protocol.ProtocolError:
            self.counters["host_malformed"] += 1
            seq = data[1] if len(data) > 1 else 0
            first = data[0] if data else 0
            if is_param:
                return self._param_response(first & 0x0F, seq, 0, Status.BAD_ARGUMENT, float(DETAIL_BAD_LENGTH))
            return self._response(first, seq, Status.BAD_ARGUMENT, DETAIL_BAD_LENGTH, 0.0)
        if is_param:
            return self._param(v)
        return self._command(v)

    def _response(self, cmd: int, seq: int, status: Status, detail: int = 0, value: float = 0.0) -> can.Message:
        return self._msg(self.host_resp, self.host_resp.encode(
            {"CMD_ID": cmd, "SEQ": seq, "STATUS": int(status), "DETAIL": detail, "VALUE": float(value)}))

    def _param_response(self, op: int, seq: int, index: int, status: Status, value: float = 0.0) -> can.Message:
        return self._msg(self.param_resp, self.param_resp.encode(
            {"OP": op, "STATUS": int(status), "SEQ": seq, "INDEX": index, "VALUE": float(value)}))

    def _command(self, v: dict) -> can.Message:
        cmd, seq, arg_u, arg_f = v["CMD_ID"], v["SEQ"], v["ARG_U16"], v["ARG_F32"]
        st = self.sm.state
        ok = lambda value=0.0: self._response(cmd, seq, Status.OK, 0, value)  # noqa: E731
        not_allowed = lambda: self._response(cmd, seq, Status.NOT_ALLOWED, int(st), 0.0)  # noqa: E731
        if cmd == Command.HEARTBEAT:
            self.last_heartbeat_tick = self.tick
            return ok()
        if cmd == Command.GET_STATE:
            return ok(float(int(st)))
        if cmd == Command.ENABLE:
            if st in (State.OPERATIONAL, State.CONTACT):
                return ok()
            if st is State.DISABLED and self.sensors_valid:
                self.last_heartbeat_tick = self.tick
                self._fire(Event.ENABLE)
                return ok()
            return not_allowed()
        if cmd == Command.DISABLE:
            if st in ENABLED_STATES:
                self._fire(Event.DISABLE)
                return ok()
            return ok() if st is State.DISABLED else not_allowed()
        if cmd == Command.STOP:
            if st in (State.OPERATIONAL, State.CONTACT):
                self.traj.stop_at(self.q_ref)
                self.pending_target = None
                return ok()
            return not_allowed()
        if cmd == Command.SET_TARGET:
            if st not in (State.OPERATIONAL, State.CONTACT):
                return not_allowed()  # a target belongs to the next MOVE of the operational arm
            if not 1 <= arg_u <= self.n:
                return self._response(cmd, seq, Status.BAD_ARGUMENT, DETAIL_BAD_INDEX, float(self.n))
            j = arg_u - 1
            if not math.isfinite(arg_f) or arg_f < self.q_min[j]:
                return self._response(cmd, seq, Status.BAD_ARGUMENT, DETAIL_BELOW_MIN, float(self.q_min[j]))
            if arg_f > self.q_max[j]:
                return self._response(cmd, seq, Status.BAD_ARGUMENT, DETAIL_ABOVE_MAX, float(self.q_max[j]))
            if self.pending_target is None:
                self.pending_target = self.q_ref.copy()
            self.pending_target[j] = arg_f
            return ok(arg_f)
        if cmd == Command.MOVE:
            # the targets set since the last MOVE are this MOVE's, whatever its answer: a refused MOVE
            # leaves none behind for a later one
            target, self.pending_target = self.pending_target, None
            if st not in (State.OPERATIONAL, State.CONTACT):
                return not_allowed()
            if self.traj.active:
                return self._response(cmd, seq, Status.BUSY, int(st), float(self.traj.T - self.traj.t))
            if target is None:
                target = self.q_ref
            vmax, amax = self._pj("v_max_rad_s"), self._pj("a_max_rad_s2")
            t_min = PointToPoint.min_duration_s(self.q_ref, target, vmax, amax)
            if not math.isfinite(arg_f) or arg_f < 0 or (0 < arg_f < t_min):
                return self._response(cmd, seq, Status.BAD_ARGUMENT, DETAIL_BELOW_MIN, t_min)
            if arg_f > 600:
                return self._response(cmd, seq, Status.BAD_ARGUMENT, DETAIL_ABOVE_MAX, 600.0)
            T = self.traj.start(self.q_ref, target, vmax, amax, arg_f)
            return ok(T)
        if cmd == Command.SET_STRATEGY:
            if st is State.REACTION:
                return self._response(cmd, seq, Status.BUSY, int(st), float(self.strategy))
            if arg_u > max(Strategy):
                return self._response(cmd, seq, Status.BAD_ARGUMENT, DETAIL_ABOVE_MAX, float(max(Strategy)))
            self.strategy = arg_u
            self.pv["reflex_strategy"] = float(arg_u)
            return ok(float(arg_u))
        if cmd == Command.ACK:
            if st is State.REACTION:
                return self._response(cmd, seq, Status.BUSY, int(st), 0.0)
            if st is State.HOLD:
                self._fire(Event.ACK)
                return ok()
            return not_allowed()
        if cmd == Command.RESET_FAULT:
            if st is not State.FAULT:
                return not_allowed()
            if self.pending_reset is not None:
                return self._response(cmd, seq, Status.BUSY, int(st), float(int(FaultCode.DRIVER_FAULT)))
            others = [c for c in self.causes if c[0] is not FaultCode.DRIVER_FAULT]
            if others:  # a cause the firmware sees is still there: VALUE names its code
                return self._response(cmd, seq, Status.NOT_ALLOWED, int(st), float(int(others[0][0])))
            if self.causes:
                # only latched module faults: ask the modules to clear them (FAULT_RESET edge in this tick's
                # commands) and answer when their frames say whether they did
                self.module_reset = True
                self.pending_reset = (seq, self.tick + int(self.pv["aux_period_ticks"]) + MODULE_RESET_SLACK_TICKS)
                return None
            self._fire(Event.RESET)
            return ok()
        return self._response(cmd, seq, Status.UNKNOWN_COMMAND, 0, 0.0)

    def _param(self, v: dict) -> can.Message:
        op, seq, index, value = v["OP"], v["SEQ"], v["INDEX"], v["VALUE"]
        p = P.BY_INDEX.get(index)
        if p is None or p.joint > self.n:
            return self._param_response(op, seq, index, Status.UNKNOWN_COMMAND, 0.0)
        if op == ParamOp.READ:
            return self._param_response(op, seq, index, Status.OK, self.pv[p.name])
        if op == ParamOp.READ_MIN:
            return self._param_response(op, seq, index, Status.OK, p.minimum)
        if op == ParamOp.READ_MAX:
            return self._param_response(op, seq, index, Status.OK, p.maximum)
        if op == ParamOp.READ_DEFAULT:
            return self._param_response(op, seq, index, Status.OK, p.default)
        if op != ParamOp.WRITE:
            return self._param_response(op, seq, index, Status.UNKNOWN_COMMAND, 0.0)
        if p.write is P.Write.READ_ONLY:
            return self._param_response(op, seq, index, Status.NOT_ALLOWED, self.pv[p.name])
        if p.write is P.Write.NOT_OPERATIONAL and self.sm.state in ENABLED_STATES:
            return self._param_response(op, seq, index, Status.NOT_ALLOWED, float(int(self.sm.state)))
        if not math.isfinite(value) or value < p.minimum:
            return self._param_response(op, seq, index, Status.BAD_ARGUMENT, p.minimum)
        if value > p.maximum:
            return self._param_response(op, seq, index, Status.BAD_ARGUMENT, p.maximum)
        if p.kind is not P.Kind.FLOAT and value != int(value):
            return self._param_response(op, seq, index, Status.BAD_ARGUMENT, float(round(value)))
        if p.name == "reflex_strategy" and self.sm.state is State.REACTION:
            return self._param_response(op, seq, index, Status.BUSY, self.pv[p.name])
        if p.name == "sensor_deadline_us" and value > P.sensor_deadline_max_us(self.dt):
            return self._param_response(op, seq, index, Status.BAD_ARGUMENT, P.sensor_deadline_max_us(self.dt))
        self.pv[p.name] = float(value)
        self._param_changed(p.name)
        return self._param_response(op, seq, index, Status.OK, float(value))

    def _param_changed(self, name: str) -> None:
        self._pj_cache.clear()
        if name.startswith("k_obs_1_s"):
            self.observer.k = self._pj("k_obs_1_s")
        elif name == "reflex_strategy":
            self.strategy = int(self.pv[name])
        elif name == "e2e_error_limit":
            for mon in self.sens_mon + self.aux_mon:
                mon.limit = int(self.pv[name])
        elif name == "e2e_max_delta_counter":
            for mon in self.sens_mon + self.aux_mon:
                mon.max_delta = int(self.pv[name])
