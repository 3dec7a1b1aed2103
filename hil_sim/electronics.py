"""Emulated joint electronics: what a controller's CAN bus would see of each joint module.

Per joint module, seeded and deterministic:
- motor-side incremental encoder on the rotor: counts = round(N theta CPR / 2 pi) + zero,
  wrapping modulo 2^24 (the MOTOR_COUNTS field);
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

Frames out are exactly per the DBC (codecs from joint_firmware.protocol, which
is the firmware's published interface, not its internals). On a CAN FD bus the
modules send the same 8-byte layouts as FD frames with bit-rate switch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import can
import numpy as np

from joint_firmware import protocol
from joint_firmware.e2e import AliveCounterTx, E2eMonitor, E2eResult

from arm_description import Robot

MOTOR_COUNTS_MODULO = protocol.MOTOR_COUNTS_MODULO
TWO_PI = 2.0 * math.pi
_CURRENT_RANGE = protocol.signal_range("JOINT_AUX_1", "MOTOR_CURRENT")
_TEMPERATURE_RANGE = protocol.signal_range("JOINT_AUX_1", "TEMPERATURE")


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


@dataclass
class JointFaults:
    """Injected hardware faults of one module (set by scenarios / fault injection)."""

    motor_encoder_stuck: bool = False
    link_encoder_stuck: bool = False
    link_encoder_wire_break: bool = False  # reads 0 and sets ENC_LINK_ERR
    encoder_glitch_counts: int = 0  # one-shot offset added to the next link reading
    strain_gauge_wire_break: bool = False  # ADC at the upper rail
    driver_fault: bool = False  # gate-driver fault: driver trips

    @property
    def active(self) -> bool:
        return (self.motor_encoder_stuck or self.link_encoder_stuck or self.link_encoder_wire_break
                or bool(self.encoder_glitch_counts) or self.strain_gauge_wire_break or self.driver_fault)


@dataclass
class ModuleState:
    joint: int
    sensors_tx: AliveCounterTx = field(default_factory=AliveCounterTx)
    aux_tx: AliveCounterTx = field(default_factory=AliveCounterTx)
    cmd_monitor: E2eMonitor | None = None
    enabled: bool = False
    brake: bool = True
    enable_request_prev: bool = False
    fault_reset_prev: bool = False
    valid_cmd_this_cycle: bool = False
    missed_cycles: int = 0
    tau_cmd_Nm: float = 0.0
    current_A: float = 0.0
    temperature_C: float = 25.0
    flt_overcurrent: bool = False
    flt_overtemp: bool = False
    flt_cmd_timeout: bool = False
    flt_gate: bool = False
    last_motor_counts: int = 0
    last_link_counts: int = 0
    faults: JointFaults = field(default_factory=JointFaults)
    cmd_dropped: int = 0

    @property
    def latched_fault(self) -> bool:
        return self.flt_overcurrent or self.flt_overtemp or self.flt_cmd_timeout or self.flt_gate


class JointElectronics:
    """All joint modules of one arm. Pure given its inputs; randomness from one seeded generator."""

    def __init__(self, robot: Robot, settings: SensorSettings | None = None, seed: int = 0, use_fd: bool = False):
        self.robot = robot
        self.n = n = robot.n
        self.s = s = settings or SensorSettings()
        self.rng = np.random.default_rng(seed)
        self.use_fd = use_fd
        self.N = robot.array("gear_ratio")
        self.cpr = robot.array("motor_encoder_cpr")
        self.link_bits = np.array([d.link_encoder_bits for d in robot.drives])
        self.link_modulo = (1 << self.link_bits).astype(np.int64)
        self._link_mod_list = [int(m) for m in self.link_modulo]
        self._motor_scale = self.N * self.cpr / TWO_PI
        self._link_scale = self.link_modulo / TWO_PI
        self.K = robot.array("stiffness_Nm_rad")
        self.D = robot.array("damping_Nms_rad")
        self.kt_link = robot.array("motor_kt_Nm_A") * self.N  # link-side Nm per A
        self.i_max = robot.array("current_max_A")
        self.tau_max = robot.array("tau_max_Nm")
        self.sg_gain = np.array([s.sg_gain_counts_per_Nm(t) for t in self.tau_max])
        self.mods = [ModuleState(j + 1, cmd_monitor=E2eMonitor(s.cmd_timeout_cycles, s.cmd_max_delta))
                     for j in range(n)]
        self.sens_codecs = [protocol.joint_frame("JOINT_SENSORS", j + 1) for j in range(n)]
        self.aux_codecs = [protocol.joint_frame("JOINT_AUX", j + 1) for j in range(n)]
        self.cmd_codecs = [protocol.joint_frame("JOINT_CMD", j + 1) for j in range(n)]
        self.cmd_ids = {c.frame_id: j for j, c in enumerate(self.cmd_codecs)}
        self.fd_codec = protocol.codec("JOINT_CMD_FD")
        self._fd_cache: tuple = (None, None)
        self._fd_keys = [(f"TAU_CMD_{j}", f"ENABLE_{j}", f"BRAKE_{j}", f"FAULT_RESET_{j}") for j in range(1, n + 1)]
        self._kt_link_l, self._i_max_l = self.kt_link.tolist(), self.i_max.tolist()  # floats for the per-joint loop
        self.sync_count = 0
        self.frames_rejected = {r: 0 for r in E2eResult}

    # ---- sampling at SYNC
    def sample_counts(self, q_rad: np.ndarray, theta_rad: np.ndarray) -> tuple[list[int], list[int]]:
        """Raw (motor, link) counts of the given true angles, with noise and quantization."""
        s = self.s
        motor_f = theta_rad * self._motor_scale
        link_f = (q_rad + s.link_offset_rad) * self._link_scale
        if s.encoder_noise_counts > 0:
            noise = self.rng.normal(0.0, s.encoder_noise_counts, 2 * self.n)
            motor_f = motor_f + noise[: self.n]
            link_f = link_f + noise[self.n:]
        zero, mod = s.motor_zero_counts, MOTOR_COUNTS_MODULO
        # round half to even, like np.rint, in plain ints (cheaper than four numpy calls for <= 7 values)
        motor = [(round(v) + zero) % mod for v in motor_f.tolist()]
        link = [round(v) % m for v, m in zip(link_f.tolist(), self._link_mod_list)]
        return motor, link

    def strain_gauge_counts(self, tau_true_Nm: np.ndarray) -> np.ndarray:
        s = self.s
        temps = np.array([m.temperature_C for m in self.mods])
        gain = self.sg_gain * (1.0 + s.sg_gain_drift_per_K * (temps - 25.0))
        raw = 32768.0 + gain * tau_true_Nm
        if s.sg_noise_counts > 0:
            raw = raw + self.rng.normal(0.0, s.sg_noise_counts, self.n)
        return np.clip(np.rint(raw), 0, 65535).astype(np.int64)

    def on_sync(self, t_s: float, q_rad: np.ndarray, theta_rad: np.ndarray, dq_rad_s: np.ndarray,
                dtheta_rad_s: np.ndarray) -> list[can.Message]:
        """Sample and send: one JOINT_SENSORS_j per joint, and JOINT_AUX_j every aux period."""
        self.sync_count += 1
        motor, link = self.sample_counts(q_rad, theta_rad)
        send_aux = self.s.aux_period_ticks and (self.sync_count - 1) % self.s.aux_period_ticks == 0
        if send_aux:
            tau_true = self.K * (theta_rad - q_rad) + self.D * (dtheta_rad_s - dq_rad_s)
            sg = self.strain_gauge_counts(tau_true)
        out = []
        fd = self.use_fd  # on an FD bus the modules send FD frames with bit-rate switch (same 8-byte layout)
        message = protocol.message
        for j, m in enumerate(self.mods):
            f = m.faults
            mc, lc = motor[j], link[j]
            link_err = 0
            if f.active:
                if f.motor_encoder_stuck:
                    mc = m.last_motor_counts
                if f.link_encoder_stuck:
                    lc = m.last_link_counts
                if f.encoder_glitch_counts:
                    lc = (lc + f.encoder_glitch_counts) % self._link_mod_list[j]
                    f.encoder_glitch_counts = 0
                if f.link_encoder_wire_break:
                    link_err, lc = 1, 0
            m.last_motor_counts, m.last_link_counts = mc, lc
            codec = self.sens_codecs[j]
            out.append(message(codec.frame_id, codec.encode({
                "MOTOR_COUNTS": mc, "LINK_COUNTS": lc, "ENC_MOTOR_ERR": 0, "ENC_LINK_ERR": link_err,
                "DRIVER_ENABLED": int(m.enabled), "BRAKE_ENGAGED": int(m.brake),
                "DRIVER_FAULT": int(m.latched_fault), "ALIVE": m.sensors_tx.next()}), t_s, fd))
            if send_aux:
                adc = 65535 if f.strain_gauge_wire_break else int(sg[j])
                codec = self.aux_codecs[j]
                out.append(message(codec.frame_id, codec.encode({
                    "STRAIN_ADC": adc,
                    "MOTOR_CURRENT": max(_CURRENT_RANGE[0], min(_CURRENT_RANGE[1], round(m.current_A, 3))),
                    "TEMPERATURE": max(_TEMPERATURE_RANGE[0], min(_TEMPERATURE_RANGE[1], m.temperature_C)),
                    "FLT_OVERCURRENT": int(m.flt_overcurrent), "FLT_OVERTEMP": int(m.flt_overtemp),
                    "FLT_UNDERVOLTAGE": 0, "FLT_CMD_TIMEOUT": int(m.flt_cmd_timeout),
                    "FLT_GATE_DRIVER": int(m.flt_gate), "ALIVE": m.aux_tx.next()}), t_s, fd))
        return out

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
                self._on_classic_cmd(j, msg)
        elif fid == self.fd_codec.frame_id:
            self._on_fd_cmd(msg, range(self.n) if joint is None else (joint,))

    def _reject(self, monitor: E2eMonitor, result: E2eResult) -> None:
        monitor.report(result)
        self.frames_rejected[result] += 1

    def _decode(self, codec, m: ModuleState, msg: can.Message) -> dict | None:
        """Decode and E2E-check a command for module m; None (dropped and counted) when it fails."""
        try:
            v = self._fd_cache[1] if msg is self._fd_cache[0] else codec.decode(msg.data)
        except protocol.ProtocolError as e:
            m.cmd_dropped += 1
            self._reject(m.cmd_monitor, E2eResult.CRC if isinstance(e, protocol.CrcError) else E2eResult.LENGTH)
            return None
        if codec is self.fd_codec:
            self._fd_cache = (msg, v)  # the same FD frame reaches all seven modules: decode it once
        if not m.cmd_monitor.accept_counter(int(v["ALIVE"])).accepted:
            m.cmd_dropped += 1
            self.frames_rejected[m.cmd_monitor.last_error] += 1
            return None
        return v

    def _on_classic_cmd(self, j: int, msg: can.Message) -> None:
        m = self.mods[j]
        v = self._decode(self.cmd_codecs[j], m, msg)
        if v is not None:
            self._apply(m, v["TAU_CMD"], bool(v["ENABLE"]), bool(v["BRAKE"]), bool(v["FAULT_RESET"]))

    def _on_fd_cmd(self, msg: can.Message, joints) -> None:
        """One JOINT_CMD_FD frame reaching the given modules: decoded once, judged by each module."""
        codec = self.fd_codec
        for j in joints:
            m = self.mods[j]
            v = self._decode(codec, m, msg)
            if v is not None:
                tau_key, enable_key, brake_key, reset_key = self._fd_keys[j]
                self._apply(m, v[tau_key], bool(v[enable_key]), bool(v[brake_key]), bool(v[reset_key]))

    def _apply(self, m: ModuleState, tau_Nm: float, enable: bool, brake: bool, fault_reset: bool = False) -> None:
        m.valid_cmd_this_cycle = True
        m.enable_request_prev = enable
        rising = fault_reset and not m.fault_reset_prev
        m.fault_reset_prev = fault_reset
        if m.latched_fault and rising:
            # a fault-reset edge clears the latched faults whose cause is gone (the command that carries it
            # proves commands arrive again; a gate driver still faulty or a winding still hot stays latched)
            if not m.faults.driver_fault:
                m.flt_gate = False
            m.flt_overcurrent = m.flt_cmd_timeout = False
            m.flt_overtemp = m.temperature_C >= self.s.overtemp_C - 10.0
            m.missed_cycles = 0
        m.enabled = enable and not m.latched_fault
        m.brake = brake or not m.enabled
        # an enabled driver applies its torque also against an engaged brake (the holding torque is built
        # before the brake opens); the brake itself holds the rotor in the plant
        m.tau_cmd_Nm = tau_Nm if m.enabled else 0.0

    # ---- end of a cycle: command supervision and the driver's output
    def end_cycle(self, dt_s: float, act_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Supervise commands, update current loops and temperatures; return (tau_m_Nm, brake).

        act_s: when in this cycle the new command acts (its arrival plus the node's latency, as the plant
        applies it). The current loop's first-order lag starts there: the torque returned is the mean
        motor torque over [act_s, dt_s], which the plant applies from act_s on, and the current carried
        into the next cycle is the one reached at dt_s."""
        s = self.s
        span = dt_s - act_s
        if span <= 0.0:  # the command acts from the next cycle on: its lag is that cycle's
            span = dt_s
        if s.current_lag_s > 0:
            alpha = 1.0 - math.exp(-span / s.current_lag_s)  # reached by the end of the cycle
            mean_frac = 1.0 - s.current_lag_s / span * alpha  # mean over the span, as a fraction of the step
        else:
            alpha = mean_frac = 1.0
        timeout, r_wind, c_th = s.cmd_timeout_cycles, s.winding_resistance_ohm, s.thermal_capacity_J_K
        r_th, ambient, overtemp = s.thermal_resistance_K_W, s.ambient_C, s.overtemp_C
        tau, brake = [], []
        for m, kt, i_max in zip(self.mods, self._kt_link_l, self._i_max_l):
            if m.valid_cmd_this_cycle:
                m.missed_cycles = 0
            else:
                m.missed_cycles += 1
                if m.missed_cycles >= timeout and m.enabled:
                    m.flt_cmd_timeout = True
            m.valid_cmd_this_cycle = False
            if m.faults.driver_fault:
                m.flt_gate = True
            if m.latched_fault:
                m.enabled, m.brake, m.tau_cmd_Nm = False, True, 0.0
            i_cmd = m.tau_cmd_Nm / kt
            if abs(i_cmd) > i_max:
                i_cmd = math.copysign(i_max, i_cmd)  # the driver saturates at its current limit
            i0 = m.current_A
            i_mean = i0 + mean_frac * (i_cmd - i0)
            i = m.current_A = i0 + alpha * (i_cmd - i0)
            temp = m.temperature_C
            temp = m.temperature_C = temp + dt_s * (r_wind * i * i - (temp - ambient) / r_th) / c_th
            if temp >= overtemp:
                m.flt_overtemp = True
            tau.append(i_mean * kt)
            brake.append(1.0 if m.brake else 0.0)
        return np.array(tau), np.array(brake)
