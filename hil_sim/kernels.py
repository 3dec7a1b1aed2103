"""The simulator's compiled kernels: the plant's whole control tick (RK4 substeps, springs, dampers,
friction, end stops, contacts and body regions, scripted loads, the command-delay switch, ground
truth), and the joint modules' sampling, frame packing, command handling and drivers.
`FlexibleJointPlant` (plant.py) and `JointElectronics` (electronics.py) prepare the flat arrays once and
name them.

Array layouts (built by plant.py; the column constants below are the one definition):
- pj (n, PJ_COLS): per joint K, D, B, link/motor viscous and Coulomb friction, q range
- pc (PC_LEN,): 1/v_smooth, end-stop stiffness and damping, end stops on, integrator (0 RK4, 1 Euler)
- ci (nc, 3) int: contact kind (0 plane, 1 sphere), body (0-based), state index of its body region or -1
- cf (nc, CF_COLS): offset in the body's joint frame, surface point or centre, normal, radius,
  stiffness, damping, return stiffness, return damping, region mass
- fi (nf, 3) int: load shape (0 step, 1 ramp, 2 pulse), joint (0-based) or -1, body or -1
- ff (nf, FF_COLS): start, amplitude, duration, offset, world direction
- x: state [P, V], P = (q, theta, body displacements), V their rates
- u (4, n): applied motor torque, rotor free (1) or braked (0); the pending ones
- sv (SV_LEN,): pending inputs (0/1), their delay into the tick
- ws (5, size): the four RK4 stage rows and the stage state; wn (2, n): link torque, ddq;
  wf (n + 1, 6): external spatial forces per body, then a point's state (p, v)
- truth_F (nc + nf, 3), truth_mag (nc + nf,), tau_ext (n,): ground truth after the tick
"""
from __future__ import annotations

import math

import numpy as np

from arm_description import rbd
from arm_description.jit import njit
from joint_firmware import e2e_monitor as em, kernels as fk, wire
from joint_firmware.kernels import FD_JOINTS

from . import canbus as cb

# pj columns
K_, D_, B_, FVL, FCL, FVM, FCM, QMIN, QMAX = range(9)
PJ_COLS = 9
# pc entries
INV_VS, K_STOP, D_STOP, END_STOPS, INTEGRATOR = range(5)
PC_LEN = 5
# ci columns
KIND, BODY, STATE = range(3)
PLANE, SPHERE = 0, 1
# cf columns
OFF = 0  # (3)
SURF = 3  # surface point or sphere centre (3)
NRM = 6  # outward normal (3)
RAD, KC, DC, KRET, DRET, MASS = 9, 10, 11, 12, 13, 14
CF_COLS = 15
# fi columns / shapes
SHAPE, FJOINT, FBODY = range(3)
STEP, RAMP, PULSE = range(3)
# ff columns
START, AMP, DUR, FOFF, FDIR = 0, 1, 2, 3, 6
FF_COLS = 9
# sv entries
PENDING, DELAY = range(2)
SV_LEN = 2


@njit(inline="always")
def load_value(fi, ff, k, t_s):
    """A scripted load's value at t_s (N or Nm)."""
    dt = t_s - ff[k, START]
    if dt < 0.0:
        return 0.0
    shape = fi[k, SHAPE]
    if shape == STEP:
        return ff[k, AMP]
    if shape == RAMP:
        d = ff[k, DUR]
        return ff[k, AMP] * min(1.0, dt / d) if d > 0.0 else ff[k, AMP]
    return ff[k, AMP] if dt < ff[k, DUR] else 0.0


