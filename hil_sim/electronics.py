"""Emulated joint electronics: what a controller's CAN bus would see of each joint module.

Per joint module, seeded and deterministic:
- motor-side incremental encoder on the rotor: counts = round(N theta CPR / 2 pi) + zero,
  wrapping modulo 2^23 (the MOTOR_COUNTS field);
- link-side absolute single-turn encoder of `link_encoder_bits` bits;
- Gaussian encoder noise (sigma in counts) before quantization;
- strain-gauge channel: bridge + amplifier gain/offset into a 16-bit ADC, with
  thermal gain drift; a broken wire reads at a rail (0 or 65535);
- motor driver: torque constant, current limit, first-order current-loop lag
  that starts when the command acts (its arrival plus the node's latency), brake
  engaged whenever the driver is not enabled or the command asks for it (an
  enabled driver drives against an engaged brake: the controller builds the
  holding torque before it releases the brake), fault flags (overcurrent,
  overtemperature, command timeout, gate driver) latched until a FAULT_RESET
  rising edge in a command frame finds their cause gone (CiA 402's fault reset);
- E2E on the command path: JOINT_CMD_j (classic) or JOINT_CMD_FD frames that fail
  length, CRC or the alive-counter check (a step of up to `cmd_max_delta`
  counts is accepted: frames were lost, this one is good) are dropped and
  counted; after `cmd_timeout_cycles` consecutive cycles without a valid command
  the driver goes to its safe state (disabled, brake engaged, FLT_CMD_TIMEOUT).

Frames out are exactly per the DBC (layouts from joint_firmware.wire, which reads
them from the DBC, packed by the compiled kernels of hil_sim/kernels.py; the
module state lives in their arrays, `mods[j]` is a named view of one row). On a CAN FD bus the
modules send the same 8-byte layouts as FD frames with bit-rate switch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import can
import numpy as np

from joint_firmware import kernels as fk, protocol, wire
from joint_firmware.e2e import E2eResult
from joint_firmware.e2e_monitor import E2eMonitor, monitor_bank

from . import kernels as kn

from arm_description import Robot

MOTOR_COUNTS_MODULO = protocol.MOTOR_COUNTS_MODULO
N_STD_IDS = 1 << 11  # the standard (11-bit) CAN identifiers
TWO_PI = 2.0 * math.pi
_CURRENT_RANGE = protocol.signal_range("JOINT_AUX_1", "MOTOR_CURRENT")
_TEMPERATURE_RANGE = protocol.signal_range("JOINT_AUX_1", "TEMPERATURE")
# the order in which the sampling kernel writes each frame's values
SENSOR_SIGNALS = ("MOTOR_COUNTS", "LINK_COUNTS", "ENC_MOTOR_ERR", "ENC_LINK_ERR", "DRIVER_ENABLED", "BRAKE_ENGAGED",
                  "DRIVER_FAULT", "ALIVE")
AUX_SIGNALS = ("STRAIN_ADC", "MOTOR_CURRENT", "TEMPERATURE", "FLT_OVERCURRENT", "FLT_OVERTEMP", "FLT_UNDERVOLTAGE",
               "FLT_CMD_TIMEOUT", "FLT_GATE_DRIVER", "ALIVE")


@dataclass
class SensorSettings:
    encoder_noise_counts: float = 0.0  # sigma of Gaussian noise on both encoders, in counts
    motor_zero_counts: int = 0  # incremental counter value at theta = 0 (calibration the firmware knows)
    link_offset_rad: float = 0.0  # absolute link-encoder mounting offset (calibration the firmware knows)
    stiffness_cal_error: float = 0.0  # firmware's K_cal = K (1 + error): a calibration error
    strain_gauge: bool = True
    sg_full_scale_factor: float = 1.5  # ADC full scale = +-factor * tau_max
    sg_noise_counts: float = 1.0
    sg_gain_drift_per_K: float = 2e-4  # relative gain change per kelvin from 25 degC
    aux_period_ticks: int = 10
    current_lag_s: float = 0.0003  # current-loop time constant
    cmd_timeout_cycles: int = 3
    cmd_max_delta: int = 3  # largest alive-counter step a module accepts (AUTOSAR MaxDeltaCounter)
    winding_resistance_ohm: float = 0.5
    thermal_resistance_K_W: float = 2.0
    thermal_capacity_J_K: float = 60.0
    ambient_C: float = 25.0
    overtemp_C: float = 110.0

    def sg_gain_counts_per_Nm(self, tau_max_Nm: float) -> float:
        return 32767.0 / (self.sg_full_scale_factor * tau_max_Nm)


class _NormalBlocks:
    """Standard normal draws of one seeded stream, `width` per call, drawn 1024 calls at a time."""

    BLOCK = 1024

    def __init__(self, rng: np.random.Generator, width: int):
        self.rng, self.width = rng, width
        self._buf = np.empty((0, width))
        self._k = 0

    def next(self) -> np.ndarray:
        row = self.peek()
        self._k += 1
        return row

    def peek(self) -> np.ndarray:
        """The next call's draws, not yet taken (advance() takes them)."""
        if self._k >= len(self._buf):
            self._buf = self.rng.standard_normal((self.BLOCK, self.width))
            self._k = 0
        return self._buf[self._k]

    def advance(self) -> None:
        self._k += 1


