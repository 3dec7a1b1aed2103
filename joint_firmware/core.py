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
from . import kernels, quietbag
from . import params as P
from . import protocol
from .config import FirmwareConfig
from .detection import Detection, Detector
from . import wire
from .e2e import E2eResult
from .e2e_monitor import monitor_bank
from .iso15066 import REGIONS
from .estimator import VelocityEstimator
from .observer import MomentumObserver
from .protocol import Command, FaultCode, ParamOp, State, Status, Strategy

EventKind = protocol._enum("EventKind", "TELEM_EVENT", "EVENT")
from .sensing import EncoderSensing
from .statemachine import ENABLED_STATES, Context, Event, StateMachine
from .trajectory import PointToPoint

_NO_FRAME = (-1,) + (0,) * (wire.ROW_COLS - 1)  # the row of an error frame, or of one longer than CAN carries
_NO_DATA = bytes(64)
TX_ROWS = 64  # frames one tick can send: commands (1 or n), n + 1 telemetry, responses and events
DETAIL_BELOW_MIN, DETAIL_ABOVE_MAX, DETAIL_BAD_INDEX = 1, 2, 3
MOVING_RAD_S = 1e-3  # a reference speed above this is a move driving the arm on (escalation)
ID_IDLE, ID_WINDOW, ID_SEARCH, ID_DONE = range(4)  # identification: none yet, collecting r, fitting, done
RETRACT_SPEED_M_S = 0.25  # the RETRACT reaction's speed: ISO 10218-1's reduced speed (hand guiding, teach)
# TELEM_STATE's signals in the order Firmware._telemetry fills them
TELEM_STATE_SIGNALS = ("STATE", "FAULT_CODE", "FAULT_JOINT", "COLLISION_JOINT", "CONTACT_MASK", "PHASE_ACCEL",
                       "COLLISION_MASK", "STRATEGY", "ISOLATED_LINK", "TICK")
NO_DETECTION = Detection(0, 0, 0, 0)  # a quiet tick's (never mutated: each tick sets a new one)
QUIET_NO, QUIET_MOVE, QUIET_HOLD = range(3)  # which tick kernels.quiet_tick covers (Firmware._quiet)
TEL_NONE, TEL_KERNEL, TEL_PYTHON = range(3)  # a quiet tick's telemetry: none, inside it, after it (quiet_telemetry)
MODULE_RESET_SLACK_TICKS = 3  # a module's answer to FAULT_RESET: its next sensor frame, its next aux frame
# the fault a stream's last E2E error stands for (an OK result has no fault: E2E_CRC keeps the table total)
E2E_FAULT = {E2eResult.CRC: FaultCode.E2E_CRC, E2eResult.COUNTER_REPEATED: FaultCode.E2E_COUNTER,
             E2eResult.COUNTER_SKIPPED: FaultCode.E2E_COUNTER, E2eResult.LENGTH: FaultCode.E2E_LENGTH,
             E2eResult.MISSING: FaultCode.AUX_TIMEOUT}