@njit(inline="always")
def contact_force(ci, cf, c, x, npos, pt):
    """The pressing force along the normal of contact c at the point state pt (p, v), and the normal.

    Returns (f, nx, ny, nz); f <= 0 means no force (not touching, or separating faster than the spring
    pushes: the damper never pulls).
    """
    px, py, pz = pt[0], pt[1], pt[2]
    if ci[c, KIND] == SPHERE:
        dx, dy, dz = px - cf[c, SURF], py - cf[c, SURF + 1], pz - cf[c, SURF + 2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d > 1e-12:
            nx, ny, nz = dx / d, dy / d, dz / d
        else:
            nx, ny, nz = 0.0, 0.0, 1.0
        gap, ds = d - cf[c, RAD], 0.0
    else:
        nx, ny, nz = cf[c, NRM], cf[c, NRM + 1], cf[c, NRM + 2]
        kb = ci[c, STATE]
        s, ds = (x[kb], x[npos + kb]) if kb >= 0 else (0.0, 0.0)
        gap = (px - cf[c, SURF]) * nx + (py - cf[c, SURF + 1]) * ny + (pz - cf[c, SURF + 2]) * nz - s
    if gap >= 0.0:
        return 0.0, nx, ny, nz
    f = -cf[c, KC] * gap - cf[c, DC] * (pt[3] * nx + pt[4] * ny + pt[5] * nz - ds)
    return f, nx, ny, nz


@njit
def stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t, xs, kout, fr, vec, mat, sc, wn, wf, pt):
    """x' at (t, xs) into kout."""
    n = pj.shape[0]
    npos = xs.shape[0] // 2
    inv_vs = pc[INV_VS]
    tau_link, ddq = wn[0], wn[1]
    for j in range(n):
        q, th, dq, dth = xs[j], xs[n + j], xs[npos + j], xs[npos + n + j]
        tau_J = pj[j, K_] * (th - q) + pj[j, D_] * (dth - dq)
        tl = tau_J - pj[j, FVL] * dq - pj[j, FCL] * math.tanh(dq * inv_vs)
        if pc[END_STOPS] != 0.0:
            # one-sided spring-damper end stops that never pull
            over = q - pj[j, QMAX]
            under = q - pj[j, QMIN]
            if over > 0.0:
                tl -= max(0.0, pc[K_STOP] * over + pc[D_STOP] * dq)
            elif under < 0.0:
                tl += max(0.0, -pc[K_STOP] * under - pc[D_STOP] * dq)
        tau_link[j] = tl
        rotor = u[0, j] - tau_J - pj[j, FVM] * dth - pj[j, FCM] * math.tanh(dth * inv_vs)
        kout[npos + n + j] = rotor * u[1, j] / pj[j, B_]
    for k in range(fi.shape[0]):
        if fi[k, FJOINT] >= 0:
            tau_link[fi[k, FJOINT]] += load_value(fi, ff, k, t)
    for k in range(npos):
        kout[k] = xs[npos + k]
    for i in range(n):
        for k in range(6):
            wf[i, k] = 0.0
    rbd.kinematics(mi, mf, xs[:n], xs[npos:npos + n], fr, vec, mat)
    # body regions: pushed along -normal by the contact force, brought back by a weak return spring
    for c in range(ci.shape[0]):
        kb = ci[c, STATE]
        if kb >= 0:
            kout[npos + kb] = (-cf[c, KRET] * xs[kb] - cf[c, DRET] * xs[npos + kb]) / cf[c, MASS]
    for c in range(ci.shape[0]):
        b = ci[c, BODY]
        rbd.point_state(fr, vec, b, cf[c, OFF:OFF + 3], pt)
        f, nx, ny, nz = contact_force(ci, cf, c, xs, npos, pt)
        if f <= 0.0:
            continue
        add_point_force(wf, b, pt, f * nx, f * ny, f * nz)
        kb = ci[c, STATE]
        if kb >= 0:
            kout[npos + kb] -= f / cf[c, MASS]
    for k in range(fi.shape[0]):
        b = fi[k, FBODY]
        if b >= 0:
            rbd.point_state(fr, vec, b, ff[k, FOFF:FOFF + 3], pt)
            v = load_value(fi, ff, k, t)
            add_point_force(wf, b, pt, v * ff[k, FDIR], v * ff[k, FDIR + 1], v * ff[k, FDIR + 2])
    rbd.aba_terms(mi, grav, tau_link, wf, vec, mat, sc, ddq)
    for j in range(n):
        kout[npos + j] = ddq[j]