class _Int:
    """A module field kept in the modules' int array (the kernels read and write it there)."""

    def __init__(self, col: int, kind=bool):
        self.col, self.kind = col, kind

    def __get__(self, obj, cls=None):
        return self if obj is None else self.kind(obj._i[self.col])

    def __set__(self, obj, value) -> None:
        obj._i[self.col] = int(value)


class _Float:
    def __init__(self, col: int):
        self.col = col

    def __get__(self, obj, cls=None):
        return self if obj is None else float(obj._f[self.col])

    def __set__(self, obj, value) -> None:
        obj._f[self.col] = float(value)


class JointFaults:
    """Injected hardware faults of one module (set by scenarios / fault injection)."""

    motor_encoder_stuck = _Int(kn.X_MSTUCK)
    link_encoder_stuck = _Int(kn.X_LSTUCK)
    link_encoder_wire_break = _Int(kn.X_LBREAK)  # reads 0 and sets ENC_LINK_ERR
    encoder_glitch_counts = _Int(kn.X_GLITCH, int)  # one-shot offset added to the next link reading
    strain_gauge_wire_break = _Int(kn.X_SGBREAK)  # ADC at the upper rail
    driver_fault = _Int(kn.X_DRIVER)  # gate-driver fault: driver trips
    strain_gauge_offset_Nm = _Float(kn.X_SGOFFSET)  # the bridge's offset drifted by this torque

    def __init__(self, irow: np.ndarray, frow: np.ndarray):
        self._i, self._f = irow, frow

    @property
    def active(self) -> bool:
        return bool(self._i[kn.X_MSTUCK:kn.X_DRIVER + 1].any()) or self.strain_gauge_offset_Nm != 0.0


class ModuleState:
    """One joint module's state: a view of its rows in the modules' arrays."""

    enabled = _Int(kn.ENABLED)
    brake = _Int(kn.BRAKE)
    enable_request_prev = _Int(kn.EN_PREV)
    fault_reset_prev = _Int(kn.RST_PREV)
    valid_cmd_this_cycle = _Int(kn.VALID)
    missed_cycles = _Int(kn.MISSED, int)
    flt_overcurrent = _Int(kn.F_OC)
    flt_overtemp = _Int(kn.F_OT)
    flt_cmd_timeout = _Int(kn.F_TO)
    flt_gate = _Int(kn.F_GATE)
    last_motor_counts = _Int(kn.LAST_MC, int)
    last_link_counts = _Int(kn.LAST_LC, int)
    cmd_dropped = _Int(kn.DROPPED, int)
    tau_cmd_Nm = _Float(kn.TAU_CMD)
    current_A = _Float(kn.CURRENT)
    temperature_C = _Float(kn.TEMP)

    def __init__(self, joint: int, irow: np.ndarray, frow: np.ndarray, cmd_monitor: E2eMonitor):
        self.joint = joint
        self._i, self._f = irow, frow
        self.cmd_monitor = cmd_monitor
        self.faults = JointFaults(irow, frow)

    @property
    def latched_fault(self) -> bool:
        return self.flt_overcurrent or self.flt_overtemp or self.flt_cmd_timeout or self.flt_gate


