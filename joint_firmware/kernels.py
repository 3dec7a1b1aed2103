"""The firmware's compiled per-tick work: the receive path and the fault checks (`front`), the double-encoder angles, the steady-state Kalman update,
the momentum observer on the firmware's own model (M, C^T q', g from arm_description/rbd.py in one
kinematics pass), and the motor-side PD with gravity compensation. The units around them (sensing.py,
estimator.py, observer.py, core.py) prepare the arrays once at configuration; these allocate nothing.
"""
from __future__ import annotations

import math

import numpy as np

from arm_description import rbd
from arm_description.jit import njit

from . import e2e, e2e_monitor as em, wire
from .trajectory import sample_profile
from .faults import ENCODER_QUIET_TICKS, SG_PLAUSIBILITY_SAMPLES
from .protocol import MOTOR_COUNTS_MODULO as MOTOR_MOD


@njit
def permissible_speed(force_transient_N, stiffness_N_m, region_mass_kg, robot_mass_kg):
    """ISO/TS 15066 Annex A.3: v = F_transient / sqrt(mu k), mu the reduced mass of robot and body region."""
    mu = 1.0 / (1.0 / region_mass_kg + 1.0 / robot_mass_kg)
    return force_transient_N / math.sqrt(mu * stiffness_N_m)


TWO_PI = 2.0 * math.pi
MOTOR_HALF = MOTOR_MOD >> 1
AUX_SLACK_TICKS = 2  # a JOINT_AUX frame may come this many ticks after its period before it is missing
SG_RAIL_HIGH = 65535  # a strain-gauge ADC at a rail (0 or this) is a broken wire

# the signals `front` reads, in the order of its layouts (ALIVE first)
SENSOR_RX = ("ALIVE", "MOTOR_COUNTS", "LINK_COUNTS", "ENC_MOTOR_ERR", "ENC_LINK_ERR", "DRIVER_FAULT")
AUX_RX = ("ALIVE", "STRAIN_ADC", "FLT_OVERTEMP", "FLT_GATE_DRIVER", "FLT_OVERCURRENT", "FLT_CMD_TIMEOUT")
# ji: per-joint receive and supervision state (int64, a row per joint); -1 in SG_ADC, LAST_JUMP, PREV_RAW: none yet
# (SG_FUSED: the strain-gauge fusion has its first sample; SG_SAT: the gauge's rail reading is saturation)
(MOTOR_RAW, LINK_RAW, ENC_ERR, DRV_FAULT, FRESH, MISSING, EVER, SG_ADC, SG_FRESH, SG_BAD, AUX_AGE, LAST_JUMP,
 PREV_RAW, ACC, MOTOR_ZERO, SG_FUSED, SG_SAT) = range(17)
JI_COLS = 17
JI_NONE = (SG_ADC, LAST_JUMP, PREV_RAW)
# jf: per-joint constants (float64)
# (JF_MULTITURN: 1 for a joint whose range exceeds one turn: its link reading's turn is the rotor's)
(JF_MOTOR_SCALE, JF_LINK_SCALE, JF_LINK_OFFSET, JF_CENTRE, JF_SG_GAIN, JF_SG_OFFSET, JF_STIFFNESS, JF_DAMPING,
 JF_MULTITURN) = range(9)
JF_COLS = 9
# fs: the core's integer state and settings that `front` reads or writes
(FS_REJECTED, FS_FRAMES_BAD, FS_INIT, FS_SENSORS_VALID, FS_TICK, FS_TIMEOUT, FS_AUX_STREAM, FS_AUX_PERIOD,
 FS_SG_CHECK, FS_N_CAUSES, FS_RAISED, FS_RAISED_JOINT, FS_MEASURED, FS_SENS_LEN, FS_AUX_LEN,
 FS_MAX_MISSING) = range(16)
FS_LEN = 16
# ff: float settings
FF_DT, FF_JUMP, FF_DEFLECTION, FF_PLAUSIBILITY = range(4)
FF_LEN = 4
# the signals the encoders write, in their layouts' order (JOINT_CMD_FD: every joint's torque, then the flags)
CMD_TX = ("TAU_CMD", "ENABLE", "BRAKE", "FAULT_RESET", "ALIVE")
FD_JOINTS = 7
CMD_FD_TX = tuple(f"{s}_{j}" for s in CMD_TX[:4] for j in range(1, FD_JOINTS + 1)) + ("ALIVE",)
TELEM_TX = ("RESIDUAL", "TAU_J", "Q", "DQ", "STALE")
# e2e_codes: the FaultCode of each E2eResult, by its value; codes: the codes `front` raises (FaultCode values, passed in: the kernel knows no enum), by position in `codes`
C_TIMEOUT, C_ENCODER, C_DRIVER, C_JUMP, C_DEFLECTION, C_TORQUE = range(6)


@njit(inline="always")
def link_angle(raw, scale, offset, centre):
    """q from single-turn link counts, mapped into the turn centred on the joint's range."""
    q_turn = raw * scale - offset
    # Python's modulo (result in [0, 2 pi)), as numpy's np.mod
    d = (q_turn - centre + math.pi) % TWO_PI
    return centre + d - math.pi


@njit
def estimator_step(F, K, x, z):
    """One steady-state Kalman tick for m angles: x = F x; x += K (z - x[0]). x (3, m), K (3, m)."""
    m = x.shape[1]
    for c in range(m):
        a0, a1, a2 = x[0, c], x[1, c], x[2, c]
        p0 = F[0, 0] * a0 + F[0, 1] * a1 + F[0, 2] * a2
        p1 = F[1, 0] * a0 + F[1, 1] * a1 + F[1, 2] * a2
        p2 = F[2, 0] * a0 + F[2, 1] * a1 + F[2, 2] * a2
        e = z[c] - p0
        x[0, c] = p0 + K[0, c] * e
        x[1, c] = p1 + K[1, c] * e
        x[2, c] = p2 + K[2, c] * e


@njit
def estimator_predict(F, x, out):
    """The predicted angles F x [0] (m,), without changing x."""
    for c in range(x.shape[1]):
        out[c] = F[0, 0] * x[0, c] + F[0, 1] * x[1, c] + F[0, 2] * x[2, c]


# st: the observer's state rows; ST_HIST to ST_HIST + HIST_TICKS - 1: r one to HIST_TICKS ticks ago, which
# the identification's force estimate (contact_force) looks back on
ST_P0, ST_S, ST_R, ST_G, ST_U, ST_HIST = range(6)
HIST_TICKS = 7
ST_ROWS = ST_HIST + HIST_TICKS
# fric: the observer's link-friction model rows (viscous Nm s/rad, Coulomb Nm, smoothing rad/s)
FR_V, FR_C, FR_VS = range(3)