@njit(inline="always")
def add_point_force(wf, b, pt, fx, fy, fz):
    """The world force F at world point p as a spatial force about the origin, (F, p x F), on body b."""
    px, py, pz = pt[0], pt[1], pt[2]
    wf[b, 0] += fx
    wf[b, 1] += fy
    wf[b, 2] += fz
    wf[b, 3] += py * fz - pz * fy
    wf[b, 4] += pz * fx - px * fz
    wf[b, 5] += px * fy - py * fx


@njit
def apply_pending(u, x, npos, n, sv):
    """The new inputs take effect: an engaging brake stops the rotor."""
    for j in range(n):
        u[0, j] = u[2, j]
        u[1, j] = u[3, j]
        x[npos + n + j] *= u[1, j]
    sv[PENDING] = 0.0


@njit
def plant_tick(mi, mf, grav, pj, pc, ci, cf, fi, ff, x, u, sv, t_s, dt_s, substeps,
               ws, fr, vec, mat, sc, wn, wf, truth_F, truth_mag, tau_ext):
    """Advance the state x one control tick of dt_s from time t_s; then the ground truth at t_s + dt_s.

    The motor torques are held over the tick (zero-order hold). Pending inputs take effect at the first
    substep boundary at or after their delay (a delay of a whole tick or more: after the tick).
    """
    n = pj.shape[0]
    size = x.shape[0]
    npos = size // 2
    h = dt_s / substeps
    half = 0.5 * h
    xs = ws[4]
    pt = wf[n]  # the row after the bodies' forces: a point's state (p, v)
    t = t_s
    for _ in range(substeps):
        if sv[PENDING] != 0.0 and t - t_s >= sv[DELAY] - 1e-12:
            apply_pending(u, x, npos, n, sv)
        if pc[INTEGRATOR] == 0.0:
            for k in range(size):
                xs[k] = x[k]
            stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t, xs, ws[0], fr, vec, mat, sc, wn, wf, pt)
            for k in range(size):
                xs[k] = x[k] + half * ws[0, k]
            stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t + half, xs, ws[1], fr, vec, mat, sc, wn, wf, pt)
            for k in range(size):
                xs[k] = x[k] + half * ws[1, k]
            stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t + half, xs, ws[2], fr, vec, mat, sc, wn, wf, pt)
            for k in range(size):
                xs[k] = x[k] + h * ws[2, k]
            stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t + h, xs, ws[3], fr, vec, mat, sc, wn, wf, pt)
            for k in range(size):
                x[k] += (h / 6.0) * ws[0, k] + (h / 3.0) * ws[1, k] + (h / 3.0) * ws[2, k] + (h / 6.0) * ws[3, k]
        else:
            # semi-implicit (symplectic) Euler, first order: the cheap reference RK4 is measured against
            for k in range(size):
                xs[k] = x[k]
            stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t, xs, ws[0], fr, vec, mat, sc, wn, wf, pt)
            for k in range(npos):
                x[npos + k] += h * ws[0, npos + k]
                x[k] += h * x[npos + k]
        t += h
    if sv[PENDING] != 0.0:
        apply_pending(u, x, npos, n, sv)
    truth(mi, mf, ci, cf, fi, ff, x, t_s + dt_s, fr, vec, mat, pt, truth_F, truth_mag, tau_ext)