_E2E_CODES = np.array([int(E2E_FAULT.get(r, FaultCode.E2E_CRC)) for r in E2eResult], dtype=np.int64)
_FRONT_CODES = np.zeros(6, dtype=np.int64)
for _k, _c in ((kernels.C_TIMEOUT, FaultCode.SENSOR_TIMEOUT), (kernels.C_ENCODER, FaultCode.ENCODER_ERROR),
               (kernels.C_DRIVER, FaultCode.DRIVER_FAULT), (kernels.C_JUMP, FaultCode.ENCODER_JUMP),
               (kernels.C_DEFLECTION, FaultCode.DEFLECTION_LIMIT),
               (kernels.C_TORQUE, FaultCode.TORQUE_PLAUSIBILITY)):
    _FRONT_CODES[_k] = int(_c)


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
        self._load_observer_model()
        self._ctl_work = rbd.Work(n)  # the control law's scratch arrays (g of the reference)
        self._pfl_work, self._pfl_M, self._pfl_J = rbd.Work(n), np.zeros((n, n)), np.zeros((3, n))  # the limiter's
        self._pfl_L, self._pfl_y = np.zeros((n, n)), np.zeros(n)
        self.pfl_scale = 1.0  # the move's clock against real time (power and force limiting)
        # a tick on which nothing is going on runs as one compiled call (kernels.quiet_tick); False: step by step
        # (the same kernels one by one: the tests compare the two)
        self.quiet_path = True
        # Cartesian thresholds: the flange wrench estimate [F (3), M (3), |F|, |M|] and its debounce counters
        self._cart_work, self._cart_J, self._cart_A = rbd.Work(n), np.zeros((6, n)), np.zeros((6, 7))
        # identification (kernels.identify_link): the links' surface points, the window's residual and pose
        sf = cfg.surface
        self._id_pts = np.ascontiguousarray(sf.pts) if sf is not None else np.zeros((0, 3))
        self._id_nrm = np.ascontiguousarray(sf.nrm) if sf is not None else np.zeros((0, 3))
        self._id_start = np.asarray(sf.start, np.int64) if sf is not None else np.zeros(n + 1, np.int64)
        self._id_work, self._id_J, self._id_best = rbd.Work(n), np.zeros((3, n)), np.zeros((n, kernels.ID_COLS))
        self._id_phase, self._id_end_tick, self._id_link = ID_IDLE, 0, 0
        self._id_r, self._id_q, self._id_dq, self._id_r_tick = np.zeros(n), np.zeros(n), np.zeros(n), 0
        # the residuals around the fitted sample (kernels.RS_*: the observer's history, then the ticks after),
        # for the force's lag-free estimate (kernels.contact_force)
        self._id_rs, self._id_rows, self._id_force = np.zeros((kernels.RS_ROWS, n)), 0, np.zeros(3)
        self._id_force_tick = 0  # the instant the identified force describes
        self.identification: dict | None = None  # the last one: see _identified
        self._retract = None  # RETRACT's plan: (start tick, q0, q1, duration)
        self.wrench = np.zeros(8)
        self._cart_up_x = self._cart_up_c = self._cart_down_c = 0
        self.cart_contact = False
        self._ctl_g = np.zeros(n)
        self.detector = Detector(n)
        self.traj = PointToPoint(n)
        self.sm = StateMachine()
        self.K = cfg.array("stiffness_Nm_rad")
        self.D = cfg.array("damping_Nms_rad")
        self.q_min, self.q_max = cfg.array("q_min_rad"), cfg.array("q_max_rad")
        # codecs, looked up once
        self.sens_codecs = [protocol.joint_frame("JOINT_SENSORS", j + 1) for j in range(n)]
        self.aux_codecs = [protocol.joint_frame("JOINT_AUX", j + 1) for j in range(n)]
        self.cmd_codecs = [protocol.joint_frame("JOINT_CMD", j + 1) for j in range(n)]
        self.telem_state = protocol.codec("TELEM_STATE")
        self.telem_joint = [protocol.joint_frame("TELEM_JOINT", j + 1) for j in range(n)]
        self.sync_codec = protocol.codec("SYNC")
        self._sync = wire.Layout.of("SYNC", ("SYNC_TICK", "PROTOCOL_VERSION"))
        self._sync_phys = np.array([0.0, float(protocol.PROTOCOL_VERSION)])
        self.sync_len = self._sync.length
        self.sync_rows = np.zeros((1, 64), dtype=np.uint8)  # one row, as a bus's send_rows takes frames
        self.sync_out = self.sync_rows[0]
        self.host_req = protocol.codec("HOST_REQ")
        self.host_resp = protocol.codec("HOST_RESP")
        self.param_req = protocol.codec("PARAM_REQ")
        self.param_resp = protocol.codec("PARAM_RESP")
        # one lookup per received frame: ID -> the receive kernel's stream (j: JOINT_SENSORS_j+1, n + j:
        # JOINT_AUX_j+1), or -1 for a host request
        self._stream = {c.frame_id: j for j, c in enumerate(self.sens_codecs)}
        self._stream.update({c.frame_id: n + j for j, c in enumerate(self.aux_codecs)})
        self._stream[self.host_req.frame_id] = -1
        self._stream[self.param_req.frame_id] = -1
        self._stream_of = np.full(2048, kernels.STREAM_NONE, dtype=np.int64)  # the same, by standard ID
        for fid, k in self._stream.items():
            self._stream_of[fid] = k
        # a tick's frames as rows (wire.ROW_*): those received (step makes them of messages; step_rows gets
        # them from the bus), what gather sorts them into, and those sent (tx_*, read by tx_messages or the bus)
        self._rx_cap = 0
        self._qbag = None  # kernels.quiet_tick's fixed arrays in one bag (quiet_bag)
        self._grow_rx(64)
        self._g = np.zeros(kernels.G_LEN, dtype=np.int64)
        self.tx_count = 0
        self.tx_ids = np.zeros(TX_ROWS, dtype=np.int64)
        self.tx_len = np.zeros(TX_ROWS, dtype=np.int64)
        self.tx_fd = np.zeros(TX_ROWS, dtype=np.uint8)
        self.tx_data = np.zeros((TX_ROWS, 64), dtype=np.uint8)
        # the encoders (kernels.encode_commands, encode_telemetry): layouts from the DBC, alive counters
        if self.fd_bus:
            cmd = [wire.Layout.of("JOINT_CMD_FD", kernels.CMD_FD_TX)]
        else:
            cmd = [wire.Layout.of(c.name, kernels.CMD_TX) for c in self.cmd_codecs]
        self._cmd_li, self._cmd_lf, self._cmd_len = cmd[0].li, cmd[0].lf, cmd[0].length
        self._cmd_crc = np.array([x.crc_state for x in cmd], dtype=np.int64)
        self._cmd_ids = np.array([x.frame_id for x in cmd], dtype=np.int64)
        self._cmd_alive = np.zeros(len(cmd), dtype=np.int64)
        self._cmd_phys = np.zeros(len(cmd[0].signals))
        self._cmd_out = np.zeros((len(cmd), cmd[0].length), dtype=np.uint8)
        # command_tick: release pending, torque clipped; quiet_tick: frames, accelerating, telemetry signals clipped
        self._cmd_flags = np.zeros(5, dtype=np.int64)
        tel = [wire.Layout.of(c.name, kernels.TELEM_TX) for c in self.telem_joint]
        self._tel = tel[0]
        self._tel_crc = np.array([x.crc_state for x in tel], dtype=np.int64)
        self._tel_ids = np.array([x.frame_id for x in tel], dtype=np.int64)
        self._tel_phys = np.zeros(len(kernels.TELEM_TX))
        self._tel_out = np.zeros((n, tel[0].length), dtype=np.uint8)
        # TELEM_STATE packed by wire.pack as well (no python-can message on the way to the tick's rows)
        self._tstate = wire.Layout.of("TELEM_STATE", TELEM_STATE_SIGNALS)
        self._tstate_phys = np.zeros(len(TELEM_STATE_SIGNALS))
        self._tstate_out = np.zeros((1, self._tstate.length), dtype=np.uint8)
        self._tstate_ids = np.array([self._tstate.frame_id], dtype=np.int64)
        # the compiled front end (kernels.front): layouts from the DBC, the E2E monitors of the 2n streams,
        # the per-joint receive state and the settings it reads, in arrays made here
        sens = [wire.Layout.of(c.name, kernels.SENSOR_RX) for c in self.sens_codecs]
        aux = [wire.Layout.of(c.name, kernels.AUX_RX) for c in self.aux_codecs]
        self._sens_li, self._sens_lf, self._aux_li, self._aux_lf = sens[0].li, sens[0].lf, aux[0].li, aux[0].lf
        self._crc = np.array([x.crc_state for x in sens + aux], dtype=np.int64)
        self._mon, mons = monitor_bank(2 * n, int(self.pv["e2e_error_limit"]), int(self.pv["e2e_max_delta_counter"]))
        self.sens_mon, self.aux_mon = mons[:n], mons[n:]
        self._ji = np.zeros((n, kernels.JI_COLS), dtype=np.int64)
        self._ji[:, kernels.MOTOR_ZERO] = [j.motor_zero_counts for j in cfg.joints]
        jf = self._jf = np.zeros((n, kernels.JF_COLS))
        se = self.sensing
        jf[:, kernels.JF_MOTOR_SCALE], jf[:, kernels.JF_LINK_SCALE] = se.motor_scale, se.link_scale
        jf[:, kernels.JF_LINK_OFFSET], jf[:, kernels.JF_CENTRE] = se.link_offset, se.centre
        jf[:, kernels.JF_SG_GAIN] = cfg.array("sg_gain_counts_per_Nm")
        jf[:, kernels.JF_SG_OFFSET] = cfg.array("sg_offset_counts")
        jf[:, kernels.JF_STIFFNESS], jf[:, kernels.JF_DAMPING] = self.K, self.D
        jf[:, kernels.JF_MULTITURN] = cfg.array("q_max_rad") - cfg.array("q_min_rad") > 2 * math.pi
        self._fs = np.zeros(kernels.FS_LEN, dtype=np.int64)
        self._fs[kernels.FS_SENS_LEN], self._fs[kernels.FS_AUX_LEN] = sens[0].length, aux[0].length
        self._ff = np.zeros(kernels.FF_LEN)
        self._phys = np.zeros(max(len(kernels.SENSOR_RX), len(kernels.AUX_RX)))
        self._q_meas, self._theta_meas = np.zeros(n), np.zeros(n)
        self._causes = np.zeros((8 * n + 8, 2), dtype=np.int64)
        self._load_front_settings()
        self._restart_inputs()
        self.causes: list[tuple[FaultCode, int]] = []  # every fault cause present this tick (code, joint)
        self.module_reset = False  # send FAULT_RESET to the modules in this tick's commands
        self.pending_reset = None  # (seq, last tick) of a RESET_FAULT waiting for the modules to clear
        self.host_queue: list[can.Message] = []
        # estimates
        # the estimates, rows of one array that kernels.sense writes in place (q, dq, theta, dtheta, tau_J)
        self._est = np.zeros((kernels.EST_ROWS, n))
        self.q, self.dq, self.theta = self._est[kernels.EST_Q], self._est[kernels.EST_DQ], self._est[kernels.EST_THETA]
        self.dtheta, self.tau_J = self._est[kernels.EST_DTHETA], self._est[kernels.EST_TAU_J]
        self._z, self._pred = np.zeros(2 * n), np.zeros(2 * n)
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
        self.contact_since_tick = 0  # when the current contact-level episode began
        # escalation: when a move first drove the arm into the present contact episode (None: none did),
        # and the last tick a contact was seen (the episode ends after contact_escalation_s without one)
        self.driven_since_tick: int | None = None
        self.contact_seen_tick = 0
        # the episode's identified contact (body 0-based, point in its joint frame, unit force in the base frame):
        # a press there that no joint threshold sees still counts (contact_point_force_N)
        self._press: tuple[int, np.ndarray, np.ndarray] | None = None
        self.press_force_N = 0.0
        self.contact_joint = 0
        self.collision_latched_mask = 0
        self.collision_joint = 0
        self.isolated_link = 0
        self.fault_code = FaultCode.NONE
        self.fault_joint = 0
        self.last_heartbeat_tick = 0
        self.host_supervised = False  # a host that sends heartbeats is watched (heartbeat_supervision)
        self.tick = 0
        self.strategy = int(self.pv["reflex_strategy"])
        self.counters = {"frames_rx": 0, "frames_foreign": 0, "frames_bad": 0, "host_malformed": 0,
                         "host_requests": 0, "host_e2e_crc": 0, "host_e2e_repeated": 0, "frames_late": 0,
                         "values_saturated": 0, "contact_escalations": 0}
        # E2E of the host streams: the last request frame of each (a repeat of it is dropped), and the
        # controller's ALIVE counters of its two answer streams
        self._last_request: dict[int, bytes] = {}
        self._answer_alive = {self.host_resp.frame_id: 0, self.param_resp.frame_id: 0}
        self.events: list[tuple[int, str, int, int]] = []  # (tick, kind, joint, isolated_link), also sent
        self.telem_event = protocol.codec("TELEM_EVENT")
        self.telem_contact, self.telem_contact_force = protocol.codec("TELEM_CONTACT"), protocol.codec("TELEM_CONTACT_FORCE")
        self.event_tx: list[can.Message] = []

    def _load_observer_model(self) -> None:
        """The observer's link friction model and the strain-gauge fusion's filter step per reading (0: off)
        from the parameter table."""
        t = self.pv["sg_fusion_s"]
        self._sg_a = 0.0 if t <= 0.0 else 1.0 - math.exp(-self.pv["aux_period_ticks"] * self.dt / t)
        fric = self.observer.fric
        fric[kernels.FR_V] = self._pj("friction_viscous_Nms_rad")
        fric[kernels.FR_C] = self._pj("friction_coulomb_Nm")
        fric[kernels.FR_VS] = self.pv["friction_smooth_rad_s"]

    # ---- helpers
    def _pj(self, base: str) -> np.ndarray:
        """Per-joint parameter values as an array, cached until a parameter write."""
        a = self._pj_cache.get(base)
        if a is None:
            a = self._pj_cache[base] = np.array(P.per_joint(self.pv, base, self.n))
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
        self.event_tx.append(self._msg(self.telem_event, self._encode(self.telem_event, {
            "EVENT": int(kind), "STATE": int(self.sm.state), "CODE": int(code), "JOINT": joint,
            "ISOLATED_LINK": isolated, "TICK": self.tick & 0xFFFFFFFF})))

    # ---- the receive state, read as lists (kernels.front keeps it in arrays)
    def _ji_list(self, col: int, kind=int) -> list:
        return [kind(x) for x in self._ji[:, col].tolist()]

    @property
    def fresh(self) -> list[bool]:
        """A valid sensor frame of the joint arrived this tick."""
        return self._ji_list(kernels.FRESH, bool)

    @property
    def stale(self) -> list[bool]:
        """No valid sensor frame this tick: the joint's estimate is predicted or held."""
        return [not f for f in self.fresh]

    @property
    def missing(self) -> list[int]:
        """Consecutive ticks without a valid sensor frame of the joint."""
        return self._ji_list(kernels.MISSING)

    @property
    def ever_seen(self) -> list[bool]:
        return self._ji_list(kernels.EVER, bool)

    @property
    def sg_adc(self) -> list[int | None]:
        """The joint's latest strain-gauge reading (None before the first aux frame)."""
        return [None if x < 0 else x for x in self._ji_list(kernels.SG_ADC)]

    def _load_front_settings(self) -> None:
        """The parameters kernels.front reads, copied at configuration and at each parameter write."""
        pv, fs, ff = self.pv, self._fs, self._ff
        fs[kernels.FS_TIMEOUT] = int(pv["sensor_timeout_cycles"])
        fs[kernels.FS_AUX_STREAM] = int(bool(self.cfg.aux_stream))
        fs[kernels.FS_AUX_PERIOD] = int(pv["aux_period_ticks"])
        fs[kernels.FS_SG_CHECK] = int(bool(pv["strain_gauge_check"]))
        ff[kernels.FF_DT], ff[kernels.FF_JUMP] = self.dt, pv["encoder_jump_rad"]
        ff[kernels.FF_DEFLECTION], ff[kernels.FF_PLAUSIBILITY] = pv["deflection_limit_rad"], pv["torque_plausibility_Nm"]

    def _restart_inputs(self) -> None:
        """Forget every stream's history (this tick's freshness stays: it is what arrived)."""
        ji = self._ji
        keep = (kernels.MOTOR_ZERO, kernels.FRESH, kernels.SG_FRESH)
        kept = ji[:, keep].copy()
        ji[:] = 0
        self._fs[kernels.FS_MAX_MISSING] = 0
        ji[:, keep] = kept
        for col in kernels.JI_NONE:
            ji[:, col] = -1
        self._fs[kernels.FS_REJECTED] = 0
        for mon in self.sens_mon + self.aux_mon:
            mon.reset()

    @property
    def state(self) -> State:
        return self.sm.state

    def t_s(self) -> float:
        return self.tick * self.dt

    def _encode(self, codec, values: dict) -> bytes:
        """codec.encode, never raising on a value: one outside its signal's DBC range goes at the bound, NaN
        as 0, each counted in values_saturated (as the compiled encoders do for telemetry and commands)."""
        try:
            return codec.encode(values)
        except protocol.SignalRangeError:
            fixed = dict(values)
            for sig in codec.signals:
                x = fixed.get(sig.name)
                if x is None:
                    continue
                y = 0.0 if x != x else min(max(x, sig.minimum), sig.maximum)
                if y != x:
                    fixed[sig.name] = y
                    self.counters["values_saturated"] += 1
            return codec.encode(fixed)

    def _msg(self, codec, data: bytes) -> can.Message:
        # on a CAN FD bus every controller frame goes as FD with bit-rate switch (same layouts): a
        # classic 8-byte frame takes 2.5x the bus time and would push the joints' sensor frames late
        return protocol.message(codec.frame_id, data, self.tick * self.dt, codec.is_fd or self.fd_bus)

    # ---- SYNC
    def sync_row(self, tick: int) -> np.ndarray:
        """The SYNC payload opening cycle `tick` (wire.pack from the DBC's layout), in sync_out[:sync_len]."""
        sl = self._sync
        kernels.pack_sync(tick, sl.li, sl.lf, sl.length, sl.protected, sl.crc_state, self._sync_phys, self.sync_out)
        return self.sync_out

    def sync(self, tick: int) -> can.Message:
        """The SYNC frame opening cycle `tick`."""
        data = self.sync_row(tick)[:self.sync_len].tobytes()
        return protocol.message(self.sync_codec.frame_id, data, tick * self.dt, self.fd_bus)

    # ---- 1. receive
    def _grow_rx(self, count: int) -> None:
        cap = max(count, 2 * self._rx_cap)
        self._rx_cap = cap
        self._rx_rows = np.zeros((cap, wire.ROW_COLS), dtype=np.int64)
        self._rx_data = np.zeros((cap, 64), dtype=np.uint8)
        self._rx_late = np.zeros(cap, dtype=np.uint8)
        self._meta = np.zeros(2 * cap, dtype=np.int64)
        self._blob = np.zeros(64 * cap, dtype=np.uint8)
        self._host_rows = np.zeros(cap, dtype=np.int64)

    def _rows_of_messages(self, rx_frames, late_frames) -> tuple[int, list[can.Message]]:
        """The messages as rows (late ones first); an error frame, or one longer than any CAN frame, gets
        no ID (counted foreign)."""
        msgs = [*late_frames, *rx_frames]
        count = len(msgs)
        if count > self._rx_cap:
            self._grow_rx(count)
        if not count:
            return 0, msgs
        ints, datas = [], []  # built as Python lists, then two array copies (a numpy write per field costs more)
        for m in msgs:
            d = m.data or b""
            n = len(d)
            if m.is_error_frame or n > 64:
                ints += _NO_FRAME
                datas.append(_NO_DATA)
                continue
            ints += (m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, m.error_state_indicator,
                     m.is_remote_frame, m.dlc, n, 0)
            datas.append(bytes(d).ljust(64, b"\0"))
        self._rx_rows[:count] = np.array(ints, dtype=np.int64).reshape(count, wire.ROW_COLS)
        self._rx_data[:count] = np.frombuffer(b"".join(datas), dtype=np.uint8).reshape(count, 64)
        late = self._rx_late
        late[:count] = 0
        if late_frames:
            late[:len(late_frames)] = 1
        return count, msgs

    def _receive(self, count: int, rows: np.ndarray, data: np.ndarray, late: np.ndarray,
                 msgs: list[can.Message] | None) -> None:
        """Sort the frames (kernels.front_rows: gather, then front): joint streams to the compiled front end, host requests to the
        queue, the rest counted as foreign (SYNC echoes, our own frames on a shared bus, other nodes)."""
        if count > self._rx_cap:
            self._grow_rx(count)
        bad_before = self._front_settings()
        kernels.front_rows(count, rows, data, late, *self._front_args())
        self._received(rows, data, msgs, bad_before)

    def _front_settings(self) -> int:
        """What kernels.front reads of this tick; returns the bad-frame count before it."""
        fs = self._fs
        fs[kernels.FS_INIT] = int(self.sm.state is State.INIT)
        fs[kernels.FS_SENSORS_VALID] = int(self.sensors_valid)
        fs[kernels.FS_TICK] = self.tick
        return int(fs[kernels.FS_FRAMES_BAD])

    def _front_args(self) -> tuple:
        """kernels.front_rows' arguments after the frames."""
        return (self._stream_of, self._meta, self._blob, self._host_rows, self._g, self._sens_li, self._sens_lf,
                self._aux_li, self._aux_lf, self._crc, self._mon, self._ji, self._jf, self._fs, self._ff, _FRONT_CODES,
                _E2E_CODES, self.q, self.dq, self.theta, self.dtheta, self._phys,
                self._q_meas, self._theta_meas, self._causes)

    def _received(self, rows: np.ndarray, data: np.ndarray, msgs: list[can.Message] | None, bad_before: int) -> None:
        """The receive's counts, and its host requests into the queue."""
        g, fs = self._g, self._fs
        _, _, n_host, rx, n_late, foreign = g.tolist()
        counters = self.counters
        counters["frames_rx"] += rx
        counters["frames_late"] += n_late
        counters["frames_foreign"] += foreign
        for i in self._host_rows[:n_host].tolist() if n_host else ():
            self.host_queue.append(msgs[i] if msgs is not None else protocol.message(
                int(rows[i, wire.ROW_FID]), bytes(data[i, :rows[i, wire.ROW_N]]), self.tick * self.dt,
                bool(rows[i, wire.ROW_FD])))
        counters["frames_bad"] += int(fs[kernels.FS_FRAMES_BAD]) - bad_before

    # ---- 2. fault checks
    def _check_faults(self) -> tuple[tuple[FaultCode, int] | None, list[tuple[FaultCode, int]]]:
        """Every fault check of this tick (joint_firmware/faults.py has the table; kernels.front runs the
        checks on the joints' streams and readings, the host heartbeat is checked here).

        Returns (the first condition that raises a fault now, every fault cause present now). A cause
        can outlast the condition that raised it (E2E streams that are still bad, a strain gauge that
        still disagrees, an encoder that jumped within the last ENCODER_QUIET_TICKS) and RESET is
        refused while any cause remains; each check runs every tick, in FAULT too, so the causes are
        known when a RESET arrives."""
        fs = self._fs
        raised = (FaultCode(int(fs[kernels.FS_RAISED])), int(fs[kernels.FS_RAISED_JOINT])) \
            if fs[kernels.FS_RAISED] else None
        k = int(fs[kernels.FS_N_CAUSES])
        causes = [(FaultCode(c), j) for c, j in self._causes[:k].tolist()] if k else []
        if self._heartbeat_lapsed():
            causes.append((FaultCode.HEARTBEAT_TIMEOUT, 0))
            raised = raised or (FaultCode.HEARTBEAT_TIMEOUT, 0)
        return raised, causes

    def _heartbeat_lapsed(self) -> bool:
        hb = self.pv["heartbeat_timeout_ms"]
        return bool(hb > 0 and self.host_supervised and self.sm.state in ENABLED_STATES
                    and (self.tick - self.last_heartbeat_tick) * self.dt * 1e3 > hb)

    def _enter_fault(self, code: FaultCode, joint: int) -> None:
        if self.sm.state is State.FAULT:
            return
        self.fault_code, self.fault_joint = code, joint
        self.host_supervised = self.pv["heartbeat_supervision"] == 1  # a host that timed out is gone; a live one
        # says so with its next heartbeat
        self._event(EventKind.FAULT, joint, 0, int(code))
        self._fire(Event.FAULT)

    # ---- state entry actions
    def _on_enter(self, old: State, new: State) -> None:
        self._event(EventKind.STATE_CHANGE)
        if new not in (State.OPERATIONAL, State.CONTACT):
            self.pending_target = None  # targets belong to a MOVE of the operational arm
            self.driven_since_tick = None  # and so does a press to escalate
            self._press = None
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
                self.observer.reset(self.q, self.dq, self.tau_J)
            self.brake_in_hold = False
        elif new is State.REACTION:
            self.reaction_start_tick = self.tick
            self._retract = None  # planned once the episode's identification is there
            self.q_ref = self.q.copy()
            self.traj.stop_at(self.q_ref)
        elif new is State.HOLD:
            self.hold_q = self.q.copy()
            self.q_ref = self.hold_q.copy()
            self.brake_in_hold = self.strategy == Strategy.STOP
            self.quiet_since_tick = None
        elif new is State.DISABLED or new is State.FAULT:
            self._id_phase = ID_IDLE  # an identification under way is dropped: its data is not to be trusted
            self.traj.stop_at(self.q)
            self.tau_cmd = np.zeros(self.n)
            if new is State.DISABLED:
                # disabling ends the collision episode: the next enable starts armed (a latch kept across
                # DISABLE -> ENABLE would disarm every later reaction)
                self._clear_collision()
        elif new is State.INIT:
            self._restart_sensing()

    def _restart_sensing(self) -> None:
        self._restart_inputs()
        self.sensors_valid = False
        self.observer.initialized = False
        self.detector.reset()
        self._clear_collision()
        self.fault_code, self.fault_joint = FaultCode.NONE, 0

    def _clear_collision(self) -> None:
        self.collision_latched_mask = 0
        self.collision_joint = 0
        self.isolated_link = 0
        if self._id_phase == ID_DONE:
            self._id_phase = ID_IDLE  # the episode is over: the next one is identified again

    # ---- identification: which link, where, how hard (kernels.identify_link)
    def _identify_start(self) -> None:
        """An episode's first contact or collision: collect the residual over ident_window_ms."""
        if self._id_phase != ID_IDLE or self.pv["ident_window_ms"] <= 0 or self._id_pts.shape[0] == 0:
            return
        self._id_phase = ID_WINDOW
        self._press = None  # a new episode's identification replaces the last one's point
        self._id_end_tick = self.tick + max(1, int(round(self.pv["ident_window_ms"] * 1e-3 / self.dt)))
        self._id_dq[:] = self.dq  # the rates the contact began with (the reaction changes them next)
        self._id_sample()

    def _id_sample(self) -> None:
        """This tick's residual is the one to fit: it, its pose, and the residuals before it (the observer's
        history, oldest first)."""
        self._id_r[:] = self.r
        self._id_q[:] = self.q
        self._id_r_tick = self.tick
        hist = self.observer.st[kernels.ST_HIST:kernels.ST_HIST + kernels.HIST_TICKS]
        self._id_rs[:kernels.RS_BEFORE] = hist[::-1]
        self._id_rs[kernels.RS_BEFORE] = self.r
        self._id_rows = kernels.RS_BEFORE + 1

    def _identify_tick(self) -> None:
        """Keep the window's residual of largest norm (and the pose it came with); after the window, fit one
        link a tick (bounded work: that link's surface points), then publish. Each tick's residual after the
        sample's is kept too, up to RS_AFTER of them (a tick without sensing ends that: the ticks must follow
        each other)."""
        if self._id_phase == ID_WINDOW and float(self.r @ self.r) > float(self._id_r @ self._id_r):
            self._id_sample()
        elif self._id_rows < kernels.RS_ROWS and self.tick == self._id_r_tick + self._id_rows - kernels.RS_BEFORE:
            self._id_rs[self._id_rows] = self.r
            self._id_rows += 1
        if self._id_phase == ID_WINDOW:
            if self.tick >= self._id_end_tick:
                self._id_phase, self._id_link = ID_SEARCH, 0
        elif self._id_phase == ID_SEARCH:
            k, fm, st = self._id_link, self.observer.flat, self._id_start
            kernels.identify_link(fm.mi, fm.mf, self._id_q, self._id_dq, self._id_r, k, self._id_pts, self._id_nrm, int(st[k]),
                                  int(st[k + 1]), self.pv["ident_mu"], self._id_lam(), *self._id_work.arrays[:3], self._id_J,
                                  self._id_best[k])
            self._id_link = k + 1
            if self._id_link == self.n:
                self._identified()

    def _id_lam(self) -> float:
        """identify_link's prior, (sigma_r / sigma_F)^2 in m^2: ident_tol_Nm against ident_force_prior_N."""
        f = self.pv["ident_force_prior_N"]
        return (self.pv["ident_tol_Nm"] / f) ** 2 if f > 0.0 else 0.0

    def _identified(self) -> None:
        """The links whose best fit explains r to within the tolerance are the candidates; the most likely is
        the one that explains it best among them. Sent as TELEM_CONTACT and TELEM_CONTACT_FORCE."""
        best = self._id_best
        misfit = best[:, kernels.ID_MISFIT]
        tol = max(self.pv["ident_tol_Nm"], self.pv["ident_tol_fraction"] * float(np.linalg.norm(self._id_r)))
        cand = [k for k in range(self.n) if misfit[k] <= tol]
        k = min(cand or range(self.n), key=lambda i: misfit[i])
        row = int(best[k, kernels.ID_POINT])
        force = best[k, kernels.ID_FX:kernels.ID_FZ + 1].copy()
        point = self._id_pts[row].copy() if row >= 0 else np.zeros(3)
        mask = sum(1 << c for c in cand)
        link = k + 1 if row >= 0 else 0  # 0: no surface point of any link could have met the body
        norm = float(np.linalg.norm(force))
        direction = force / norm if link and 0.0 < norm < math.inf else None
        # the fit's force is that of the lagged residual (K_O's 10 ms: a short impact's force has halved by the
        # residual's peak); it is scaled by what the lag hid along its direction (kernels.contact_force: the
        # lag-free force over the lagged one, each along the direction at the point, whose lever's size
        # cancels), and placed at the instant the lag-free estimate describes. Not scaled (the fit's own, at its
        # sample): a fit that explains r on no link (no candidate: its lever says nothing), a point that moves
        # no joint, a sample whose force along the direction does not push
        self._id_force_tick = self._id_r_tick
        if direction is not None and cand:
            fm, out = self.observer.flat, self._id_force
            gamma = 1.0 - np.exp(-self.observer.k * self.dt)
            kernels.contact_force(fm.mi, fm.mf, self._id_q, self._id_rs, self._id_rows, gamma, k, point, direction,
                                  *self._id_work.arrays[:3], self._id_J, out)
            if out[1] >= 0.0 and out[0] > 0.0 and out[2] > 0.0:
                force = force * (out[0] / out[2])
                self._id_force_tick = self._id_r_tick + int(out[1]) - kernels.RS_BEFORE - kernels.FORCE_LAG_TICKS
        # into the frames' ranges (a force fitted near a joint axis can be large; nothing here may raise)
        point = np.clip(np.nan_to_num(point), -3.2768, 3.2766)
        force = np.clip(np.nan_to_num(force), -3276.8, 3276.7)
        self.identification = {
            "tick": self.tick, "r_tick": self._id_r_tick, "link": link, "point_m": point.tolist(), "force_N": force.tolist(),
            "force_norm_N": float(np.linalg.norm(force)), "misfit_Nm": float(misfit[k]),
            "force_tick": self._id_force_tick, "candidates": [c + 1 for c in cand]}
        self._id_frames = (link, mask, point, force, float(np.clip(np.nan_to_num(misfit[k], nan=655.35), 0.0, 655.35)))
        # a press at the point is looked for only where a point force explains r (some link within the
        # tolerance): a torque no point on the arm explains (a joint's own, the fit's 232 N at a 3 cm lever
        # measured) would turn the residual's noise into tens of newtons there
        self._press = (k, point, direction) if direction is not None and cand else None
        self._id_phase = ID_DONE
        self.events.append((self.tick, "identified", link, mask))
        self.event_tx.extend(self._contact_frames(repeat=False))

    def _contact_frames(self, repeat: bool) -> list[can.Message]:
        """TELEM_CONTACT and TELEM_CONTACT_FORCE of the episode's identification."""
        link, mask, point, force, misfit = self._id_frames
        return [self._msg(self.telem_contact, self._encode(self.telem_contact, {
                    "LINK": link, "CANDIDATES": mask, "POINT_X": point[0], "POINT_Y": point[1], "POINT_Z": point[2],
                    "AGE": min(127, max(0, self.tick - self._id_force_tick)), "REPEAT": int(repeat)})),
                self._msg(self.telem_contact_force, self._encode(self.telem_contact_force, {
                    "FORCE_X": force[0], "FORCE_Y": force[1], "FORCE_Z": force[2], "MISFIT": misfit}))]

    # ---- the tick
    def step(self, rx_frames, tick: int, late_frames=()) -> list[can.Message]:
        """One control tick. late_frames: sensor frames the receive window refused for this tick
        (they arrived after the deadline): E2E-checked, so the alive counter stays in step, but their
        data is not used and the joint counts as missing."""
        self.tick = tick
        count, msgs = self._rows_of_messages(rx_frames, late_frames)
        self._run_tick(count, self._rx_rows, self._rx_data, self._rx_late, msgs)
        return self.tx_messages()

    def step_rows(self, count: int, rows: np.ndarray, data: np.ndarray, late: np.ndarray, tick: int) -> None:
        """`step` on frames given as rows (int64 rows of wire.ROW_* columns, uint8 payload rows, late flags,
        the first `count` of each: a bus that keeps its frames in arrays); what it sends is left in tx_count,
        tx_ids, tx_len, tx_fd and tx_data."""
        self.tick = tick
        self._run_tick(count, rows, data, late, None)

    def _run_tick(self, count: int, rows: np.ndarray, data: np.ndarray, late: np.ndarray,
                  msgs: list[can.Message] | None) -> None:
        """The receive and the tick: in one compiled call when nothing is going on (kernels.quiet_tick),
        else, or from where that call stopped, step by step."""
        quiet = self.quiet_kind()
        if quiet:
            self._quiet_tick(count, rows, data, late, msgs, quiet == QUIET_HOLD)
        else:
            self._receive(count, rows, data, late, msgs)
            self._tick()

    def _quiet(self) -> int:
        """Whether kernels.quiet_tick covers exactly this tick: QUIET_MOVE for an enabled arm with its
        estimator and observer running on which nothing is going on (no contact, collision or isolation
        episode open, no reset pending, no heartbeat about to lapse, no speed limiter or Cartesian threshold
        to apply); QUIET_HOLD for the arm in HOLD with nothing going on (the episode that led there stays
        latched: in HOLD the detection only reports contacts, which leave the quiet path, and auto-recovery's
        timer is left to the Python side); else QUIET_NO."""
        st, pv = self.sm.state, self.pv
        if not (self.sensors_valid and self.observer.initialized and self.pending_reset is None
                and not self.host_queue and not self.event_tx and not self.contact_flag
                and self._id_phase != ID_WINDOW and self._id_phase != ID_SEARCH
                and self.driven_since_tick is None
                and not (pv["cart_contact_force_N"] or pv["cart_collision_force_N"]
                         or pv["cart_contact_moment_Nm"] or pv["cart_collision_moment_Nm"])
                and not self._heartbeat_lapsed()):
            return QUIET_NO
        if st is State.HOLD:
            return QUIET_NO if pv["auto_recovery"] else QUIET_HOLD
        if ((st is State.OPERATIONAL or st is State.CONTACT) and not self.collision_latched_mask
                and not self.collision_joint and not self.isolated_link and self.pfl_scale == 1.0
                and not pv["pfl_region"]):
            return QUIET_MOVE
        return QUIET_NO

    def quiet_kind(self) -> int:
        """Which quiet tick (QUIET_MOVE, QUIET_HOLD) kernels.quiet_tick covers this tick, QUIET_NO for none
        (or with the quiet path off)."""
        return self._quiet() if self.quiet_path else QUIET_NO

    def _quiet_tick(self, count: int, rows: np.ndarray, data: np.ndarray, late: np.ndarray,
                    msgs: list[can.Message] | None, hold: bool = False) -> None:
        if count > self._rx_cap:
            self._grow_rx(count)
        bad_before, varying, out = self.quiet_varying(hold)
        telem = self.quiet_telemetry() == TEL_KERNEL
        stage = kernels.quiet_tick(count, rows, data, late, *varying, out, telem, self.quiet_bag)
        self.quiet_done(stage, rows, data, msgs, bad_before, hold, (out[0], out[1], out[4]), telem)

    def quiet_fixed(self) -> dict:
        """kernels.quiet_tick's fixed arrays and scalars by their quietbag.FIELDS names, read from the core
        now (the bag is made of them once: none is ever replaced)."""
        ob, fm, est, det = self.observer, self.observer.flat, self.estimator, self.detector
        ts, tl, sy = self._tstate, self._tel, self._sync
        work, ctl = ob.work.arrays, self._ctl_work.arrays
        return dict(
            stream_of=self._stream_of, g=self._g, sens_li=self._sens_li, sens_lf=self._sens_lf, aux_li=self._aux_li,
            aux_lf=self._aux_lf, crc=self._crc, mon=self._mon, ji=self._ji, jf=self._jf, fs=self._fs, ff=self._ff,
            codes=_FRONT_CODES, e2e_codes=_E2E_CODES, q=self.q, dq=self.dq, theta=self.theta, dtheta=self.dtheta,
            phys=self._phys, q_meas=self._q_meas, theta_meas=self._theta_meas, causes=self._causes, F=est.F,
            Kss=est.K, x=est.x, z=self._z, pred=self._pred, stiffness=self.K, damping=self.D, est=self._est,
            mi=fm.mi, mf=fm.mf, grav=fm.grav, fric=ob.fric, dt_s=ob.dt, fr=work[0], vec=work[1], mat=work[2],
            M=ob.M, obs_st=ob.st, ctq=ob.ctq, det=det.counters, det_out=det.out, tr=self.traj.tr, cfr=ctl[0],
            cvec=ctl[1], cmat=ctl[2], cg=self._ctl_g, alive=self._cmd_alive, fd=self.fd_bus, li=self._cmd_li,
            lf=self._cmd_lf, length=self._cmd_len, ccrc=self._cmd_crc, cphys=self._cmd_phys, cout=self._cmd_out,
            ids=self._cmd_ids, tx_ids=self.tx_ids, tx_len=self.tx_len, tx_fd=self.tx_fd, tx_data=self.tx_data,
            flags=self._cmd_flags, ts_li=ts.li, ts_lf=ts.lf, ts_length=ts.length, ts_protected=ts.protected,
            ts_crc=ts.crc_state, ts_phys=self._tstate_phys, ts_out=self._tstate_out, ts_ids=self._tstate_ids,
            tl_li=tl.li, tl_lf=tl.lf, tl_length=tl.length, tl_protected=tl.protected, tl_crc=self._tel_crc,
            tl_phys=self._tel_phys, tl_out=self._tel_out, tl_ids=self._tel_ids, sy_li=sy.li, sy_lf=sy.lf,
            sy_length=sy.length, sy_protected=sy.protected, sy_crc=sy.crc_state, sy_phys=self._sync_phys,
            sy_out=self.sync_out)

    @property
    def quiet_bag(self):
        """kernels.quiet_tick's fixed arrays in one quietbag.QuietBag (made at the first quiet tick)."""
        if self._qbag is None:
            self._qbag = quietbag.make(self.quiet_fixed())
        return self._qbag

    def quiet_telemetry(self) -> int:
        """Whether this quiet tick's telemetry is none (TEL_NONE), packed inside kernels.quiet_tick
        (TEL_KERNEL: TELEM_STATE's values written here, but the acceleration phase, which the tick's control
        sets), or left to the Python side (TEL_PYTHON: an identified contact's frames repeat with it, in HOLD
        after a collision)."""
        if not self.telemetry_tick():
            return TEL_NONE
        if self._contact_repeats():
            return TEL_PYTHON
        self._state_values(0)
        return TEL_KERNEL

    def quiet_varying(self, hold: bool) -> tuple[int, tuple, np.ndarray]:
        """The arguments of kernels.quiet_tick that change from tick to tick or may (a parameter write, a new
        move, a HOLD, the receive buffers' growth), in their order there, before its output rows and its bag
        of the others (quiet_bag; hil_sim's lockstep_tick takes them beside its bag, which holds that one):
        (the bad-frame count before the tick, those arguments, the tick's five fresh output rows q_ref,
        dq_ref, ddq_ref, target, tau)."""
        pv, tr = self.pv, self.traj
        bad_before = self._front_settings()
        c_thr, x_thr = self._thresholds()
        out = np.empty((5, self.n))  # fresh each tick: the core keeps q_ref, dq_ref, tau_cmd
        return bad_before, (
            self._meta, self._blob, self._host_rows, self._sg_a, pv["sg_fusion_max_Nm"], self.observer.k,
            int(pv["sensor_timeout_cycles"]), c_thr, x_thr, int(pv["debounce_samples"]), float(pv["isolation_fraction"]),
            tr.q0, tr.q1, hold, self.hold_q, hold and self.brake_in_hold, self._pj("kp_Nm_rad"), self._pj("kd_Nms_rad"),
            self.tau_cmd, self._pj("tau_max_Nm"), self._pj("dtau_max_Nm_s"), self.brake_release_pending), out

    @property
    def rx_cap(self) -> int:
        """How many received frames the receive buffers hold (quiet_args)."""
        return self._rx_cap

    def quiet_done(self, stage: int, rows: np.ndarray, data: np.ndarray, msgs: list[can.Message] | None,
                   bad_before: int, hold: bool, outs: tuple, telem: bool) -> None:
        """The tick after kernels.quiet_tick returned stage: the receive's counts, then from where it stopped
        (the Python side), or what _tick does around those kernels on a quiet tick; the telemetry unless the
        kernel packed it (telem)."""
        self._received(rows, data, msgs, bad_before)
        if stage != kernels.QT_DONE:  # the Python side goes on from where it stopped
            self._tick(sensed=stage >= kernels.QT_SENSED, detected=stage == kernels.QT_DETECTED)
            return
        q_ref, dq_ref, tau = outs
        fl = self._cmd_flags
        self.module_reset = False
        _, self.causes = self._check_faults()
        self._sensed(self._q_meas.copy(), self._theta_meas.copy())
        self.det = NO_DETECTION
        if hold:  # as _control in HOLD: q_ref stays the reaction's, nothing accelerates
            self.accelerating = False
            if not self.brake_in_hold:
                self.brake_release_pending = bool(fl[0])
        else:
            self.pfl_scale = 1.0
            self.q_ref, self.dq_ref, self.accelerating = q_ref, dq_ref, bool(fl[3])
            self.brake_release_pending = bool(fl[0])
        saturated = int(fl[1]) + (int(fl[4]) if telem else 0)
        if saturated:
            self.counters["values_saturated"] += saturated
        self.tau_cmd = tau
        self.tx_count = int(fl[2])
        if self.telemetry_tick() and not telem:
            self._telemetry()

    def telemetry_tick(self) -> bool:
        """Whether this tick sends the telemetry (every telemetry_period_ticks)."""
        return self.tick % int(self.pv["telemetry_period_ticks"]) == 0

    def tx_messages(self) -> list[can.Message]:
        """This tick's frames as python-can messages (on an FD bus each goes as FD with bit-rate switch)."""
        c = self.tx_count
        t, data, message = self.tick * self.dt, self.tx_data, protocol.message
        return [message(fid, data[i, :n].tobytes(), t, fd != 0) for i, (fid, n, fd) in
                enumerate(zip(self.tx_ids[:c].tolist(), self.tx_len[:c].tolist(), self.tx_fd[:c].tolist()))]

    def _tx(self, msgs) -> None:
        """Frames made by the codecs (responses, events, the state telemetry) into the tick's rows."""
        for m in msgs:
            i = self.tx_count
            d = m.data
            self.tx_ids[i], self.tx_len[i], self.tx_fd[i] = m.arbitration_id, len(d), m.is_fd
            self.tx_data[i, :len(d)] = np.frombuffer(bytes(d), dtype=np.uint8)
            self.tx_count = i + 1

    def _tx_block(self, ids: np.ndarray, rows: np.ndarray, fd: bool) -> None:
        """Frames packed by a kernel (one row each) into the tick's rows."""
        self.tx_count = wire.put_rows(self.tx_ids, self.tx_len, self.tx_fd, self.tx_data, self.tx_count, ids, rows,
                                      1 if fd else 0)

    def _tick(self, sensed: bool = False, detected: bool = False) -> None:
        """The tick after the receive, its frames into tx_*; sensed: kernels.quiet_tick has sensed already,
        detected: and detected (det.out holds what it found)."""
        self.tx_count = 0
        q_meas = theta_meas = None
        if self._fs[kernels.FS_MEASURED]:
            q_meas, theta_meas = self._q_meas.copy(), self._theta_meas.copy()
        # 2. fault checks first
        self.module_reset = False
        fault, self.causes = self._check_faults()
        if fault:
            self._enter_fault(*fault)
        if self.pending_reset is not None:
            self._tx(self._resolve_reset())
        # 3. host requests
        for msg in self.host_queue:
            resp = self._host(msg)
            if resp is not None:
                self._tx((resp,))
        self.host_queue.clear()
        # 4. sensing, estimation, observer
        if q_meas is not None:
            if sensed:
                self._sensed(q_meas, theta_meas)
            else:
                self._sense(q_meas, theta_meas)
        # 5. detection and state machine; none in FAULT (the data that caused the fault is not to be
        # trusted, and a timed-out joint's extrapolated angles leak through the coupled model into
        # every residual)
        if (self.sensors_valid and self.sm.state is not State.FAULT
                and self._fs[kernels.FS_MAX_MISSING] < int(self.pv["sensor_timeout_cycles"])):
            self._detect(detected)
            if self._id_phase == ID_WINDOW or self._id_phase == ID_SEARCH:
                self._identify_tick()
        if self.sm.state is State.INIT and self.sensors_valid and not self.causes:
            self._fire(Event.SENSORS_READY)
        self._timers()
        # 6./7. control and commands
        self._control()
        if self.event_tx:
            self._tx(self.event_tx)
            self.event_tx = []
        if self.telemetry_tick():
            self._telemetry()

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

    def _sense(self, q_meas: np.ndarray, theta_meas: np.ndarray) -> None:
        """Kalman velocities, tau_J and the momentum observer (kernels.sense)."""
        ob, fm, est = self.observer, self.observer.flat, self.estimator
        kernels.sense(not self.sensors_valid, not ob.initialized, est.F, est.K, est.x, self._z, self._pred, q_meas,
                      theta_meas, self._ji, self._jf, self._sg_a, self.pv["sg_fusion_max_Nm"], self.K, self.D,
                      self._est, fm.mi, fm.mf, fm.grav, ob.k, ob.fric, ob.dt, *ob.work.arrays[:3], ob.M, ob.st, ob.ctq)
        self._sensed(q_meas, theta_meas)

    def _sensed(self, q_meas: np.ndarray, theta_meas: np.ndarray) -> None:
        """After kernels.sense: the estimates and the residual are this tick's."""
        self.sensors_valid = self.observer.initialized = True
        self.q_meas, self.theta_meas = q_meas, theta_meas
        self.r = self.observer.st[kernels.ST_R].copy()

    def _thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.accelerating:
            return self._pj("contact_accel_Nm"), self._pj("collision_accel_Nm")
        return self._pj("contact_nominal_Nm"), self._pj("collision_nominal_Nm")

    def _detect(self, detected: bool = False) -> None:
        """detected: kernels.quiet_tick ran the detection already (det.out)."""
        c_thr, x_thr = self._thresholds()
        det = self.detector.last() if detected else self.detector.step(
            self.r, c_thr, x_thr, int(self.pv["debounce_samples"]), self.pv["isolation_fraction"])
        det = self._cartesian(det, x_thr)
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
                self._identify_start()
            # every tick the collision lasts: a strategy chosen while it lasts (NONE -> REFLEX) still reacts
            self._fire(Event.COLLISION)
        if det.contact_mask and not self.contact_flag:
            self.contact_flag = True
            j = int(np.argmax(np.abs(self.r) / c_thr)) + 1
            self.contact_since_tick, self.contact_joint = self.tick, j
            self._event(EventKind.CONTACT, j, self.isolated_link)
            self._identify_start()
            self._fire(Event.CONTACT_ON)
        elif not det.contact_mask and self.contact_flag:
            self.contact_flag = False
            self._fire(Event.CONTACT_OFF)
        self._escalate()

    def _cartesian(self, det, x_thr: np.ndarray):
        """The joint detection and the Cartesian thresholds on the flange wrench estimated from r (compiled,
        kernels.flange_wrench), debounced as the joints are: a Cartesian collision or contact sets the bit
        of the joint whose residual is largest against its collision threshold."""
        pv = self.pv
        fc, fx, mc, mx = (pv["cart_contact_force_N"], pv["cart_collision_force_N"], pv["cart_contact_moment_Nm"],
                          pv["cart_collision_moment_Nm"])
        if not (fc or fx or mc or mx):
            return det
        fm = self.observer.flat
        w = self.wrench
        kernels.flange_wrench(fm.mi, fm.mf, self.q, self.r, *self._cart_work.arrays[:3], self._cart_J, self._cart_A, w)
        debounce = int(pv["debounce_samples"])
        up_x = (fx > 0 and w[6] > fx) or (mx > 0 and w[7] > mx)
        up_c = (fc > 0 and w[6] > fc) or (mc > 0 and w[7] > mc)
        self._cart_up_x = self._cart_up_x + 1 if up_x else 0
        self._cart_up_c, self._cart_down_c = (self._cart_up_c + 1, 0) if up_c else (0, self._cart_down_c + 1)
        self.cart_contact = (self.cart_contact or self._cart_up_c >= debounce) and self._cart_down_c < debounce
        x = self._cart_up_x >= debounce
        if not (x or self.cart_contact):
            return det
        j = int(np.argmax(np.abs(self.r) / x_thr))
        if x and not det.collision_mask:
            det = Detection(det.contact_mask | 1 << j, 1 << j, det.isolated_link, j + 1)
        if self.cart_contact and not det.contact_mask:
            det = Detection(1 << j, det.collision_mask, det.isolated_link, det.first_collision_joint)
        return det

    def _escalate(self) -> None:
        """A contact that a move drove the arm into, and that persists, is a collision: a slow impact on a
        proximal link may never pass a collision threshold, and the arm would press on (measured: a hand
        pushed with 30 N to the end of the run). The episode is counted from the first tick a move drove
        the arm while a contact was seen, and it survives the move's end and the deceleration's raised
        thresholds (a press above the constant-velocity contact thresholds before, during and after the
        deceleration is one press), until every residual has stayed below those thresholds, and no press
        has shown at the episode's identified point (_pressed_at_point), for contact_escalation_s. A contact
        while the arm stands still (someone leaning on it) is never driven: it stays a contact."""
        esc = self.pv["contact_escalation_s"]
        pressing = self.contact_flag
        if self.contact_flag:
            self.contact_seen_tick = self.tick
            if (self.driven_since_tick is None and self.traj.active
                    and float(np.max(np.abs(self.dq_ref))) > MOVING_RAD_S):
                self.driven_since_tick = self.tick
        elif self.driven_since_tick is not None:
            pressing = self._pressed_at_point()
            if pressing or np.any(np.abs(self.r) > self._pj("contact_nominal_Nm")):
                self.contact_seen_tick = self.tick  # still pressing, under the raised (accelerating) thresholds
            elif (self.tick - self.contact_seen_tick) * self.dt >= esc:
                self.driven_since_tick = None  # the episode is over: quiet for as long as it may last
                self._press = None
        if (self.driven_since_tick is None or not pressing or esc <= 0
                or self.sm.state not in (State.CONTACT, State.OPERATIONAL) or self.collision_latched_mask):
            return  # the common case, every tick: nothing to escalate
        if (self.tick - self.driven_since_tick) * self.dt >= esc:
            self.driven_since_tick = None
            self._press = None
            self.counters["contact_escalations"] += 1
            self.collision_latched_mask = 1 << (self.contact_joint - 1)
            self.collision_joint = self.contact_joint
            self._event(EventKind.COLLISION, self.contact_joint, self.isolated_link)
            self._fire(Event.COLLISION)

    def _pressed_at_point(self) -> bool:
        """Whether the residual still shows a press at the episode's identified point, along its identified
        force, above contact_point_force_N (kernels.point_force_along, on the firmware's model at this pose):
        a slow press on a proximal link stays under every joint threshold (the elbow's 10 to 13 N gives about
        1.3 Nm on joint 1 against its 3.5 Nm threshold), while the force it implies at the point it was identified at
        stands above what the motion alone gives there (docs/FIRMWARE.md)."""
        thr = self.pv["contact_point_force_N"]
        if self._press is None or thr <= 0.0:
            return False
        body, point, direction = self._press
        fm = self.observer.flat
        self.press_force_N = kernels.point_force_along(fm.mi, fm.mf, self.q, self.r, body, point, direction,
                                                       *self._id_work.arrays[:3], self._id_J)
        return self.press_force_N > thr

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
        fm, out = self.observer.flat, np.empty(self.n)  # pd_gravity writes every entry
        kernels.pd_gravity(fm.mi, fm.mf, fm.grav, np.ascontiguousarray(q_ref, dtype=float),
                           np.ascontiguousarray(dq_ref, dtype=float), self.theta, self.dtheta, self.K,
                           self._pj("kp_Nm_rad"), self._pj("kd_Nms_rad"), *self._ctl_work.arrays[:3],
                           self._ctl_g, out)
        return out

    def _pfl_scale(self, q_ref: np.ndarray, dq_ref: np.ndarray) -> float:
        """The largest time scale (at most 1) at which every link frame origin, moving along the profile at
        (q_ref, dq_ref), stays at or under ISO/TS 15066's permissible speed for the protected region and
        the robot's effective mass at that point along its motion (compiled: kernels.pfl_scale)."""
        region = REGIONS[P.lookup("pfl_region").choices[int(self.pv["pfl_region"])].lower()]
        fm = self.observer.flat
        fr, vec, mat, _ = self._pfl_work.arrays
        return kernels.pfl_scale(fm.mi, fm.mf, np.ascontiguousarray(q_ref, dtype=float),
                                 np.ascontiguousarray(dq_ref, dtype=float), fr, vec, mat, self._pfl_M, self._pfl_L,
                                 self._pfl_J, self._pfl_y, region.force_transient_N, region.stiffness_N_m,
                                 region.mass_kg)

    def _control(self) -> None:
        st = self.sm.state
        n = self.n
        enable, brake = False, True
        target = np.zeros(n)
        self.accelerating = False
        if self.sensors_valid and st in ENABLED_STATES:
            enable, brake = True, False
            if st in (State.OPERATIONAL, State.CONTACT):
                # power and force limiting: the move's clock runs at pfl_scale (<= 1) of real time
                q_ref, dq_ref, _, acc = self.traj.sample(self.dt * self.pfl_scale)
                if self.traj.active and self.pv["pfl_region"]:
                    self.pfl_scale = self._pfl_scale(q_ref, dq_ref)
                    dq_ref = dq_ref * self.pfl_scale  # the speed the slowed clock gives
                else:
                    self.pfl_scale = 1.0
                self.q_ref, self.dq_ref, self.accelerating = q_ref, dq_ref, acc
                target = self._pd(q_ref, dq_ref)
            elif st is State.REACTION:
                target = self._reaction()
            elif st is State.HOLD:
                target = self._pd(self.hold_q, np.zeros(n))
                brake = self.brake_in_hold
        # limits, command frames and their rows in one call (kernels.command_tick); the brake holds while a
        # release waits for the rate-limited torque to build up to the holding torque
        tau, fl = np.empty(n), self._cmd_flags
        self.tx_count = kernels.command_tick(
            np.ascontiguousarray(target, dtype=float), int(enable), int(brake), int(self.module_reset), self.tau_cmd,
            self._pj("tau_max_Nm"), self._pj("dtau_max_Nm_s"), self.dt, st is not State.REACTION,
            self.brake_release_pending, tau, self._cmd_alive, self.fd_bus, self._cmd_li, self._cmd_lf, self._cmd_len,
            self._cmd_crc, self._cmd_phys, self._cmd_out, self._cmd_ids, self.tx_ids, self.tx_len, self.tx_fd,
            self.tx_data, self.tx_count, fl)
        if enable and not brake:
            self.brake_release_pending = bool(fl[0])
        if fl[1]:
            self.counters["values_saturated"] += 1
        self.tau_cmd = tau

    def _reaction(self) -> np.ndarray:
        s = self.strategy
        n = self.n
        if s == Strategy.STOP:
            return self._pd(self.q_ref, np.zeros(n))
        if s == Strategy.ZERO_G:
            return self._gravity(self.q).copy()
        if s == Strategy.REFLEX:
            return self._gravity(self.q) + self.pv["k_reflex"] * self.r
        if s == Strategy.RETRACT:
            if self._retract is None and self._id_phase == ID_DONE and self.identification is not None:
                self._retract = self._retract_plan()
            if self._retract is None:  # the identification is not done yet: yield to the force meanwhile
                return self._gravity(self.q) + self.pv["k_reflex"] * self.r
            t0, q0, q1, duration = self._retract
            x = min(1.0, (self.tick - t0) * self.dt / duration)
            s5 = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)  # minimum jerk, rest to rest
            v5 = 30.0 * x * x * (1.0 - x) ** 2 / duration if x < 1.0 else 0.0
            self.q_ref = q0 + (q1 - q0) * s5
            return self._pd(self.q_ref, (q1 - q0) * v5)
        if s == Strategy.ADMITTANCE:
            self.q_ref = np.minimum(np.maximum(self.q_ref + self.pv["k_admittance_rad_Nms"] * self.r * self.dt,
                                               self.q_min), self.q_max)
            return self._pd(self.q_ref, self.pv["k_admittance_rad_Nms"] * self.r)
        return self._pd(self.q_ref, np.zeros(n))  # NONE never reacts; kept total for safety

    def _retract_plan(self) -> tuple[int, np.ndarray, np.ndarray, float] | None:
        """The retraction of the identified contact point: retract_m along the identified force (it pushes
        the link away from the body), in joint space by damped least squares on the point's Jacobian at the
        present pose, within the joint limits; (start tick, q0, q1, duration) or None with nothing to go by."""
        ident = self.identification
        f = np.asarray(ident["force_N"], float)
        norm = float(np.linalg.norm(f))
        if norm < 1e-6 or self.pv["retract_m"] <= 0:
            return None
        fm, (fr, vec, mat, _) = self.observer.flat, self._id_work.arrays
        body = ident["link"] - 1
        q0 = self.q.copy()
        rbd.placements(fm.mi, fm.mf, q0, fr, vec, mat)
        R, o = fr[body, :9].reshape(3, 3), fr[body, 9:12]
        p = o + R @ np.asarray(ident["point_m"], float)
        J = np.zeros((3, self.n))
        rbd.point_jacobian(fm.mi, vec, body, float(p[0]), float(p[1]), float(p[2]), J)
        dx = self.pv["retract_m"] * f / norm
        lam2 = 1e-4 * float(np.trace(J @ J.T)) + 1e-12  # damped: a point near a singular pose moves less, safely
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(3), dx)
        q1 = np.minimum(np.maximum(q0 + dq, self.q_min), self.q_max)
        return self.tick, q0, q1, max(0.05, self.pv["retract_m"] / RETRACT_SPEED_M_S)

    def _encode_commands(self, tau: np.ndarray, enable: bool, brake: bool) -> None:
        if kernels.encode_commands(np.ascontiguousarray(tau, dtype=float), int(enable), int(brake),
                                   int(self.module_reset), self._cmd_alive, self.fd_bus, self._cmd_li,
                                   self._cmd_lf, self._cmd_len, self._cmd_crc, self._cmd_phys, self._cmd_out):
            self.counters["values_saturated"] += 1
        # on a CAN FD bus every controller frame goes as FD with bit-rate switch (same layouts)
        self._tx_block(self._cmd_ids, self._cmd_out, self.fd_bus)

    def shutdown_frames(self) -> list[can.Message]:
        """Commands that leave every joint disabled and braked, whatever state the core is in."""
        self.tx_count = 0
        self._encode_commands(np.zeros(self.n), False, True)
        return self.tx_messages()

    # ---- 7. telemetry
    def _state_values(self, contact_mask: int) -> None:
        """TELEM_STATE's values of this tick into its phys row."""
        self._tstate_phys[:] = (int(self.sm.state), int(self.fault_code), self.fault_joint, self.collision_joint,
                                contact_mask, int(self.accelerating), self.collision_latched_mask, int(self.strategy),
                                self.isolated_link, self.tick & 0xFFFF)

    def _contact_repeats(self) -> bool:
        """Whether the telemetry repeats the identified contact's frames (for a host that listens from now on)."""
        return self._id_phase == ID_DONE and bool(self.collision_latched_mask or self.contact_flag
                                                  or self.sm.state in (State.REACTION, State.HOLD))

    def _telemetry(self) -> None:
        """The state and joint telemetry (kernels.telemetry_frames, as the quiet tick packs it) into the tick's
        rows; the identified contact's frames again after them while its episode lasts."""
        self._state_values(self.det.contact_mask)
        ts, tl = self._tstate, self._tel
        self.tx_count = kernels.telemetry_frames(
            ts.li, ts.lf, ts.length, ts.protected, ts.crc_state, self._tstate_phys, self._tstate_out,
            self._tstate_ids, self.r, self.tau_J, self.q, self.dq, self._ji, tl.li, tl.lf, tl.length, tl.protected,
            self._tel_crc, self._tel_phys, self._tel_out, self._tel_ids, self.tx_ids, self.tx_len, self.tx_fd,
            self.tx_data, self.tx_count, 1 if self.fd_bus else 0, self._cmd_flags)
        if self._cmd_flags[4]:
            self.counters["values_saturated"] += int(self._cmd_flags[4])  # one per signal that was clipped
        if self._contact_repeats():
            self._tx(self._contact_frames(repeat=True))

    # ---- 3. host service
    def _host(self, msg: can.Message) -> can.Message | None:
        """The answer to one host request; None when it comes in a later tick (a RESET that waits for the
        modules to clear their latched faults), or never: a request that fails its E2E check (CRC, length,
        the exact repeat of the previous frame of its stream) is dropped and counted, unanswered, since
        none of its fields (command, sequence number) can be trusted."""
        self.counters["host_requests"] += 1
        data = bytes(msg.data)
        is_param = msg.arbitration_id == self.param_req.frame_id
        codec = self.param_req if is_param else self.host_req
        try:
            v = codec.decode(data)
        except protocol.CrcError:
            self.counters["host_e2e_crc"] += 1
            return None
        except protocol.ProtocolError:
            self.counters["host_malformed"] += 1
            return None
        if self._last_request.get(msg.arbitration_id) == data:  # same ALIVE, same bytes: a stuck or replayed frame
            self.counters["host_e2e_repeated"] += 1
            return None
        self._last_request[msg.arbitration_id] = data
        if is_param:
            return self._param(v)
        return self._command(v)

    def _answer_alive_next(self, codec) -> int:
        a = self._answer_alive[codec.frame_id]
        self._answer_alive[codec.frame_id] = (a + 1) & 0x0F
        return a

    def _response(self, cmd: int, seq: int, status: Status, detail: int = 0, value: float = 0.0) -> can.Message:
        return self._msg(self.host_resp, self._encode(
            self.host_resp, {"CMD_ID": cmd, "ALIVE": self._answer_alive_next(self.host_resp), "SEQ": seq,
                             "STATUS": int(status), "DETAIL": detail, "VALUE": float(value)}))

    def _param_response(self, seq: int, index: int, status: Status, value: float = 0.0) -> can.Message:
        return self._msg(self.param_resp, self._encode(
            self.param_resp, {"STATUS": int(status), "ALIVE": self._answer_alive_next(self.param_resp), "SEQ": seq,
                              "INDEX": index, "VALUE": float(value)}))

    def _command(self, v: dict) -> can.Message:
        cmd, seq, arg_u, arg_f = v["CMD_ID"], v["SEQ"], v["ARG_U8"], v["ARG_F32"]
        st = self.sm.state
        ok = lambda value=0.0: self._response(cmd, seq, Status.OK, 0, value)  # noqa: E731
        not_allowed = lambda: self._response(cmd, seq, Status.NOT_ALLOWED, int(st), 0.0)  # noqa: E731
        if cmd == Command.HEARTBEAT:
            self.last_heartbeat_tick = self.tick
            # ARG_U8 1: the host leaves (its supervised command is done); any other: it is here, watch it
            self.host_supervised = arg_u != protocol.HEARTBEAT_GOODBYE or self.pv["heartbeat_supervision"] == 1
            return ok()
        if cmd == Command.GET_STATE:
            return ok(float(int(st)))
        if cmd == Command.ENABLE:
            if st in (State.OPERATIONAL, State.CONTACT):
                return ok()
            if st is State.DISABLED and self.sensors_valid:
                self.last_heartbeat_tick = self.tick
                if self.pv["heartbeat_supervision"] == 1:  # FROM_ENABLE: every enabled arm is watched
                    self.host_supervised = True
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
        if p is None:
            return self._param_response(seq, index, Status.UNKNOWN_COMMAND, 0.0)
        if p.joint > self.n:  # in the table, for a joint this controller does not drive
            return self._param_response(seq, index, Status.NO_SUCH_JOINT, float(self.n))
        if op == ParamOp.READ:
            return self._param_response(seq, index, Status.OK, self.pv[p.name])
        if op == ParamOp.READ_MIN:
            return self._param_response(seq, index, Status.OK, p.minimum)
        if op == ParamOp.READ_MAX:
            return self._param_response(seq, index, Status.OK, p.maximum)
        if op == ParamOp.READ_DEFAULT:
            return self._param_response(seq, index, Status.OK, p.default)
        if op != ParamOp.WRITE:
            return self._param_response(seq, index, Status.UNKNOWN_COMMAND, 0.0)
        if p.write is P.Write.READ_ONLY:
            return self._param_response(seq, index, Status.READ_ONLY, self.pv[p.name])
        if p.write is P.Write.NOT_OPERATIONAL and self.sm.state in ENABLED_STATES:
            return self._param_response(seq, index, Status.NOT_ALLOWED, float(int(self.sm.state)))
        if not math.isfinite(value) or value < p.minimum:
            return self._param_response(seq, index, Status.BAD_ARGUMENT, p.minimum)
        if value > p.maximum:
            return self._param_response(seq, index, Status.BAD_ARGUMENT, p.maximum)
        if p.kind is not P.Kind.FLOAT and value != int(value):
            return self._param_response(seq, index, Status.BAD_ARGUMENT, float(round(value)))
        if p.name == "reflex_strategy" and self.sm.state is State.REACTION:
            return self._param_response(seq, index, Status.BUSY, self.pv[p.name])
        if p.name == "sensor_deadline_us" and value > P.sensor_deadline_max_us(self.dt):
            return self._param_response(seq, index, Status.BAD_ARGUMENT, P.sensor_deadline_max_us(self.dt))
        self.pv[p.name] = float(value)
        self._param_changed(p.name)
        return self._param_response(seq, index, Status.OK, float(value))

    def _param_changed(self, name: str) -> None:
        self._pj_cache.clear()
        if name.startswith("k_obs_1_s"):
            self.observer.k = self._pj("k_obs_1_s")
        elif name.startswith("friction_") or name == "sg_fusion_s":
            self._load_observer_model()
        elif name == "reflex_strategy":
            self.strategy = int(self.pv[name])
        elif name == "e2e_error_limit":
            for mon in self.sens_mon + self.aux_mon:
                mon.limit = int(self.pv[name])
        elif name == "e2e_max_delta_counter":
            for mon in self.sens_mon + self.aux_mon:
                mon.max_delta = int(self.pv[name])
        self._load_front_settings()