class JointElectronics:
    """All joint modules of one arm. Pure given its inputs; randomness from one seeded generator."""

    def __init__(self, robot: Robot, settings: SensorSettings | None = None, seed: int = 0, use_fd: bool = False):
        self.robot = robot
        self.n = n = robot.n
        self.s = s = settings or SensorSettings()
        # two seeded streams of standard normals, drawn by numpy in blocks (a Generator passed into a
        # compiled kernel costs 7 us per call to unbox): encoder noise (2n per SYNC: rotors, then links),
        # strain-gauge noise (n per aux frame)
        enc_seed, sg_seed = np.random.SeedSequence(seed).spawn(2)
        self._enc_noise = _NormalBlocks(np.random.default_rng(enc_seed), 2 * n)
        self._sg_noise = _NormalBlocks(np.random.default_rng(sg_seed), n)
        self.use_fd = use_fd
        self.N = robot.array("gear_ratio")
        self.cpr = robot.array("motor_encoder_cpr")
        self.link_bits = np.array([d.link_encoder_bits for d in robot.drives])
        self.link_modulo = (1 << self.link_bits).astype(np.int64)
        self.K = robot.array("stiffness_Nm_rad")
        self.D = robot.array("damping_Nms_rad")
        self.kt_link = robot.array("motor_kt_Nm_A") * self.N  # link-side Nm per A
        self.i_max = robot.array("current_max_A")
        self.tau_max = robot.array("tau_max_Nm")
        self.sg_gain = np.array([s.sg_gain_counts_per_Nm(t) for t in self.tau_max])
        # the kernels' arrays (layouts in hil_sim/kernels.py)
        ec = self._ec = np.zeros((n, kn.EC_COLS))
        ec[:, kn.MOTOR_SCALE] = self.N * self.cpr / TWO_PI
        ec[:, kn.LINK_SCALE] = self.link_modulo / TWO_PI
        ec[:, kn.LINK_MOD] = self.link_modulo
        ec[:, kn.EK], ec[:, kn.ED] = self.K, self.D
        ec[:, kn.KT_LINK], ec[:, kn.I_MAX], ec[:, kn.SG_GAIN] = self.kt_link, self.i_max, self.sg_gain
        self._es = np.zeros(kn.ES_LEN)
        self._refresh_settings()
        self._ei = np.zeros((n, kn.EI_COLS), dtype=np.int64)
        self._ei[:, kn.BRAKE] = 1
        self._ef = np.zeros((n, kn.EF_COLS))
        self._ef[:, kn.TEMP] = 25.0
        self._cmd_mon, cmd_mons = monitor_bank(n, s.cmd_timeout_cycles, s.cmd_max_delta)
        self.mods = [ModuleState(j + 1, self._ei[j], self._ef[j], cmd_mons[j]) for j in range(n)]
        self.sens_codecs = [protocol.joint_frame("JOINT_SENSORS", j + 1) for j in range(n)]
        self.aux_codecs = [protocol.joint_frame("JOINT_AUX", j + 1) for j in range(n)]
        self.cmd_codecs = [protocol.joint_frame("JOINT_CMD", j + 1) for j in range(n)]
        sens = [wire.Layout.of(c.name, SENSOR_SIGNALS) for c in self.sens_codecs]
        aux = [wire.Layout.of(c.name, AUX_SIGNALS) for c in self.aux_codecs]
        self._sens_li, self._sens_lf = sens[0].li, sens[0].lf  # one layout per family (the IDs differ)
        self._aux_li, self._aux_lf = aux[0].li, aux[0].lf
        self._crc_sens = np.array([x.crc_state for x in sens], dtype=np.int64)
        self._crc_aux = np.array([x.crc_state for x in aux], dtype=np.int64)
        self._ids_sens = [c.frame_id for c in self.sens_codecs]
        self._ids_both = [c.frame_id for pair in zip(self.sens_codecs, self.aux_codecs) for c in pair]
        self._no_noise = np.zeros(2 * n)
        self._phys = np.zeros(max(len(SENSOR_SIGNALS), len(AUX_SIGNALS)))
        self._out = np.zeros((2 * n, 8), dtype=np.uint8)
        self._tau = np.zeros(n)
        self._brake = np.zeros(n)
        self.cmd_ids = {c.frame_id: j for j, c in enumerate(self.cmd_codecs)}
        # the command decoders (kernels.receive_command): one layout per family, the CRC start per ID
        cmd = [wire.Layout.of(c.name, fk.CMD_TX) for c in self.cmd_codecs]
        self._cmd_li, self._cmd_lf, self._cmd_len = cmd[0].li, cmd[0].lf, cmd[0].length
        self._cmd_crc = np.array([x.crc_state for x in cmd], dtype=np.int64)
        fd = wire.Layout.of("JOINT_CMD_FD", fk.CMD_FD_TX)
        self._fd = (fd.li, fd.lf, fd.length, fd.crc_state)
        self.fd_id = fd.frame_id
        self._cmd_phys = np.zeros(len(fk.CMD_FD_TX))
        self._cmd_results = np.zeros(n, dtype=np.int64)
        self._rejected = np.zeros(len(E2eResult), dtype=np.int64)  # command frames rejected, by E2E outcome
        # a module's command ID -> its index (-1: not a module's own command), for the compiled cycle end
        self._cmd_joint = np.full(N_STD_IDS, -1, dtype=np.int64)
        for fid, j in self.cmd_ids.items():
            self._cmd_joint[fid] = j
        self.sync_count = 0

    @property
    def frames_rejected(self) -> dict[E2eResult, int]:
        """Command frames the modules rejected, by E2E outcome (one per module a frame addressed)."""
        return {r: int(self._rejected[r]) for r in E2eResult}

    @property
    def command_arrays(self) -> tuple:
        """kernels.cycle_end's command decoding: module per command ID, the classic and FD layouts, the E2E
        monitors, the modules' state, the overtemperature limit and the decoding's scratch and counts."""
        return (self._cmd_joint, self._cmd_li, self._cmd_lf, self._cmd_len, self._cmd_crc, *self._fd, self._cmd_mon,
                self._ei, self._ef, float(self.s.overtemp_C), self._cmd_phys, self._cmd_results, self._rejected)

    @property
    def cycle_arrays(self) -> tuple:
        """kernels.end_cycle's arrays after (dt_s, act_s), its outputs (torques, brakes) last."""
        return self._ec, self._es, self._ei, self._ef, self._tau, self._brake

    def _refresh_settings(self) -> None:
        """The settings as the kernels read them (taken at construction)."""
        s, es = self.s, self._es
        es[kn.ENC_NOISE], es[kn.MOTOR_ZERO], es[kn.LINK_OFFSET] = s.encoder_noise_counts, s.motor_zero_counts, \
            s.link_offset_rad
        es[kn.SG_NOISE], es[kn.SG_DRIFT], es[kn.CURRENT_LAG] = s.sg_noise_counts, s.sg_gain_drift_per_K, \
            s.current_lag_s
        es[kn.CMD_TIMEOUT], es[kn.R_WIND], es[kn.R_TH] = s.cmd_timeout_cycles, s.winding_resistance_ohm, \
            s.thermal_resistance_K_W
        es[kn.C_TH], es[kn.AMBIENT], es[kn.OVERTEMP] = s.thermal_capacity_J_K, s.ambient_C, s.overtemp_C
        es[kn.MOTOR_MOD] = MOTOR_COUNTS_MODULO
        es[kn.CUR_MIN], es[kn.CUR_MAX] = _CURRENT_RANGE
        es[kn.TEMP_MIN], es[kn.TEMP_MAX] = _TEMPERATURE_RANGE

    # ---- sampling at SYNC
    def on_sync(self, t_s: float, q_rad: np.ndarray, theta_rad: np.ndarray, dq_rad_s: np.ndarray,
                dtheta_rad_s: np.ndarray) -> list[can.Message]:
        """Sample and send: one JOINT_SENSORS_j per joint, and JOINT_AUX_j every aux period."""
        rows, send_aux = self.sample(q_rad, theta_rad, dq_rad_s, dtheta_rad_s)
        ids = self._ids_both if send_aux else self._ids_sens
        fd = self.use_fd  # on an FD bus the modules send FD frames with bit-rate switch (same 8-byte layout)
        message, out = protocol.message, self._out
        return [message(ids[k], out[k], t_s, fd) for k in range(rows)]

    def sample(self, q_rad: np.ndarray, theta_rad: np.ndarray, dq_rad_s: np.ndarray,
               dtheta_rad_s: np.ndarray) -> tuple[int, bool]:
        """Sample at SYNC into frame rows: (rows written to frame_rows, with the aux frames). The rows are
        JOINT_SENSORS_1..n, or with aux each joint's JOINT_SENSORS_j then JOINT_AUX_j (frame_ids)."""
        enc, sg, send_aux = self.sample_inputs()
        self.commit_sample(send_aux)
        rows = kn.sample_frames(q_rad, theta_rad, dq_rad_s, dtheta_rad_s, *self.module_arrays, enc, sg, send_aux,
                                *self.pack_arrays)
        return rows, send_aux

    def sample_inputs(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """The next sample's encoder and gauge noise draws and whether it sends the aux frames, not yet
        taken: commit_sample takes them once the sample is made (a compiled bus run samples at SYNC itself,
        kernels.bus_run_sampling, and may not reach the SYNC)."""
        send_aux = bool(self.s.aux_period_ticks) and self.sync_count % self.s.aux_period_ticks == 0
        enc = self._enc_noise.peek() if self.s.encoder_noise_counts > 0 else self._no_noise
        sg = self._sg_noise.peek() if send_aux and self.s.sg_noise_counts > 0 else self._no_noise
        return enc, sg, send_aux

    def commit_sample(self, send_aux: bool) -> None:
        self.sync_count += 1
        if self.s.encoder_noise_counts > 0:
            self._enc_noise.advance()
        if send_aux and self.s.sg_noise_counts > 0:
            self._sg_noise.advance()

    @property
    def module_arrays(self) -> tuple:
        """The modules' state arrays, as kernels.sample_frames takes them after the plant's state."""
        return self._ec, self._es, self._ei, self._ef

    @property
    def pack_arrays(self) -> tuple:
        """The frame layouts, E2E states and output rows, as kernels.sample_frames takes them last."""
        return (self._sens_li, self._sens_lf, self._aux_li, self._aux_lf, self._crc_sens, self._crc_aux, self._phys,
                self._out)

    @property
    def frame_rows(self) -> np.ndarray:
        return self._out

    def frame_ids(self, with_aux: bool) -> list[int]:
        return self._ids_both if with_aux else self._ids_sens

    def on_command_row(self, fid: int, data: np.ndarray, length: int, joint: int | None = None) -> None:
        """on_frame for a frame given as a payload row (a standard data frame): the same decoding."""
        j = self.cmd_ids.get(fid)
        if j is not None:
            if joint is None or joint == j:
                self._receive(False, data[:length], j, self._cmd_li, self._cmd_lf, self._cmd_len, self._cmd_crc[j])
        elif fid == self.fd_id:
            self._receive(True, data[:length], -1 if joint is None else joint, *self._fd)

    # ---- commands in
    def on_frame(self, msg: can.Message, joint: int | None = None) -> None:
        """Receive one frame from the bus; only command frames matter to the modules.

        joint: the module (0-based) whose controller received it, on a bus that delivers per node;
        None: every module (the whole arm behind one bus tap).
        """
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        j = self.cmd_ids.get(fid)
        if j is not None:
            if joint is None or joint == j:
                self._receive(False, msg.data, j, self._cmd_li, self._cmd_lf, self._cmd_len, self._cmd_crc[j])
        elif fid == self.fd_id:
            self._receive(True, msg.data, -1 if joint is None else joint, *self._fd)

    def _receive(self, fd: bool, data: bytearray, joint: int, li, lf, length: int, crc_state: int) -> None:
        """One command frame, decoded once and judged by each module it reaches (kernels.receive_command)."""
        if not isinstance(data, np.ndarray):
            data = np.frombuffer(bytearray(data), dtype=np.uint8)  # writable: one compiled signature with rows
        kn.receive_command(fd, data, len(data), joint, li, lf, length, crc_state, self._cmd_mon, self._ei, self._ef,
                           float(self.s.overtemp_C), self._cmd_phys, self._cmd_results, self._rejected)

    # ---- end of a cycle: command supervision and the driver's output
    def end_cycle(self, dt_s: float, act_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Supervise commands, update current loops and temperatures; return (tau_m_Nm, brake).

        act_s: when in this cycle the new command acts (its arrival plus the node's latency, as the plant
        applies it). The current loop's first-order lag starts there: the torque returned is the mean
        motor torque over [act_s, dt_s], which the plant applies from act_s on, and the current carried
        into the next cycle is the one reached at dt_s."""
        kn.end_cycle(float(dt_s), float(act_s), *self.cycle_arrays)
        return self._tau.copy(), self._brake.copy()