@njit
def truth(mi, mf, ci, cf, fi, ff, x, t, fr, vec, mat, pt, truth_F, truth_mag, tau_ext):
    """Each contact's and load's world force at (t, x), and the true external joint torque J^T F."""
    n = tau_ext.shape[0]
    npos = x.shape[0] // 2
    rbd.kinematics(mi, mf, x[:n], x[npos:npos + n], fr, vec, mat)
    for j in range(n):
        tau_ext[j] = 0.0
    nc = ci.shape[0]
    for c in range(nc):
        b = ci[c, BODY]
        rbd.point_state(fr, vec, b, cf[c, OFF:OFF + 3], pt)
        f, nx, ny, nz = contact_force(ci, cf, c, x, npos, pt)
        if f <= 0.0:
            f = 0.0
        truth_F[c, 0], truth_F[c, 1], truth_F[c, 2] = f * nx, f * ny, f * nz
        truth_mag[c] = f
        if f > 0.0:
            rbd.force_torques(mi, vec, b, pt[0], pt[1], pt[2], f * nx, f * ny, f * nz, tau_ext)
    for k in range(fi.shape[0]):
        v = load_value(fi, ff, k, t)
        truth_mag[nc + k] = abs(v)
        j = fi[k, FJOINT]
        if j >= 0:
            tau_ext[j] += v
            truth_F[nc + k, 0], truth_F[nc + k, 1], truth_F[nc + k, 2] = 0.0, 0.0, 0.0
            continue
        b = fi[k, FBODY]
        rbd.point_state(fr, vec, b, ff[k, FOFF:FOFF + 3], pt)
        fx, fy, fz = v * ff[k, FDIR], v * ff[k, FDIR + 1], v * ff[k, FDIR + 2]
        truth_F[nc + k, 0], truth_F[nc + k, 1], truth_F[nc + k, 2] = fx, fy, fz
        rbd.force_torques(mi, vec, b, pt[0], pt[1], pt[2], fx, fy, fz, tau_ext)


@njit
def plant_derivative(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t, xs, kout, fr, vec, mat, sc, wn, wf):
    """x' at (t, xs): for tests and linearisation."""
    stage(mi, mf, grav, pj, pc, ci, cf, fi, ff, u, t, xs, kout, fr, vec, mat, sc, wn, wf, wf[wf.shape[0] - 1])


# ---- joint electronics (electronics.py prepares these arrays; one row per joint module)
# ei: module state, int64 (n, EI_COLS)
(ENABLED, BRAKE, EN_PREV, RST_PREV, VALID, MISSED, F_OC, F_OT, F_TO, F_GATE, LAST_MC, LAST_LC, ALIVE_S, ALIVE_A,
 DROPPED, X_MSTUCK, X_LSTUCK, X_LBREAK, X_GLITCH, X_SGBREAK, X_DRIVER) = range(21)
EI_COLS = 21
# ef: module state, float64 (n, EF_COLS)
TAU_CMD, CURRENT, TEMP, X_SGOFFSET = range(4)  # X_SGOFFSET: an injected bridge offset drift, Nm
EF_COLS = 4
# ec: per-joint constants (n, EC_COLS)
MOTOR_SCALE, LINK_SCALE, LINK_MOD, EK, ED, KT_LINK, I_MAX, SG_GAIN = range(8)
EC_COLS = 8
# es: settings (ES_LEN,)
(ENC_NOISE, MOTOR_ZERO, LINK_OFFSET, SG_NOISE, SG_DRIFT, CURRENT_LAG, CMD_TIMEOUT, R_WIND, R_TH, C_TH, AMBIENT,
 OVERTEMP, MOTOR_MOD, CUR_MIN, CUR_MAX, TEMP_MIN, TEMP_MAX) = range(17)
ES_LEN = 17


@njit(inline="always")
def latched(ei, j):
    return ei[j, F_OC] != 0 or ei[j, F_OT] != 0 or ei[j, F_TO] != 0 or ei[j, F_GATE] != 0