@njit
def _observer_terms(mi, mf, grav, q, dq, tau_J, fric, fr, vec, mat, M, st, ctq):
    """M(q), g(q) (st[ST_G]) and C^T q' (ctq) from one kinematics pass; returns nothing, leaves the
    integrand u = tau_J - tau_f(q') - g + C^T q' in ctq."""
    n = q.shape[0]
    rbd.kinematics(mi, mf, q, dq, fr, vec, mat)
    rbd.coriolis_t_terms(mi, vec, ctq)
    rbd.gravity_terms(mi, vec, mat, grav, st[ST_G])
    rbd.crba_terms(mi, vec, mat, M)
    for i in range(n):
        tau_f = fric[FR_V, i] * dq[i] + fric[FR_C, i] * math.tanh(dq[i] / fric[FR_VS, i])
        ctq[i] = tau_J[i] - tau_f - st[ST_G, i] + ctq[i]


@njit
def observer_reset(mi, mf, grav, q, dq, tau_J, fric, fr, vec, mat, M, st, ctq):
    """Start over at (q, q'): p0 = M q', the integral and r zero, u of this tick kept for the next."""
    n = q.shape[0]
    _observer_terms(mi, mf, grav, q, dq, tau_J, fric, fr, vec, mat, M, st, ctq)
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += M[i, k] * dq[k]
        st[ST_P0, i] = s
        st[ST_S, i] = 0.0
        st[ST_R, i] = 0.0
        st[ST_U, i] = ctq[i]
        for h in range(HIST_TICKS):
            st[ST_HIST + h, i] = 0.0


@njit
def observer_step(mi, mf, grav, k_obs, fric, dt_s, q, dq, tau_J, fr, vec, mat, M, st, ctq):
    """One tick of the momentum observer:
        S_k = S_k-1 + dt (u_k-1 + u_k) / 2 + dt r_k-1,   u = tau_J - tau_f(q') - g(q) + C(q, q')^T q'
        r_k = K_d (M(q_k) q'_k - p0 - S_k),              K_d = (1 - exp(-K_O dt)) / dt
    The trapezoid keeps the integral of an elastic joint's ringing tau_J (a 100 Hz mode is 0.6 rad a
    tick at 1 kHz) exact to 3 %; K_d puts the discrete pole at exp(-K_O dt), so that r's response to a
    torque step is the sampled K_O / (s + K_O). Updates st (p0, S, r, g, u, r's history) and M; ctq is
    scratch."""
    n = q.shape[0]
    _observer_terms(mi, mf, grav, q, dq, tau_J, fric, fr, vec, mat, M, st, ctq)
    for i in range(n):
        for h in range(HIST_TICKS - 1, 0, -1):
            st[ST_HIST + h, i] = st[ST_HIST + h - 1, i]
        st[ST_HIST, i] = st[ST_R, i]
        p = 0.0
        for k in range(n):
            p += M[i, k] * dq[k]
        kd = (1.0 - math.exp(-k_obs[i] * dt_s)) / dt_s
        st[ST_S, i] += (0.5 * (st[ST_U, i] + ctq[i]) + st[ST_R, i]) * dt_s
        st[ST_U, i] = ctq[i]
        st[ST_R, i] = kd * (p - st[ST_P0, i] - st[ST_S, i])


@njit
def pd_gravity(mi, mf, grav, q_ref, dq_ref, theta, dtheta, K, kp, kd, fr, vec, mat, g, out):
    """Motor-side PD with gravity compensation: theta_ref = q_ref + K^-1 g(q_ref);
    out = g + kp (theta_ref - theta) + kd (dq_ref - theta')."""
    rbd.gravity(mi, mf, grav, q_ref, fr, vec, mat, g)
    for j in range(out.shape[0]):
        out[j] = g[j] + kp[j] * ((q_ref[j] + g[j] / K[j]) - theta[j]) + kd[j] * (dq_ref[j] - dtheta[j])


@njit
def _cause(causes, fs, code, joint):
    k = fs[FS_N_CAUSES]
    if k < causes.shape[0]:
        causes[k, 0] = code
        causes[k, 1] = joint
        fs[FS_N_CAUSES] = k + 1


@njit
def _raise(fs, code, joint):
    if fs[FS_RAISED] == 0:
        fs[FS_RAISED] = code
        fs[FS_RAISED_JOINT] = joint


# gather's counts (g)
G_META, G_BLOB, G_HOST, G_RX, G_LATE, G_FOREIGN = range(6)
G_LEN = 6
STREAM_HOST, STREAM_NONE = -1, -2  # stream_of: a host request; a frame the core does not take


@njit
def gather(count, rows, data, late, stream_of, n, meta, blob, host, g):
    """Sort a tick's received frames (rows of wire.ROW_*, payload rows, late flags) for `front`: the late
    ones first, each joint stream's frame as (stream, length) in meta with its payload appended to blob;
    a late sensor frame as stream 2n + j; host requests' row indices into host; the rest counted as
    foreign (error, remote and extended frames, IDs the core does not take). g: the counts."""
    nm = 0
    off = 0
    nh = 0
    rx = 0
    n_late = 0
    foreign = 0
    for p in range(2):
        for i in range(count):
            is_late = late[i] != 0
            if is_late != (p == 0):
                continue
            fid = rows[i, wire.ROW_FID]
            k = STREAM_NONE
            if 0 <= fid < stream_of.shape[0] and rows[i, wire.ROW_EXT] == 0 and rows[i, wire.ROW_REMOTE] == 0:
                k = stream_of[fid]
            length = rows[i, wire.ROW_N]
            if is_late:
                n_late += 1
                if not 0 <= k < n:
                    continue
                k += 2 * n
            else:
                rx += 1
                if k == STREAM_NONE:
                    foreign += 1
                    continue
                if k == STREAM_HOST:
                    host[nh] = i
                    nh += 1
                    continue
            meta[2 * nm] = k
            meta[2 * nm + 1] = length
            nm += 1
            for b in range(length):
                blob[off + b] = data[i, b]
            off += length
    g[G_META], g[G_BLOB], g[G_HOST], g[G_RX], g[G_LATE], g[G_FOREIGN] = nm, off, nh, rx, n_late, foreign


@njit
def front_rows(count, rows, data, late, stream_of, meta, blob, host, g, sens_li, sens_lf, aux_li, aux_lf, crc, mon,
               ji, jf, fs, ff, codes, e2e_codes, q, dq, theta, dtheta, phys, q_meas, theta_meas, causes):
    """gather, then front on what it sorted: the receive of a tick in one call."""
    n = ji.shape[0]
    gather(count, rows, data, late, stream_of, n, meta, blob, host, g)
    front(meta[:2 * g[G_META]], blob[:g[G_BLOB]], sens_li, sens_lf, aux_li, aux_lf, crc, mon, ji, jf, fs, ff, codes,
          e2e_codes, q, dq, theta, dtheta, phys, q_meas, theta_meas, causes)