@njit
def sample_frames(q, theta, dq, dtheta, ec, es, ei, ef, enc_noise, sg_noise, send_aux, sens_li, sens_lf, aux_li,
                  aux_lf, crc_sens, crc_aux, phys, out):
    """Sample every module's encoders (noise, quantization, injected faults) and pack its JOINT_SENSORS
    frame, and its JOINT_AUX frame when send_aux, into the rows of out in send order; returns the count.

    enc_noise (2n,): standard normals for the rotors then the links; sg_noise (n,): for the gauges.
    """
    n = q.shape[0]
    sigma = es[ENC_NOISE]
    sg_sigma = es[SG_NOISE]
    zero, mmod = int(es[MOTOR_ZERO]), int(es[MOTOR_MOD])
    rows = 0
    for j in range(n):
        motor_f = theta[j] * ec[j, MOTOR_SCALE]
        link_f = (q[j] + es[LINK_OFFSET]) * ec[j, LINK_SCALE]
        if sigma > 0.0:
            motor_f += sigma * enc_noise[j]
            link_f += sigma * enc_noise[n + j]
        lmod = int(ec[j, LINK_MOD])
        mc = (round(motor_f) + zero) % mmod
        lc = round(link_f) % lmod
        link_err = 0
        if ei[j, X_MSTUCK] != 0:
            mc = ei[j, LAST_MC]
        if ei[j, X_LSTUCK] != 0:
            lc = ei[j, LAST_LC]
        if ei[j, X_GLITCH] != 0:
            lc = (lc + ei[j, X_GLITCH]) % lmod
            ei[j, X_GLITCH] = 0  # one shot
        if ei[j, X_LBREAK] != 0:
            link_err, lc = 1, 0
        ei[j, LAST_MC], ei[j, LAST_LC] = mc, lc
        # MOTOR_COUNTS, LINK_COUNTS, ENC_MOTOR_ERR, ENC_LINK_ERR, DRIVER_ENABLED, BRAKE_ENGAGED, DRIVER_FAULT, ALIVE
        phys[0], phys[1], phys[2], phys[3] = mc, lc, 0.0, link_err
        phys[4], phys[5] = ei[j, ENABLED], ei[j, BRAKE]
        phys[6] = 1.0 if latched(ei, j) else 0.0
        phys[7] = ei[j, ALIVE_S]
        ei[j, ALIVE_S] = (ei[j, ALIVE_S] + 1) % 16
        wire.pack(sens_li, sens_lf, np.int64(8), np.bool_(True), crc_sens[j], phys, out[rows])
        rows += 1
        if send_aux:
            tau_true = ec[j, EK] * (theta[j] - q[j]) + ec[j, ED] * (dtheta[j] - dq[j]) + ef[j, X_SGOFFSET]
            gain = ec[j, SG_GAIN] * (1.0 + es[SG_DRIFT] * (ef[j, TEMP] - 25.0))
            raw = 32768.0 + gain * tau_true
            if sg_sigma > 0.0:
                raw += sg_sigma * sg_noise[j]
            adc = float(round(raw))
            adc = 0.0 if adc < 0.0 else (65535.0 if adc > 65535.0 else adc)
            if ei[j, X_SGBREAK] != 0:
                adc = 65535.0  # a broken bridge wire reads at the rail
            # STRAIN_ADC, MOTOR_CURRENT, TEMPERATURE, FLT_OVERCURRENT, FLT_OVERTEMP, FLT_UNDERVOLTAGE,
            # FLT_CMD_TIMEOUT, FLT_GATE_DRIVER, ALIVE
            cur = min(es[CUR_MAX], max(es[CUR_MIN], ef[j, CURRENT]))
            temp = min(es[TEMP_MAX], max(es[TEMP_MIN], ef[j, TEMP]))
            phys[0], phys[1], phys[2] = adc, cur, temp
            phys[3], phys[4], phys[5], phys[6], phys[7] = ei[j, F_OC], ei[j, F_OT], 0.0, ei[j, F_TO], ei[j, F_GATE]
            phys[8] = ei[j, ALIVE_A]
            ei[j, ALIVE_A] = (ei[j, ALIVE_A] + 1) % 16
            wire.pack(aux_li, aux_lf, np.int64(8), np.bool_(True), crc_aux[j], phys, out[rows])
            rows += 1
    return rows


@njit
def free_slots(pi):
    """How many slots of the bus's pending table are free."""
    free = 0
    for s in range(pi.shape[0]):
        if pi[s, cb.P_STATE] == cb.FREE:
            free += 1
    return free


@njit
def bus_run_sampling(t_end, sync_id, pi, pf, pdata, ni, nf, bs, bi, bab, bab_t, tpl_i, tpl_data, ev, evt, ld_v,
                     ld_k, ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd, ovw, cyc, wat,
                     q, theta, dq, dtheta, ec, es, ei, ef, enc_noise, sg_noise, send_aux, sens_li, sens_lf, aux_li,
                     aux_lf, crc_sens, crc_aux, phys, out, nodes, fids, fd, brs, lens, lag, t_rows, sampled):
    """canbus.bus_run with the joint modules' sampling at SYNC done inside, as the loop's SYNC watcher does
    it from Python (JointElectronics.sample, then the frames queued at their nodes, each ready its
    sample-to-send lag after the SYNC's reception): one call instead of a return to Python at the SYNC.

    Only a run that stops at the delivery of the SYNC alone (the one event, sync_id, standard) is continued
    here, and only once (sampled[0] is set, sampled[1] the SYNC's reception time); anything else, a SYNC
    delivered with other events or with too few free slots left, returns as bus_run returned it, for the
    Python side to handle as always. The caller only takes this path when nothing but the loop watches the
    SYNC and no fault rule needs a decision."""
    count = fids.shape[0]
    while True:
        # typed values, not literals: a literal argument compiles bus_run once more
        status = cb.bus_run(t_end, np.bool_(False), np.bool_(False), pi, pf, pdata, ni, nf, bs, bi, bab, bab_t, tpl_i,
                            tpl_data, ev, evt, ld_v, ld_k, ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi,
                            lgt, lgd)
        if (status != cb.RUN_WATCH or sampled[0] != 0.0 or bi[cb.B_NEV] != 1 or ev[0, cb.EV_KIND] != cb.EV_DELIVER
                or ev[0, cb.EV_FID] != sync_id or (ev[0, cb.EV_FLAGS] & cb.EF_EXT) != 0):
            return status
        if free_slots(pi) < count:
            return status  # the Python side grows the table
        slot = ev[0, cb.EV_A]
        pi[slot, cb.P_STATE] = cb.RESERVED if pi[slot, cb.P_BABBLE] >= 0 else cb.FREE  # the watcher's copy: done
        t_rx = evt[0, 0]
        bi[cb.B_NEV] = 0
        sample_frames(q, theta, dq, dtheta, ec, es, ei, ef, enc_noise, sg_noise, send_aux, sens_li, sens_lf, aux_li,
                      aux_lf, crc_sens, crc_aux, phys, out)
        for r in range(count):
            t_rows[r] = t_rx + lag[r]
        cb.enqueue_rows(pi, pf, pdata, ni, bi, ovw, cyc, wat, np.int64(0), count, nodes, fids, fd, brs, lens, out,
                        t_rows)
        sampled[0], sampled[1] = 1.0, t_rx


@njit
def apply_command(ei, ef, j, tau_Nm, enable, brake, fault_reset, overtemp_C):
    """A valid command reaches module j: enable/brake requests, the fault-reset edge (CiA 402), torque."""
    ei[j, VALID] = 1
    ei[j, EN_PREV] = 1 if enable else 0
    rising = fault_reset and ei[j, RST_PREV] == 0
    ei[j, RST_PREV] = 1 if fault_reset else 0
    if latched(ei, j) and rising:
        # the edge clears the latches whose cause is gone (a gate driver still faulty or a winding still hot
        # stays latched); the command that carries it proves commands arrive again
        if ei[j, X_DRIVER] == 0:
            ei[j, F_GATE] = 0
        ei[j, F_OC] = 0
        ei[j, F_TO] = 0
        ei[j, F_OT] = 1 if ef[j, TEMP] >= overtemp_C - 10.0 else 0
        ei[j, MISSED] = 0
    en = enable and not latched(ei, j)
    ei[j, ENABLED] = 1 if en else 0
    ei[j, BRAKE] = 1 if (brake or not en) else 0
    # an enabled driver applies its torque also against an engaged brake (the holding torque is built
    # before the brake opens); the brake itself holds the rotor in the plant
    ef[j, TAU_CMD] = tau_Nm if en else 0.0