@njit
def front(meta, blob, sens_li, sens_lf, aux_li, aux_lf, crc, mon, ji, jf, fs, ff, codes, e2e_codes,
          q, dq, theta, dtheta, phys, q_meas, theta_meas, causes):
    """The tick up to the fault decision: receive, supervise the streams, measure, check every fault.

    meta: (stream, length) per frame in arrival order, late frames first; stream j is joint j's
    JOINT_SENSORS, n + j its JOINT_AUX, 2n + j a late JOINT_SENSORS (E2E-checked, data unused).
    blob: their payloads back to back. q .. dtheta: the estimates of the last tick. Writes ji, mon,
    fs (rejected, bad frames, the causes' count, the first condition that raises a fault now) and,
    once every joint has been heard (fs[FS_MEASURED] = 1), q_meas and theta_meas."""
    n = ji.shape[0]
    for j in range(n):
        ji[j, FRESH] = 0
        ji[j, SG_FRESH] = 0
    off = 0
    for i in range(meta.shape[0] // 2):
        stream, length = meta[2 * i], meta[2 * i + 1]
        data = blob[off:off + length]
        off += length
        late = stream >= 2 * n
        row = stream - 2 * n if late else stream
        j = row % n
        aux = row >= n
        if aux:
            ji[j, AUX_AGE] = 0  # the stream is alive (a bad frame is the monitor's business)
            ok = wire.unpack(aux_li, aux_lf, fs[FS_AUX_LEN], True, crc[row], data, length, phys)
        else:
            ok = wire.unpack(sens_li, sens_lf, fs[FS_SENS_LEN], True, crc[row], data, length, phys)
        if ok != wire.OK:
            fs[FS_FRAMES_BAD] += 1
            fs[FS_REJECTED] = 1
            em.monitor_report(mon, row, np.int64(em.R_CRC if ok == wire.BAD_CRC else em.R_LENGTH))
            continue
        result = em.monitor_accept(mon, row, int(phys[0]))
        if result != em.R_OK and result != em.R_OK_SOME_LOST:  # counted by the monitor
            fs[FS_FRAMES_BAD] += 1
            fs[FS_REJECTED] = 1
            continue
        if late:
            continue
        if aux:
            ji[j, SG_ADC] = int(phys[1])
            ji[j, SG_FRESH] = 1
            if phys[2] != 0.0 or phys[3] != 0.0 or phys[4] != 0.0 or phys[5] != 0.0:
                ji[j, DRV_FAULT] = 1
        else:
            # the sensor frame is the module's latest word on its latched faults (the aux frame's detail
            # bits come at a tenth of the rate)
            ji[j, MOTOR_RAW] = int(phys[1])
            ji[j, LINK_RAW] = int(phys[2])
            ji[j, ENC_ERR] = 1 if (phys[3] != 0.0 or phys[4] != 0.0) else 0
            ji[j, DRV_FAULT] = 1 if phys[5] != 0.0 else 0
            ji[j, FRESH] = 1
    anyone = False
    every = True
    for j in range(n):
        if ji[j, FRESH]:
            ji[j, MISSING] = 0
            ji[j, EVER] = 1
        anyone = anyone or ji[j, EVER] != 0
        every = every and ji[j, EVER] != 0
    for j in range(n):
        if not ji[j, FRESH]:
            ji[j, MISSING] += 1
            if not anyone and fs[FS_INIT]:
                ji[j, MISSING] = 0  # nothing to miss before the bus is up; once any module talks, a silent one is
    worst = 0
    for j in range(n):
        if ji[j, MISSING] > worst:
            worst = ji[j, MISSING]
    fs[FS_MAX_MISSING] = worst  # the longest silence, for the detection's gate
    period = fs[FS_AUX_PERIOD]
    if fs[FS_AUX_STREAM] and every:
        # a JOINT_AUX stream that falls silent is a missing frame each period it owes, so e2e_error_limit
        # silent periods trip AUX_TIMEOUT: strain-gauge, current and temperature supervision never stop quietly
        for j in range(n):
            ji[j, AUX_AGE] += 1
            if ji[j, AUX_AGE] > period + AUX_SLACK_TICKS:
                em.monitor_report(mon, n + j, np.int64(em.R_MISSING))
                fs[FS_REJECTED] = 1
                ji[j, AUX_AGE] -= period
    fs[FS_MEASURED] = 1 if every else 0
    if every:
        for j in range(n):
            if ji[j, FRESH]:
                raw = ji[j, MOTOR_RAW]
                prev = ji[j, PREV_RAW]
                if prev < 0:
                    # first reading after start/reset: the counter is within half its modulo of its zero reference
                    d = (raw - ji[j, MOTOR_ZERO]) % MOTOR_MOD
                    ji[j, ACC] = d - MOTOR_MOD if d >= MOTOR_HALF else d
                else:
                    d = (raw - prev) % MOTOR_MOD
                    ji[j, ACC] += d - MOTOR_MOD if d >= MOTOR_HALF else d
                ji[j, PREV_RAW] = raw
            theta_meas[j] = ji[j, ACC] * jf[j, JF_MOTOR_SCALE]
            q_meas[j] = link_angle(float(ji[j, LINK_RAW]), jf[j, JF_LINK_SCALE], jf[j, JF_LINK_OFFSET],
                                   jf[j, JF_CENTRE])
            if jf[j, JF_MULTITURN] != 0.0:
                # a range of more than one turn: the single-turn reading in the turn the rotor is in (the
                # rotor counter is counted from its zero reference since start-up, and the spring's
                # deflection is far below half a turn), as a multi-turn encoder counts turns from a known start
                q_meas[j] += TWO_PI * math.floor((theta_meas[j] - q_meas[j]) / TWO_PI + 0.5)
    # ---- the fault checks (joint_firmware/faults.py has the table); each runs every tick, in FAULT too
    fs[FS_N_CAUSES] = 0
    fs[FS_RAISED] = 0
    fs[FS_RAISED_JOINT] = 0
    timeout = fs[FS_TIMEOUT]
    started = fs[FS_INIT] == 0 or anyone
    suspect = fs[FS_REJECTED] != 0
    for j in range(n):
        if ji[j, ENC_ERR] or ji[j, DRV_FAULT] or (started and ji[j, MISSING] > 0) \
                or (fs[FS_AUX_STREAM] and ji[j, AUX_AGE] > period):
            suspect = True
    if suspect:
        for j in range(n):
            for row in (j, n + j):
                if mon[row, em.M_CBAD]:
                    code = e2e_codes[mon[row, em.M_LERR]]
                    _cause(causes, fs, code, j + 1)
                    if mon[row, em.M_TRIP]:
                        _raise(fs, code, j + 1)
            if started and ji[j, MISSING] > 0:
                _cause(causes, fs, codes[C_TIMEOUT], j + 1)
                if ji[j, MISSING] >= timeout:
                    _raise(fs, codes[C_TIMEOUT], j + 1)
            if ji[j, ENC_ERR]:
                _cause(causes, fs, codes[C_ENCODER], j + 1)
                _raise(fs, codes[C_ENCODER], j + 1)
            if ji[j, DRV_FAULT]:
                _cause(causes, fs, codes[C_DRIVER], j + 1)
                _raise(fs, codes[C_DRIVER], j + 1)
    tick = fs[FS_TICK]
    valid = fs[FS_SENSORS_VALID] != 0
    if every:
        if valid:
            # jump against the prediction, so fast but smooth motion is not a jump; a joint without a
            # fresh frame holds its last reading: no jump
            jump, dt = ff[FF_JUMP], ff[FF_DT]
            for j in range(n):
                if ji[j, FRESH] and (abs(q_meas[j] - (q[j] + dq[j] * dt)) > jump
                                     or abs(theta_meas[j] - (theta[j] + dtheta[j] * dt)) > jump):
                    ji[j, LAST_JUMP] = tick
                    _raise(fs, codes[C_JUMP], j + 1)
        for j in range(n):
            last = ji[j, LAST_JUMP]
            if last >= 0 and tick - last < ENCODER_QUIET_TICKS:
                _cause(causes, fs, codes[C_JUMP], j + 1)
        for j in range(n):
            if abs(theta_meas[j] - q_meas[j]) > ff[FF_DEFLECTION]:
                _cause(causes, fs, codes[C_DEFLECTION], j + 1)
                _raise(fs, codes[C_DEFLECTION], j + 1)
    if fs[FS_SG_CHECK]:
        for j in range(n):
            adc = ji[j, SG_ADC]
            if jf[j, JF_SG_GAIN] <= 0 or adc < 0:
                continue
            tau_sg = (adc - jf[j, JF_SG_OFFSET]) / jf[j, JF_SG_GAIN]
            # the double-encoder torque of the instant the gauge was sampled (the modules sample both at
            # once): this tick's angles, the last tick's deflection rate
            tau_enc = jf[j, JF_STIFFNESS] * (theta_meas[j] - q_meas[j]) \
                + jf[j, JF_DAMPING] * (dtheta[j] - dq[j])
            rail = adc <= 0 or adc >= SG_RAIL_HIGH
            if ji[j, SG_FRESH]:
                # a rail reading means "at least full scale": saturation when the encoders see that load
                # (a stiff impact on a wrist joint), a broken wire when they do not
                ji[j, SG_SAT] = 1 if rail and valid and (tau_enc >= tau_sg - ff[FF_PLAUSIBILITY] if adc > 0
                                                         else tau_enc <= tau_sg + ff[FF_PLAUSIBILITY]) else 0
            if rail and ji[j, SG_SAT]:
                ji[j, SG_BAD] = 0  # unused, as every rail reading is
                continue
            if ji[j, SG_FRESH] and valid and not rail:
                ji[j, SG_BAD] = ji[j, SG_BAD] + 1 if abs(tau_sg - tau_enc) > ff[FF_PLAUSIBILITY] else 0
            if rail or ji[j, SG_BAD]:
                _cause(causes, fs, codes[C_TORQUE], j + 1)
                if rail or ji[j, SG_BAD] >= SG_PLAUSIBILITY_SAMPLES:
                    _raise(fs, codes[C_TORQUE], j + 1)


@njit
def encode_commands(tau, enable, brake, reset, alive, fd, li, lf, length, crc, phys, out):
    """This tick's command frames into the rows of out: one JOINT_CMD_FD (fd) or a JOINT_CMD_j per joint,
    each with its alive counter (alive[0] for FD, alive[j] per joint, advanced here) and CRC. A torque that
    is not a number drives nothing: every joint goes disabled at zero torque. Returns the mask of the
    torque signals sent clipped (non-zero: count one saturation)."""
    n = tau.shape[0]
    en = enable
    for j in range(n):
        if tau[j] != tau[j]:
            en = 0
    if fd:
        for k in range(phys.shape[0]):
            phys[k] = 0.0
        for j in range(n):
            phys[j] = tau[j] if en else 0.0
            phys[FD_JOINTS + j] = en
            phys[2 * FD_JOINTS + j] = brake
            phys[3 * FD_JOINTS + j] = reset
        phys[4 * FD_JOINTS] = alive[0]
        alive[0] = (alive[0] + 1) % e2e.ALIVE_MODULO
        return wire.pack(li, lf, length, np.bool_(True), crc[0], phys, out[0]) | (1 if en != enable else 0)
    mask = 0 if en == enable else 1
    for j in range(n):
        phys[0] = tau[j] if en else 0.0
        phys[1] = en
        phys[2] = brake
        phys[3] = reset
        phys[4] = alive[j]
        alive[j] = (alive[j] + 1) % e2e.ALIVE_MODULO
        mask |= wire.pack(li, lf, length, np.bool_(True), crc[j], phys, out[j])
    return mask


@njit
def command_tick(target, enable, brake, reset, tau_prev, tau_max, dtau_max, dt_s, rate_limited, pending, tau_out,
                 alive, fd, li, lf, length, crc, phys, out, ids, tx_ids, tx_len, tx_fd, tx_data, tx_count, flags):
    """The end of a control tick in one call: the torque and rate limits (limit_torque, when the drives are
    enabled and the brake released; else zero torque), the command frames (encode_commands) and their rows
    after the tick's others (wire.put_rows). flags[0] <- whether the brake release still waits, flags[1]
    <- whether a torque was sent clipped. Returns the new frame count."""
    if enable and not brake:
        flags[0] = 1 if limit_torque(target, tau_prev, tau_max, dtau_max, dt_s, rate_limited, pending, tau_out) else 0
        if pending:
            brake = 1  # the brake holds while the rate-limited torque builds up to the holding torque
    else:
        flags[0] = 1 if pending else 0
        for j in range(tau_out.shape[0]):
            tau_out[j] = 0.0
    flags[1] = 1 if encode_commands(tau_out, enable, brake, reset, alive, fd, li, lf, length, crc, phys, out) else 0
    return wire.put_rows(tx_ids, tx_len, tx_fd, tx_data, tx_count, ids, out, 1 if fd else 0)


@njit
def encode_telemetry(r, tau_J, q, dq, ji, li, lf, length, protected, crc, phys, out):
    """The TELEM_JOINT_j frames into the rows of out; returns the mask of the signals sent clipped."""
    mask = 0
    for j in range(r.shape[0]):
        phys[0] = r[j]
        phys[1] = tau_J[j]
        phys[2] = q[j]
        phys[3] = dq[j]
        phys[4] = 0.0 if ji[j, FRESH] else 1.0
        mask |= wire.pack(li, lf, length, protected, crc[j], phys, out[j])
    return mask


# est: the estimates `sense` writes, a row each: tau_J is the observer's joint torque, TAU_ENC the
# double-encoder one (K (theta - q) + D (theta' - q')), SG_BIAS the strain-gauge fusion's correction
EST_Q, EST_DQ, EST_THETA, EST_DTHETA, EST_TAU_J, EST_TAU_ENC, EST_SG_BIAS = range(7)
EST_ROWS = 7


@njit
def sense(first, obs_reset, F, Kss, x, z, pred, q_meas, theta_meas, ji, jf, sg_alpha, sg_max, stiffness, damping,
          est, mi, mf, grav, k_obs, fric, dt_s, fr, vec, mat, M, st, ctq):
    """Estimation and the observer for one tick, from the measured angles (kernels.front).

    The Kalman filter starts at the readings (first), else predicts and corrects: a joint without a fresh
    frame has its first missed cycle predicted (zero innovation: one tick of the constant-acceleration
    model) and from the second on holds its last good reading at rest, so a joint that stays silent is
    never extrapolated. tau_J = K (theta - q) + D (theta' - q'): the spring from the measured (not
    filtered) angles, the double-encoder measurement itself, and its damping from the estimated rates.
    With sg_alpha > 0 the strain gauge corrects it at low frequency: on each fresh, plausible reading
    the correction b follows tau_SG - tau_enc through a first-order filter (b = tau_SG - K (theta - q) at
    the first reading), bounded by +-sg_max, and tau_J = tau_enc + b. The observer starts over at (q, q')
    when obs_reset."""
    n = q_meas.shape[0]
    for j in range(n):
        z[j] = q_meas[j]
        z[n + j] = theta_meas[j]
    if first:
        for c in range(2 * n):
            x[0, c] = z[c]
            x[1, c] = 0.0
            x[2, c] = 0.0
    else:
        all_fresh = True
        for j in range(n):
            if not ji[j, FRESH]:
                all_fresh = False
        if not all_fresh:
            estimator_predict(F, x, pred)
            for j in range(n):
                if not ji[j, FRESH] and ji[j, MISSING] <= 1:
                    z[j] = pred[j]
                    z[n + j] = pred[n + j]
        estimator_step(F, Kss, x, z)
        if not all_fresh:
            for j in range(n):
                if not ji[j, FRESH] and ji[j, MISSING] > 1:
                    for c in (j, n + j):
                        x[0, c] = z[c]
                        x[1, c] = 0.0
                        x[2, c] = 0.0
    for j in range(n):
        est[EST_Q, j] = x[0, j]
        est[EST_DQ, j] = x[1, j]
        est[EST_THETA, j] = x[0, n + j]
        est[EST_DTHETA, j] = x[1, n + j]
        tau_enc = stiffness[j] * (theta_meas[j] - q_meas[j]) + damping[j] * (x[1, n + j] - x[1, j])
        est[EST_TAU_ENC, j] = tau_enc
        if sg_alpha > 0.0:
            adc = ji[j, SG_ADC]
            if ji[j, SG_FRESH] and ji[j, SG_BAD] == 0 and jf[j, JF_SG_GAIN] > 0.0 and 0 < adc < SG_RAIL_HIGH:
                tau_sg = (adc - jf[j, JF_SG_OFFSET]) / jf[j, JF_SG_GAIN]
                if ji[j, SG_FUSED] == 0:  # the first reading, against the spring alone: the rates still settle
                    est[EST_SG_BIAS, j] = tau_sg - stiffness[j] * (theta_meas[j] - q_meas[j])
                    ji[j, SG_FUSED] = 1
                else:
                    est[EST_SG_BIAS, j] += sg_alpha * (tau_sg - tau_enc - est[EST_SG_BIAS, j])
                # bounded: a drifting gauge (the plausibility check allows it 15 Nm by default) moves r by sg_max
                est[EST_SG_BIAS, j] = min(sg_max, max(-sg_max, est[EST_SG_BIAS, j]))
            est[EST_TAU_J, j] = tau_enc + est[EST_SG_BIAS, j]
        else:
            est[EST_TAU_J, j] = tau_enc
    if obs_reset:
        observer_reset(mi, mf, grav, q_meas, est[EST_DQ], est[EST_TAU_J], fric, fr, vec, mat, M, st, ctq)
    else:
        observer_step(mi, mf, grav, k_obs, fric, dt_s, q_meas, est[EST_DQ], est[EST_TAU_J], fr, vec, mat, M, st,
                      ctq)


# det: the detector's counters per joint (int64 rows); det_out: contact mask, collision mask, isolated link,
# first colliding joint
DET_UP_C, DET_UP_X, DET_DOWN_C, DET_CONTACT = range(4)


@njit
def detect(r, c_thr, x_thr, debounce, isolation_fraction, det, det_out):
    """Debounced two-level detection per joint and the isolation bound (joint_firmware/detection.py)."""
    n = r.shape[0]
    cmask = 0
    xmask = 0
    for j in range(n):
        a = abs(r[j])
        if a > c_thr[j]:
            det[DET_UP_C, j] += 1
            det[DET_DOWN_C, j] = 0
        else:
            det[DET_UP_C, j] = 0
            det[DET_DOWN_C, j] += 1
        det[DET_UP_X, j] = det[DET_UP_X, j] + 1 if a > x_thr[j] else 0
        on = (det[DET_CONTACT, j] != 0 or det[DET_UP_C, j] >= debounce) and det[DET_DOWN_C, j] < debounce
        det[DET_CONTACT, j] = 1 if on else 0
        if on:
            cmask |= 1 << j
        if det[DET_UP_X, j] >= debounce:
            xmask |= 1 << j
    isolated = 0
    first = 0
    if cmask or xmask:
        for j in range(n - 1, -1, -1):
            if abs(r[j]) > isolation_fraction * c_thr[j]:
                isolated = j + 1
                break
    if xmask:
        # the colliding joint with the largest residual/threshold ratio (the first on a tie)
        best = -1.0
        for j in range(n):
            if xmask >> j & 1 and abs(r[j]) / x_thr[j] > best:
                best = abs(r[j]) / x_thr[j]
                first = j + 1
    det_out[0] = cmask
    det_out[1] = xmask
    det_out[2] = isolated
    det_out[3] = first


@njit
def limit_torque(target, tau_prev, tau_max, dtau_max, dt_s, rate_limited, release_pending, tau_out):
    """The torque and torque-rate limits per joint into tau_out; a reflex (not rate_limited) acts at once.
    Returns whether the brake release still waits: while it does, the brake holds until the rate-limited
    torque is within 0.5 Nm of the (torque-limited) target."""
    worst = 0.0
    for j in range(target.shape[0]):
        hi = tau_max[j]
        x = target[j]
        limited = hi if x > hi else (-hi if x < -hi else x)
        if rate_limited:
            step = dtau_max[j] * dt_s
            d = limited - tau_prev[j]
            tau_out[j] = tau_prev[j] + (step if d > step else (-step if d < -step else d))
        else:
            tau_out[j] = limited
        gap = abs(limited - tau_out[j])
        if gap > worst or gap != gap:
            worst = gap if gap == gap else math.inf
    return release_pending and not worst < 0.5


@njit
def flange_wrench(mi, mf, q, r, fr, vec, mat, J, A, out):
    """The external wrench at the last body's frame origin (the flange) that explains the residual r in
    least squares, as Franka's Cartesian collision thresholds estimate it: J^T w = r with J (6, n) the
    flange's [linear; angular] velocity per joint rate, w = (J J^T + eps I)^-1 J r (damped, so that an
    arm of fewer than 6 joints gets the least-norm wrench). out: [force (3), moment about the flange (3),
    |force|, |moment|]."""
    rbd.placements(mi, mf, q, fr, vec, mat)
    n = q.shape[0]
    last = n - 1
    px, py, pz = fr[last, 9], fr[last, 10], fr[last, 11]
    for c in range(n):
        for k in range(6):
            J[k, c] = 0.0
    j = last
    while j >= 0:
        s = vec[j, rbd.S]
        J[0, j] = s[0] + s[4] * pz - s[5] * py
        J[1, j] = s[1] + s[5] * px - s[3] * pz
        J[2, j] = s[2] + s[3] * py - s[4] * px
        J[3, j] = s[3]
        J[4, j] = s[4]
        J[5, j] = s[5]
        j = mi[j]
    # A = [J J^T + eps I | J r], then Gauss-Jordan elimination with partial pivoting
    for a in range(6):
        for b in range(6):
            acc = 0.0
            for c in range(n):
                acc += J[a, c] * J[b, c]
            A[a, b] = acc + (1e-9 if a == b else 0.0)
        acc = 0.0
        for c in range(n):
            acc += J[a, c] * r[c]
        A[a, 6] = acc
    for col in range(6):
        piv = col
        for row in range(col + 1, 6):
            if abs(A[row, col]) > abs(A[piv, col]):
                piv = row
        if piv != col:
            for k in range(7):
                A[col, k], A[piv, k] = A[piv, k], A[col, k]
        d = A[col, col]
        for k in range(col, 7):
            A[col, k] /= d
        for row in range(6):
            if row != col:
                f = A[row, col]
                if f != 0.0:
                    for k in range(col, 7):
                        A[row, k] -= f * A[col, k]
    for k in range(6):
        out[k] = A[k, 6]
    out[6] = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    out[7] = math.sqrt(out[3] * out[3] + out[4] * out[4] + out[5] * out[5])


@njit
def pfl_scale(mi, mf, q_ref, dq_ref, fr, vec, mat, M, L, J, y, force_N, stiffness_N_m, region_mass_kg):
    """Power and force limiting: the largest time scale (at most 1) at which every link frame origin, moving
    along the profile at (q_ref, dq_ref), stays at or under ISO/TS 15066's permissible speed against the
    region (its transient force, stiffness and mass) for the robot's effective mass at that point along its
    motion, 1 / (u^T J M^-1 J^T u) on the firmware's own model (u the point's direction of motion; M^-1
    through M's Cholesky factor L, so that u^T J M^-1 J^T u = |L^-1 J^T u|^2)."""
    rbd.crba(mi, mf, q_ref, fr, vec, mat, M)
    n = q_ref.shape[0]
    for i in range(n):  # Cholesky, M = L L^T (M is symmetric positive definite)
        for j in range(i + 1):
            acc = M[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = math.sqrt(acc) if i == j else acc / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0
    scale = 1.0
    for b in range(n):
        rbd.point_jacobian(mi, vec, b, fr[b, 9], fr[b, 10], fr[b, 11], J)
        vx, vy, vz = 0.0, 0.0, 0.0
        for c in range(n):
            vx += J[0, c] * dq_ref[c]
            vy += J[1, c] * dq_ref[c]
            vz += J[2, c] * dq_ref[c]
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed < 1e-9:
            continue
        ux, uy, uz = vx / speed, vy / speed, vz / speed
        inv_mass = 0.0
        for i in range(n):  # y = L^-1 J^T u, forward substitution
            acc = J[0, i] * ux + J[1, i] * uy + J[2, i] * uz
            for k in range(i):
                acc -= L[i, k] * y[k]
            y[i] = acc / L[i, i]
            inv_mass += y[i] * y[i]
        v_max = permissible_speed(force_N, stiffness_N_m, region_mass_kg, 1.0 / inv_mass)
        if v_max / speed < scale:
            scale = v_max / speed
    return scale


# how far quiet_tick went: the receive only, the sensing too (detection gated off), the detection too (it
# found something), or the whole tick
QT_RECEIVED, QT_SENSED, QT_DETECTED, QT_DONE = range(4)


@njit
def _bits(mask):
    """How many bits of mask are set."""
    n = 0
    while mask:
        n += mask & 1
        mask >>= 1
    return n


# TELEM_STATE's signals (core.TELEM_STATE_SIGNALS) of which the quiet tick writes the one its control sets
TS_PHASE_ACCEL = 5


@njit
def pack_sync(tick, li, lf, length, protected, crc, phys, out):
    """The SYNC payload opening cycle `tick` (SYNC_TICK, its low 16 bits, then the values already in phys) into
    out: what the core sends first each cycle (Firmware.sync_row, and the loop's one calls)."""
    phys[0] = tick & 0xFFFF
    wire.pack(li, lf, length, protected, crc, phys, out)


@njit
def telemetry_frames(ts_li, ts_lf, ts_length, ts_protected, ts_crc, ts_phys, ts_out, ts_ids, r, tau_J, q, dq, ji,
                     tl_li, tl_lf, tl_length, tl_protected, tl_crc, tl_phys, tl_out, tl_ids, tx_ids, tx_len, tx_fd,
                     tx_data, tx_count, fd, flags):
    """The state telemetry (TELEM_STATE, its values in ts_phys) and the TELEM_JOINT_j frames (encode_telemetry)
    appended to the tick's frame rows from row tx_count on; returns the new count, and leaves in flags[4] how
    many signals went clipped (each counts as a saturated value)."""
    clipped = _bits(wire.pack(ts_li, ts_lf, ts_length, ts_protected, ts_crc, ts_phys, ts_out[0]))
    tx_count = wire.put_rows(tx_ids, tx_len, tx_fd, tx_data, tx_count, ts_ids, ts_out, fd)
    clipped += _bits(encode_telemetry(r, tau_J, q, dq, ji, tl_li, tl_lf, tl_length, tl_protected, tl_crc, tl_phys,
                                      tl_out))
    flags[4] = clipped
    return wire.put_rows(tx_ids, tx_len, tx_fd, tx_data, tx_count, tl_ids, tl_out, fd)


@njit
def quiet_tick(count, rows, data, late, meta, blob, host, sg_alpha, sg_max, k_obs, timeout, c_thr, x_thr, debounce,
               isolation_fraction, q0, q1, hold, hold_q, brake, kp, kd, tau_prev, tau_max, dtau_max, pending, out,
               telem, b):
    """The firmware's tick of a moving or standing arm on which nothing happens, in one call: the receive
    (front_rows), sensing and the observer (sense), detection (detect), the trajectory (sample_profile),
    the PD with gravity (pd_gravity), the command frames (command_tick) and, with telem, the telemetry
    (telemetry_frames, TELEM_STATE's values but the acceleration phase set beforehand), as Firmware._tick
    runs them one by one. b: the fixed arrays (a quietbag.QuietBag); out: the tick's fresh rows q_ref,
    dq_ref, ddq_ref, target, tau_out. The caller takes this path only for an enabled arm (OPERATIONAL,
    CONTACT or HOLD) whose estimator and observer run, with no episode open (no contact, collision or
    isolation), no reset pending and no heartbeat due to lapse; it stops, returning how far it got, at
    whatever needs the Python side: a host request, a fault raised, a tick without a measurement
    (QT_RECEIVED), the detection gated off by a silent joint (QT_SENSED), a detection that found something
    (QT_DETECTED). QT_DONE: the tick's frame count in flags[2]. hold: the arm in HOLD, the PD holding hold_q
    (the trajectory's clock stands still), brake: the brake engaged meanwhile (a STOP reaction's hold)."""
    front_rows(count, rows, data, late, b.stream_of, meta, blob, host, b.g, b.sens_li, b.sens_lf, b.aux_li, b.aux_lf,
               b.crc, b.mon, b.ji, b.jf, b.fs, b.ff, b.codes, b.e2e_codes, b.q, b.dq, b.theta, b.dtheta, b.phys,
               b.q_meas, b.theta_meas, b.causes)
    g, fs, flags = b.g, b.fs, b.flags
    if g[G_HOST] != 0 or fs[FS_RAISED] != 0 or fs[FS_MEASURED] == 0:
        return QT_RECEIVED
    # typed values, not literals, here and below: a literal argument compiles its callee once more
    sense(np.bool_(False), np.bool_(False), b.F, b.Kss, b.x, b.z, b.pred, b.q_meas, b.theta_meas, b.ji, b.jf,
          sg_alpha, sg_max, b.stiffness, b.damping, b.est, b.mi, b.mf, b.grav, k_obs, b.fric, b.dt_s, b.fr, b.vec,
          b.mat, b.M, b.obs_st, b.ctq)
    if fs[FS_MAX_MISSING] >= timeout:
        return QT_SENSED
    det_out = b.det_out
    detect(b.obs_st[ST_R], c_thr, x_thr, debounce, isolation_fraction, b.det, det_out)
    if det_out[0] != 0 or det_out[1] != 0 or det_out[2] != 0 or det_out[3] != 0:
        return QT_DETECTED
    q_ref, dq_ref, ddq_ref, target, tau_out = out[0], out[1], out[2], out[3], out[4]
    if hold:
        for j in range(q_ref.shape[0]):
            q_ref[j], dq_ref[j], ddq_ref[j] = hold_q[j], 0.0, 0.0
        flags[3] = 0
    else:
        flags[3] = 1 if sample_profile(b.tr, q0, q1, b.dt_s, q_ref, dq_ref, ddq_ref) else 0
    pd_gravity(b.mi, b.mf, b.grav, q_ref, dq_ref, b.theta, b.dtheta, b.stiffness, kp, kd, b.cfr, b.cvec, b.cmat, b.cg,
               target)
    m = command_tick(target, np.int64(1), np.int64(brake), np.int64(0), tau_prev, tau_max, dtau_max, b.dt_s,
                     np.bool_(True), pending, tau_out, b.alive, b.fd, b.li, b.lf, b.length, b.ccrc, b.cphys, b.cout,
                     b.ids, b.tx_ids, b.tx_len, b.tx_fd, b.tx_data, np.int64(0), flags)
    flags[4] = 0
    if telem:
        b.ts_phys[TS_PHASE_ACCEL] = flags[3]
        m = telemetry_frames(b.ts_li, b.ts_lf, b.ts_length, b.ts_protected, b.ts_crc, b.ts_phys, b.ts_out, b.ts_ids,
                             b.obs_st[ST_R], b.est[EST_TAU_J], b.est[EST_Q], b.est[EST_DQ], b.ji, b.tl_li, b.tl_lf,
                             b.tl_length, b.tl_protected, b.tl_crc, b.tl_phys, b.tl_out, b.tl_ids, b.tx_ids, b.tx_len,
                             b.tx_fd, b.tx_data, m, np.int64(1) if b.fd else np.int64(0), flags)
    flags[2] = m
    return QT_DONE


# ---- identification: the point force on one link's surface that best explains the residual
# best: misfit |r - J^T F| (Nm), the point's row, the force F (world, N)
ID_MISFIT, ID_POINT, ID_FX, ID_FY, ID_FZ = range(5)
ID_COLS = 5
ID_APPROACH_M_S = 0.01  # a surface point receding faster than this when the contact began did not meet the body


@njit
def _lever(mi, mf, q, body, point, direction, fr, vec, mat, J):
    """a = J_p^T direction at `point` of `body` (0-based; in its joint frame), the torques a newton along the
    world `direction` there makes, left in J's first row; returns a . a."""
    rbd.placements(mi, mf, q, fr, vec, mat)
    R = fr[body]
    lx, ly, lz = point[0], point[1], point[2]
    px = R[9] + R[0] * lx + R[1] * ly + R[2] * lz
    py = R[10] + R[3] * lx + R[4] * ly + R[5] * lz
    pz = R[11] + R[6] * lx + R[7] * ly + R[8] * lz
    rbd.point_jacobian(mi, vec, body, px, py, pz, J)
    den = 0.0
    for c in range(q.shape[0]):
        a = J[0, c] * direction[0] + J[1, c] * direction[1] + J[2, c] * direction[2]
        J[0, c] = a  # column c is done with: its first row keeps a
        den += a * a
    return den


@njit
def point_force_along(mi, mf, q, r, body, point, direction, fr, vec, mat, J):
    """The force along the world direction `direction` (a unit vector) at `point` of `body` (0-based; in its
    joint frame) that explains r best: (a . r) / (a . a) with a = J_p^T direction, the torques a newton there
    makes. 0 where a newton there moves no joint (|a| < 1 mm): no torque, no evidence."""
    den = _lever(mi, mf, q, body, point, direction, fr, vec, mat, J)
    num = 0.0
    for c in range(q.shape[0]):
        num += J[0, c] * r[c]
    return num / den if den > 1e-6 else 0.0


# contact_force: the residuals it looks at, r of the fitted sample's tick s from s - RS_BEFORE to s + RS_AFTER
# (rows 0 to RS_ROWS - 1); the force is a FORCE_SPAN-tick mean, centred FORCE_LOOKBACK to 0 ticks before s
RS_BEFORE, RS_AFTER = HIST_TICKS, 2
RS_ROWS = RS_BEFORE + 1 + RS_AFTER
FORCE_SPAN, FORCE_LOOKBACK = 5, 4
# the instant a FORCE_SPAN mean centred on tick c describes: c - FORCE_LAG_TICKS (tick c's sample is of the
# plant at tick c's SYNC; its momentum change is over the tick before, and the rate estimate lags it by
# about half a tick more; measured on 16 runs of the identification campaign: the residual's one-tick
# prediction fits the plant's external torque best 2.0 to 2.25 plant ticks before the residual's tick;
# docs/FIRMWARE.md, and the campaign's force figures, which compare at that instant)
FORCE_LAG_TICKS = 1


@njit
def contact_force(mi, mf, q, rs, rows, gamma, body, point, direction, fr, vec, mat, J, out):
    """How much of the identified contact's force the observer's lag hid, along `direction` at `point` of
    `body`: the discrete observer r_k = r_k-1 + gamma (tau_k - r_k-1) (gamma = K_d dt per joint) inverted over
    FORCE_SPAN ticks gives the mean external torque over them exactly,
        mean tau = (sum of r_c-3 .. r_c+1 + (r_c+2 - r_c-3) / gamma) / FORCE_SPAN,
    without differencing single ticks (the residual's noise over one tick, divided by gamma, is tens of
    newtons at a distal point). rs: the residuals around the fitted sample (RS_* rows, the first `rows` of
    them valid). Of the centres FORCE_LOOKBACK to 0 ticks before the sample whose span is in rs, the one
    whose mean torque implies the largest force along `direction` at the point, (a . tau) / (a . a).
    out <- [that force N, centre's row in rs, the same for the fitted sample's residual itself];
    [0, -1, 0] when no centre's span is there or the point moves no joint."""
    out[0], out[1], out[2] = 0.0, -1.0, 0.0
    den = _lever(mi, mf, q, body, point, direction, fr, vec, mat, J)
    if den <= 1e-6:
        return
    n = q.shape[0]
    num = 0.0
    for j in range(n):
        num += J[0, j] * rs[RS_BEFORE, j]
    out[2] = num / den
    half = FORCE_SPAN // 2
    first = True
    for c in range(RS_BEFORE - FORCE_LOOKBACK, RS_BEFORE + 1):
        if c + half >= rows:
            break
        num = 0.0
        for j in range(n):
            s = 0.0
            for k in range(c - half - 1, c + half):
                s += rs[k, j]
            tau = (s + (rs[c + half, j] - rs[c - half - 1, j]) / gamma[j]) / FORCE_SPAN
            num += J[0, j] * tau
        f = num / den
        if first or f > out[0]:
            out[0], out[1] = f, float(c)
            first = False


@njit
def identify_link(mi, mf, q, dq, r, body, pts, nrm, p0, p1, mu, lam, fr, vec, mat, J, best):
    """Over the surface points p0:p1 of `body` (0-based; joint-frame points and outward normals), the point
    force F that best explains r = J_p^T F in least squares, F pushing into the surface within the friction
    cone |F_t| <= mu F_n (the unconstrained optimum projected on the cone: along the normal alone when it
    pulls). A point whose surface moved away from what it would have met (its velocity at dq, the link rates
    when the contact began, along the outward normal below -ID_APPROACH_M_S) is no contact point: on a moving
    arm this tells the side that met the body from the far side a force's line of action also crosses.
    lam (m^2): a prior on the force's size, (sigma_r / sigma_F)^2: each point's F minimises |r - J_p^T F|^2 +
    lam |F|^2, and the point taken is the one where that is least (the most likely point force, a Gaussian
    prior of scale sigma_F on F and residual noise sigma_r). On a link that moves fewer joints than a point
    force has unknowns, a whole family of points explains r exactly, down to points near a joint axis that
    need kilonewtons; the prior takes the one needing the least force. lam = 0: least squares alone.
    best <- that point's misfit |r - J_p^T F|, the point and F. Bounded work: p1 - p0 points, each a
    3-column Jacobian, a 3x3 solve and an n-vector misfit."""
    rbd.placements(mi, mf, q, fr, vec, mat)
    n = q.shape[0]
    R = fr[body]
    best[ID_MISFIT] = np.inf
    best[ID_POINT] = -1.0
    best[ID_FX], best[ID_FY], best[ID_FZ] = 0.0, 0.0, 0.0  # no point taken: no force
    best_score = np.inf
    for i in range(p0, p1):
        lx, ly, lz = pts[i, 0], pts[i, 1], pts[i, 2]
        px = R[9] + R[0] * lx + R[1] * ly + R[2] * lz
        py = R[10] + R[3] * lx + R[4] * ly + R[5] * lz
        pz = R[11] + R[6] * lx + R[7] * ly + R[8] * lz
        ux, uy, uz = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        # the inward direction in the world: minus the outward normal
        dx = -(R[0] * ux + R[1] * uy + R[2] * uz)
        dy = -(R[3] * ux + R[4] * uy + R[5] * uz)
        dz = -(R[6] * ux + R[7] * uy + R[8] * uz)
        rbd.point_jacobian(mi, vec, body, px, py, pz, J)
        approach = 0.0  # the point's velocity along its outward normal
        for c in range(n):
            approach -= (J[0, c] * dx + J[1, c] * dy + J[2, c] * dz) * dq[c]
        if approach < -ID_APPROACH_M_S:
            continue
        # normal equations (J J^T + lam + eps) F = J r, solved by Cramer's rule (3x3)
        a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
        for c in range(n):
            j0, j1, j2 = J[0, c], J[1, c], J[2, c]
            a00 += j0 * j0
            a01 += j0 * j1
            a02 += j0 * j2
            a11 += j1 * j1
            a12 += j1 * j2
            a22 += j2 * j2
            b0 += j0 * r[c]
            b1 += j1 * r[c]
            b2 += j2 * r[c]
        eps = 1e-9 * (a00 + a11 + a22) + 1e-12 + lam
        a00 += eps
        a11 += eps
        a22 += eps
        c00, c01, c02 = a11 * a22 - a12 * a12, a02 * a12 - a01 * a22, a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        fx = (c00 * b0 + c01 * b1 + c02 * b2) / det
        fy = (c01 * b0 + (a00 * a22 - a02 * a02) * b1 + (a02 * a01 - a00 * a12) * b2) / det
        fz = (c02 * b0 + (a01 * a02 - a00 * a12) * b1 + (a00 * a11 - a01 * a01) * b2) / det
        fn = fx * dx + fy * dy + fz * dz
        if fn <= 0.0:
            # it would pull: the best push along the normal alone (none if that pulls too)
            num = dx * b0 + dy * b1 + dz * b2
            den = 0.0
            for c in range(n):
                t = J[0, c] * dx + J[1, c] * dy + J[2, c] * dz
                den += t * t
            f = num / den if den > 1e-18 and num > 0.0 else 0.0
            fx, fy, fz = f * dx, f * dy, f * dz
        else:
            tx, ty, tz = fx - fn * dx, fy - fn * dy, fz - fn * dz
            tn = math.sqrt(tx * tx + ty * ty + tz * tz)
            if tn > mu * fn:
                k = mu * fn / tn
                fx, fy, fz = fn * dx + k * tx, fn * dy + k * ty, fn * dz + k * tz
        err = 0.0
        for c in range(n):
            e = r[c] - (J[0, c] * fx + J[1, c] * fy + J[2, c] * fz)
            err += e * e
        score = err + lam * (fx * fx + fy * fy + fz * fz)
        if score < best_score:
            best_score = score
            best[ID_MISFIT], best[ID_POINT] = math.sqrt(err), float(i)
            best[ID_FX], best[ID_FY], best[ID_FZ] = fx, fy, fz