@njit
def receive_command(fd, data, n_bytes, joint, li, lf, length, crc_state, mon, ei, ef, overtemp_C, phys, results,
                    rejected):
    """One command frame reaching the modules: a JOINT_CMD_FD (fd; for every module when joint < 0, else
    for module `joint`), or module `joint`'s JOINT_CMD_j. Decoded once, judged by each module's own E2E
    monitor (row j of mon: a bad length or CRC is that module's rejected frame, its counter its own
    stream), applied where accepted, counted as dropped where not. results[j]: the E2E outcome per
    addressed module, -1 for the others; rejected[result] counts each module's rejected frame. Layouts:
    kernels.CMD_FD_TX and CMD_TX of joint_firmware."""
    n = ei.shape[0]
    for j in range(n):
        results[j] = -1
    ok = wire.unpack(li, lf, length, True, crc_state, data, n_bytes, phys)
    j0, j1 = (0, n) if joint < 0 else (joint, joint + 1)
    for j in range(j0, j1):
        if ok != wire.OK:
            r = em.monitor_report(mon, j, np.int64(em.R_CRC if ok == wire.BAD_CRC else em.R_LENGTH))
            results[j] = r
            rejected[r] += 1
            ei[j, DROPPED] += 1
            continue
        alive = phys[li.shape[0] - 1]
        r = em.monitor_accept(mon, j, int(alive))
        results[j] = r
        if r != em.R_OK and r != em.R_OK_SOME_LOST:
            rejected[r] += 1
            ei[j, DROPPED] += 1
            continue
        if fd:
            k = FD_JOINTS  # the FD frame carries seven joints: torques, then enables, brakes, resets
            apply_command(ei, ef, j, phys[j], phys[k + j] != 0.0, phys[2 * k + j] != 0.0, phys[3 * k + j] != 0.0,
                          overtemp_C)
        else:
            apply_command(ei, ef, j, phys[0], phys[1] != 0.0, phys[2] != 0.0, phys[3] != 0.0, overtemp_C)


@njit
def effective_delay(dt_s, delay_s, substeps):
    """When into a tick of dt_s inputs given with delay_s take effect: the first substep boundary at or
    after it (dt_s: the next tick)."""
    if delay_s <= 0.0:
        return 0.0
    h = dt_s / substeps
    return min(dt_s, math.ceil(delay_s / h - 1e-12 / h) * h)


@njit
def plant_inputs(u, sv, tau, brake, keep_brake, delay_s):
    """New motor torques (and brakes, unless keep_brake) for the plant, taking effect delay_s into the next
    tick (plant_tick rounds it up to a substep)."""
    for j in range(tau.shape[0]):
        u[2, j] = tau[j]
        u[3, j] = u[1, j] if keep_brake else 1.0 - brake[j]
    sv[PENDING] = 1.0
    sv[DELAY] = delay_s if delay_s > 0.0 else 0.0


@njit
def cycle_end(t_end, pi, pf, pdata, ni, nf, bs, bi, bab, bab_t, tpl_i, tpl_data, ev, evt, ld_v, ld_k, ld_tot,
              cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd, idx, lag, t0, sync_id, fd_id, todo,
              cmd_joint, cmd_li, cmd_lf, cmd_len, cmd_crc, fd_li, fd_lf, fd_len, fd_crc, mon, ei, ef, overtemp_C,
              cphys, results, rejected, dt_s, ec, es, tau, brake, mi, mf, grav, pj, pc, ci, cf, fi, ff, x, u, sv,
              t_s, substeps, ws, fr, vec, mat, sc, wn, wf, truth_F, truth_mag, tau_ext, done):
    """The end of a cycle in one call: the bus to the cycle's end (canbus.bus_run), the commands each
    module received (canbus.take_inboxes, receive_command: one FD frame that every module got is decoded
    once), the modules' cycle (end_cycle, the current loops' lag from when the last command acts) and the
    plant's tick with the new torques from then on (plant_inputs, plant_tick), as the loop does it from
    Python. done[0] = 1 once it all ran; a bus run that stops short (a watched delivery, a full buffer)
    returns its status at once, with nothing else done, for the Python side to go on as always."""
    done[0] = 0
    status = cb.bus_run(t_end, np.bool_(False), np.bool_(False), pi, pf, pdata, ni, nf, bs, bi, bab, bab_t, tpl_i,
                        tpl_data, ev, evt, ld_v, ld_k, ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt,
                        lgd)
    if status != cb.RUN_DONE:
        return status
    act, count, common = cb.take_inboxes(ni, idx, rbi, rbt, lag, t0, sync_id, fd_id, todo)
    if not count:
        act = 0.0
    elif common:
        node, i = idx[0], todo[0, 1]
        # typed values, not literals: a literal argument compiles receive_command once more
        receive_command(np.bool_(True), rbd[node, i], rbi[node, i, cb.RB_N], np.int64(-1), fd_li, fd_lf, fd_len, fd_crc, mon, ei, ef,
                        overtemp_C, cphys, results, rejected)
    else:
        for k in range(count):
            p, i = todo[k, 0], todo[k, 1]
            node = idx[p]
            if rbi[node, i, cb.RB_EXT] != 0 or rbi[node, i, cb.RB_REMOTE] != 0:
                continue
            fid = rbi[node, i, cb.RB_FID]
            j = cmd_joint[fid]
            if j >= 0:
                if j == p:
                    receive_command(np.bool_(False), rbd[node, i], rbi[node, i, cb.RB_N], j, cmd_li, cmd_lf, cmd_len,
                                    cmd_crc[j], mon, ei, ef, overtemp_C, cphys, results, rejected)
            elif fid == fd_id:
                receive_command(np.bool_(True), rbd[node, i], rbi[node, i, cb.RB_N], p, fd_li, fd_lf, fd_len, fd_crc, mon, ei,
                                ef, overtemp_C, cphys, results, rejected)
    end_cycle(dt_s, effective_delay(dt_s, act, substeps), ec, es, ei, ef, tau, brake)
    plant_inputs(u, sv, tau, brake, np.bool_(False), act)
    plant_tick(mi, mf, grav, pj, pc, ci, cf, fi, ff, x, u, sv, t_s, dt_s, substeps, ws, fr, vec, mat, sc, wn, wf,
               truth_F, truth_mag, tau_ext)
    done[0] = 1
    return status


@njit
def end_cycle(dt_s, act_s, ec, es, ei, ef, tau_out, brake_out):
    """Supervise commands, update current loops and temperatures; the mean motor torque over
    [act_s, dt_s] and the brakes into tau_out, brake_out."""
    span = dt_s - act_s
    if span <= 0.0:  # the command acts from the next cycle on: its lag is that cycle's
        span = dt_s
    lag = es[CURRENT_LAG]
    if lag > 0.0:
        alpha = 1.0 - math.exp(-span / lag)  # reached by the end of the cycle
        mean_frac = 1.0 - lag / span * alpha  # mean over the span, as a fraction of the step
    else:
        alpha = mean_frac = 1.0
    for j in range(tau_out.shape[0]):
        if ei[j, VALID] != 0:
            ei[j, MISSED] = 0
        else:
            ei[j, MISSED] += 1
            if ei[j, MISSED] >= es[CMD_TIMEOUT] and ei[j, ENABLED] != 0:
                ei[j, F_TO] = 1
        ei[j, VALID] = 0
        if ei[j, X_DRIVER] != 0:
            ei[j, F_GATE] = 1
        if latched(ei, j):
            ei[j, ENABLED], ei[j, BRAKE] = 0, 1
            ef[j, TAU_CMD] = 0.0
        kt, i_max = ec[j, KT_LINK], ec[j, I_MAX]
        i_cmd = ef[j, TAU_CMD] / kt
        if abs(i_cmd) > i_max:
            i_cmd = math.copysign(i_max, i_cmd)  # the driver saturates at its current limit
        i0 = ef[j, CURRENT]
        i_mean = i0 + mean_frac * (i_cmd - i0)
        i = i0 + alpha * (i_cmd - i0)
        ef[j, CURRENT] = i
        temp = ef[j, TEMP]
        temp = temp + dt_s * (es[R_WIND] * i * i - (temp - es[AMBIENT]) / es[R_TH]) / es[C_TH]
        ef[j, TEMP] = temp
        if temp >= es[OVERTEMP]:
            ei[j, F_OT] = 1
        tau_out[j] = i_mean * kt
        brake_out[j] = 1.0 if ei[j, BRAKE] != 0 else 0.0

