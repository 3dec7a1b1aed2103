"""The lockstep loop's quiet tick in one compiled call, and the bag that carries its arrays.

A compiled call costs mostly its entry: numba unboxes every array argument (docs/KERNELS.md, "Entering a
compiled call"), and the tick in one call takes some 200. So the arrays that stay the same from tick to
tick go into one numba StructRef, a `LockstepBag`, made once (Loop._lockstep_bag: again only when the
bus replaces an array of its own), and the call takes the bag and the values that change every tick or
may (Firmware.quiet_varying: the per-joint parameters, the move's end points, the hold pose, the last
torque, the receive buffers, which grow). The firmware's own fixed arrays are one field of it, the
firmware's QuietBag (joint_firmware/quietbag.py), which its quiet tick takes wherever it is called from.

The bag's constructor is a cached compiled function of our own (the one numba's define_proxy makes is
compiled again in every process); with NUMBA_DISABLE_JIT=1 the bag is a plain namespace with the same
field names, which the same kernel source reads as plain Python.
"""
from __future__ import annotations

import inspect

import numpy as np
from numba.experimental import structref

from arm_description.jit import njit
from joint_firmware import kernels as fk, quietbag

from . import canbus as cb
from .kernels import (bus_run_sampling, cycle_end, effective_delay, end_cycle, free_slots, plant_inputs,
                      plant_tick, receive_command, sample_frames)

# how far lockstep_tick went: nothing done; the SYNC queued and the run to the deadline returned (status[0])
# for the Python side to go on; that run done, the firmware not stepped; the firmware stepped (its stage in
# status[1]); its frames queued too, the cycle's end returned short (status[0]); the whole tick
LT_NONE, LT_RUN, LT_RAN, LT_FIRMWARE, LT_SENT, LT_ALL = range(6)


@structref.register
class LockstepBagType(quietbag.BagType):
    pass


class LockstepBag(structref.StructRefProxy):
    """The loop's fixed arrays for lockstep_tick (fields: BAG_FIELDS)."""


@njit
def _make_bag(ctl, status, y_nodes, y_ids, y_fd, y_brs, y_lens, y_data, y_t, pi, pf, pdata, ni, nf, bs, bi, bab,
              bab_t, tpl_i, tpl_data, ev, evt, ld_v, ld_k, ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi,
              lgt, lgd, sync_id, ovw, cyc, wat, s_q, s_theta, s_dq, s_dtheta, s_ec, s_es, s_ei, s_ef, s_send_aux,
              s_sens_li, s_sens_lf, s_aux_li, s_aux_lf, s_crc_sens, s_crc_aux, s_phys, s_out, s_nodes, s_fids, s_fd,
              s_brs, s_lens, s_lag, s_t_rows, s_sampled, is_sensor, late, fwb, tx_nodes, tx_t, idx, lag, fd_id,
              e_todo, e_cmd_joint, e_cmd_li, e_cmd_lf, e_cmd_len, e_cmd_crc, e_fd_li, e_fd_lf, e_fd_len, e_fd_crc,
              e_mon, e_ei, e_ef, e_overtemp_C, e_cphys, e_results, e_rejected, e_dt_s, e_ec, e_es, e_tau, e_brake,
              e_mi, e_mf, e_grav, e_pj, e_pc, e_ci, e_cf, e_fi, e_ff, e_x, e_u, e_sv, e_substeps, e_ws, e_fr, e_vec,
              e_mat, e_sc, e_wn, e_wf, e_truth_F, e_truth_mag, e_tau_ext, e_done):
    return LockstepBag(ctl, status, y_nodes, y_ids, y_fd, y_brs, y_lens, y_data, y_t, pi, pf, pdata, ni, nf, bs, bi,
                       bab, bab_t, tpl_i, tpl_data, ev, evt, ld_v, ld_k, ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi,
                       rbt, rbd, lgi, lgt, lgd, sync_id, ovw, cyc, wat, s_q, s_theta, s_dq, s_dtheta, s_ec, s_es,
                       s_ei, s_ef, s_send_aux, s_sens_li, s_sens_lf, s_aux_li, s_aux_lf, s_crc_sens, s_crc_aux,
                       s_phys, s_out, s_nodes, s_fids, s_fd, s_brs, s_lens, s_lag, s_t_rows, s_sampled, is_sensor,
                       late, fwb, tx_nodes, tx_t, idx, lag, fd_id, e_todo, e_cmd_joint, e_cmd_li, e_cmd_lf, e_cmd_len,
                       e_cmd_crc, e_fd_li, e_fd_lf, e_fd_len, e_fd_crc, e_mon, e_ei, e_ef, e_overtemp_C, e_cphys,
                       e_results, e_rejected, e_dt_s, e_ec, e_es, e_tau, e_brake, e_mi, e_mf, e_grav, e_pj, e_pc,
                       e_ci, e_cf, e_fi, e_ff, e_x, e_u, e_sv, e_substeps, e_ws, e_fr, e_vec, e_mat, e_sc, e_wn, e_wf,
                       e_truth_F, e_truth_mag, e_tau_ext, e_done)


# the bag's fields, in the constructor's order: the loop's status array, the SYNC's send rows (y_), the bus's
# arrays, the modules' sampling (s_), the late flags, the firmware's quiet bag (fwb: joint_firmware.quietbag), the controller's send
# rows, the cycle's end (e_)
BAG_FIELDS = tuple(inspect.signature(getattr(_make_bag, "py_func", _make_bag)).parameters)
structref.define_proxy(LockstepBag, LockstepBagType, list(BAG_FIELDS))


def make_bag(*arrays):
    """A LockstepBag of `arrays` in BAG_FIELDS' order (a namespace of them with NUMBA_DISABLE_JIT=1)."""
    return quietbag.bag(_make_bag, BAG_FIELDS, arrays)


@njit(inline="always")
def _quiet_tick(count, rows, data, f_meta, f_blob, f_host, f_sg_alpha, f_sg_max, f_k_obs, f_timeout, f_c_thr, f_x_thr,
                f_debounce, f_isolation_fraction, f_q0, f_q1, f_hold, f_hold_q, f_brake, f_kp, f_kd, f_tau_prev,
                f_tau_max, f_dtau_max, f_pending, f_out, f_telem, b):
    """The firmware's quiet tick on the controller's count received rows, the loop's late flags and the
    firmware's bag from the bag b, the per-tick values given (both one calls' firmware step)."""
    return fk.quiet_tick(count, rows, data, b.late, f_meta, f_blob, f_host, f_sg_alpha, f_sg_max, f_k_obs, f_timeout,
                         f_c_thr, f_x_thr, f_debounce, f_isolation_fraction, f_q0, f_q1, f_hold, f_hold_q, f_brake, f_kp,
                         f_kd, f_tau_prev, f_tau_max, f_dtau_max, f_pending, f_out, f_telem, b.fwb)


@njit(inline="always")
def _sync(tick, fb):
    """The SYNC of cycle tick into the core's SYNC row (y_data is that row), as Firmware.sync_row packs it."""
    fk.pack_sync(tick, fb.sy_li, fb.sy_lf, fb.sy_length, fb.sy_protected, fb.sy_crc, fb.sy_phys, fb.sy_out)


@njit
def lockstep_tick(tick, t0, t_step, t_tx, t_end, fw_stop, rx_cap, s_enc_noise, s_sg_noise, f_meta, f_blob, f_host,
                  f_sg_alpha, f_sg_max, f_k_obs, f_timeout, f_c_thr, f_x_thr, f_debounce, f_isolation_fraction, f_q0,
                  f_q1, f_hold, f_hold_q, f_brake, f_kp, f_kd, f_tau_prev, f_tau_max, f_dtau_max, f_pending, e_t_s,
                  f_out, f_telem, b):
    """A quiet tick of the lockstep loop on the timed bus in one call, as Loop.tick runs it step by step: the
    controller's SYNC of cycle `tick` (packed into y_data, its row, ready at t0) queued; the bus to the sensor deadline t_step with the
    modules' sampling at SYNC (bus_run_sampling, s_*); the controller's inbox (node ctl) to the firmware's
    quiet tick (joint_firmware's quiet_tick, f_*: its per-tick arguments, f_out its five fresh output rows
    q_ref, dq_ref, ddq_ref, target, tau_out, f_telem: the telemetry packed inside it; its bag in b.fwb);
    its frames queued at t_tx from the controller; the cycle's end (cycle_end, e_*: its arguments after t0,
    sync_id and fd_id). b: the LockstepBag with everything else.

    Each step needs the one before it done with nothing for the Python side in between; where one is not,
    it stops and returns how far it got (LT_*), for the Python side to go on from there as always: a full
    pending table, a run that returned short, with events (a Python node's delivery) or without the SYNC
    sampled, a late sensor frame or more frames than the firmware's buffers hold (rx_cap), a firmware
    stage other than QT_DONE, fw_stop (a telemetry tick that the Python side adds to:
    Firmware.quiet_telemetry). The caller takes this path only when the firmware's quiet tick applies, no
    host command is due, no fault rule is set and nothing but the loop watches the SYNC."""
    b.status[0], b.status[1] = cb.RUN_DONE, -1
    if free_slots(b.pi) < 1:
        return LT_NONE
    _sync(tick, b.fwb)
    # typed values, not literals (a literal argument compiles its callee once more)
    cb.enqueue_rows(b.pi, b.pf, b.pdata, b.ni, b.bi, b.ovw, b.cyc, b.wat, np.int64(0), np.int64(1), b.y_nodes, b.y_ids,
                    b.y_fd, b.y_brs, b.y_lens, b.y_data, b.y_t)
    run = bus_run_sampling(t_step, b.sync_id, b.pi, b.pf, b.pdata, b.ni, b.nf, b.bs, b.bi, b.bab, b.bab_t, b.tpl_i,
                           b.tpl_data, b.ev, b.evt, b.ld_v, b.ld_k, b.ld_tot, b.cycle_s, b.cnt, b.latmax, b.acc, b.pyn,
                           b.rbi, b.rbt, b.rbd, b.lgi, b.lgt, b.lgd, b.ovw, b.cyc, b.wat, b.s_q, b.s_theta, b.s_dq,
                           b.s_dtheta, b.s_ec, b.s_es, b.s_ei, b.s_ef, s_enc_noise, s_sg_noise, b.s_send_aux,
                           b.s_sens_li, b.s_sens_lf, b.s_aux_li, b.s_aux_lf, b.s_crc_sens, b.s_crc_aux, b.s_phys,
                           b.s_out, b.s_nodes, b.s_fids, b.s_fd, b.s_brs, b.s_lens, b.s_lag, b.s_t_rows, b.s_sampled)
    b.status[0] = run
    if run != cb.RUN_DONE or b.bi[cb.B_NEV] != 0 or b.s_sampled[0] == 0.0:
        return LT_RUN
    count = b.ni[b.ctl, cb.N_RBN]
    rows, data = b.rbi[b.ctl], b.rbd[b.ctl]
    if count > rx_cap or cb.late_flags(count, rows, b.rbt[b.ctl], b.is_sensor, b.s_sampled[1], b.late) != 0:
        return LT_RAN
    b.ni[b.ctl, cb.N_RBN] = 0
    stage = _quiet_tick(count, rows, data, f_meta, f_blob, f_host, f_sg_alpha, f_sg_max, f_k_obs, f_timeout, f_c_thr,
                        f_x_thr, f_debounce, f_isolation_fraction, f_q0, f_q1, f_hold, f_hold_q, f_brake, f_kp, f_kd,
                        f_tau_prev, f_tau_max, f_dtau_max, f_pending, f_out, f_telem, b)
    b.status[1] = stage
    m = b.fwb.flags[2]
    if stage != fk.QT_DONE or fw_stop or free_slots(b.pi) < m:
        return LT_FIRMWARE
    for r in range(m):
        b.tx_t[r] = t_tx
    cb.enqueue_rows(b.pi, b.pf, b.pdata, b.ni, b.bi, b.ovw, b.cyc, b.wat, np.int64(0), m, b.tx_nodes, b.fwb.tx_ids,
                    b.fwb.tx_fd, b.fwb.tx_fd, b.fwb.tx_len, b.fwb.tx_data, b.tx_t)
    b.status[0] = cycle_end(t_end, b.pi, b.pf, b.pdata, b.ni, b.nf, b.bs, b.bi, b.bab, b.bab_t, b.tpl_i, b.tpl_data,
                            b.ev, b.evt, b.ld_v, b.ld_k, b.ld_tot, b.cycle_s, b.cnt, b.latmax, b.acc, b.pyn, b.rbi,
                            b.rbt, b.rbd, b.lgi, b.lgt, b.lgd, b.idx, b.lag, t0, b.sync_id, b.fd_id, b.e_todo,
                            b.e_cmd_joint, b.e_cmd_li, b.e_cmd_lf, b.e_cmd_len, b.e_cmd_crc, b.e_fd_li, b.e_fd_lf,
                            b.e_fd_len, b.e_fd_crc, b.e_mon, b.e_ei, b.e_ef, b.e_overtemp_C, b.e_cphys, b.e_results,
                            b.e_rejected, b.e_dt_s, b.e_ec, b.e_es, b.e_tau, b.e_brake, b.e_mi, b.e_mf, b.e_grav,
                            b.e_pj, b.e_pc, b.e_ci, b.e_cf, b.e_fi, b.e_ff, b.e_x, b.e_u, b.e_sv, e_t_s, b.e_substeps,
                            b.e_ws, b.e_fr, b.e_vec, b.e_mat, b.e_sc, b.e_wn, b.e_wf, b.e_truth_F, b.e_truth_mag,
                            b.e_tau_ext, b.e_done)
    return LT_ALL if b.e_done[0] != 0 else LT_SENT


@njit
def ideal_tick(tick, t0, delay_s, fw_stop, rx_cap, s_enc_noise, s_sg_noise, f_meta, f_blob, f_host, f_sg_alpha, f_sg_max,
               f_k_obs, f_timeout, f_c_thr, f_x_thr, f_debounce, f_isolation_fraction, f_q0, f_q1, f_hold, f_hold_q,
               f_brake, f_kp, f_kd, f_tau_prev, f_tau_max, f_dtau_max, f_pending, e_t_s, f_out, f_telem, b):
    """A quiet tick on the ideal bus in one call, as Loop._ideal_rows_tick runs it step by step: the SYNC
    row of cycle `tick` (y_*, packed here) and the modules' frames sampled at it (sample_frames, s_*) into the
    frame log (canbus.log_rows; the bus's scalars in bi, its log in lgi, lgt, lgd) and into the controller's
    inbox (rbi[0], rbd[0], laid out beforehand); the firmware's quiet tick on them (f_*, as lockstep_tick);
    its frames into the log and the command frames to the modules (every module gets every frame); the
    modules' cycle and the plant's tick, the commands acting delay_s after t0 (e_*). b: a LockstepBag whose
    bus fields but those are placeholders.

    Returns how far it got (LT_*): LT_NONE with no room in the frame log; LT_RAN with more frames than the
    firmware's buffers hold (rx_cap); LT_FIRMWARE, its stage in status[1], for a stage other than QT_DONE
    or fw_stop (as lockstep_tick); else LT_ALL. The Python side goes on from there as always."""
    b.status[0], b.status[1] = 0, -1
    bi = b.bi
    if bi[cb.B_LOG] != 0 and bi[cb.B_NLOG] + 1 + b.s_fids.shape[0] + b.fwb.tx_ids.shape[0] > b.lgi.shape[0]:
        return LT_NONE
    _sync(tick, b.fwb)
    cb.log_rows(bi, b.lgi, b.lgt, b.lgd, np.int64(1), b.y_nodes[0], b.y_ids, b.y_fd, b.y_lens, b.y_data, t0)
    count = sample_frames(b.s_q, b.s_theta, b.s_dq, b.s_dtheta, b.s_ec, b.s_es, b.s_ei, b.s_ef, s_enc_noise,
                          s_sg_noise, b.s_send_aux, b.s_sens_li, b.s_sens_lf, b.s_aux_li, b.s_aux_lf, b.s_crc_sens,
                          b.s_crc_aux, b.s_phys, b.s_out)
    cb.log_rows(bi, b.lgi, b.lgt, b.lgd, count, b.s_nodes[0], b.s_fids, b.s_fd, b.s_lens, b.s_out, t0)
    rows, data = b.rbi[0], b.rbd[0]
    width = b.s_out.shape[1]
    for r in range(count):
        rows[r, cb.RB_FID] = b.s_fids[r]
        for i in range(width):
            data[r, i] = b.s_out[r, i]
    b.s_sampled[0], b.s_sampled[1] = 1.0, t0
    if count > rx_cap:
        return LT_RAN
    stage = _quiet_tick(count, rows, data, f_meta, f_blob, f_host, f_sg_alpha, f_sg_max, f_k_obs, f_timeout, f_c_thr,
                        f_x_thr, f_debounce, f_isolation_fraction, f_q0, f_q1, f_hold, f_hold_q, f_brake, f_kp, f_kd,
                        f_tau_prev, f_tau_max, f_dtau_max, f_pending, f_out, f_telem, b)
    b.status[1] = stage
    if stage != fk.QT_DONE or fw_stop:
        return LT_FIRMWARE
    m = b.fwb.flags[2]
    cb.log_rows(bi, b.lgi, b.lgt, b.lgd, m, b.tx_nodes[0], b.fwb.tx_ids, b.fwb.tx_fd, b.fwb.tx_len, b.fwb.tx_data, t0)
    for r in range(m):
        fid = b.fwb.tx_ids[r]
        j = b.e_cmd_joint[fid] if 0 <= fid < b.e_cmd_joint.shape[0] else -1
        if j >= 0:
            receive_command(np.bool_(False), b.fwb.tx_data[r], b.fwb.tx_len[r], j, b.e_cmd_li, b.e_cmd_lf, b.e_cmd_len,
                            b.e_cmd_crc[j], b.e_mon, b.e_ei, b.e_ef, b.e_overtemp_C, b.e_cphys, b.e_results,
                            b.e_rejected)
        elif fid == b.fd_id:
            receive_command(np.bool_(True), b.fwb.tx_data[r], b.fwb.tx_len[r], np.int64(-1), b.e_fd_li, b.e_fd_lf,
                            b.e_fd_len, b.e_fd_crc, b.e_mon, b.e_ei, b.e_ef, b.e_overtemp_C, b.e_cphys, b.e_results,
                            b.e_rejected)
    end_cycle(b.e_dt_s, effective_delay(b.e_dt_s, delay_s, b.e_substeps), b.e_ec, b.e_es, b.e_ei, b.e_ef, b.e_tau,
              b.e_brake)
    plant_inputs(b.e_u, b.e_sv, b.e_tau, b.e_brake, np.bool_(False), delay_s)
    plant_tick(b.e_mi, b.e_mf, b.e_grav, b.e_pj, b.e_pc, b.e_ci, b.e_cf, b.e_fi, b.e_ff, b.e_x, b.e_u, b.e_sv, e_t_s,
               b.e_dt_s, b.e_substeps, b.e_ws, b.e_fr, b.e_vec, b.e_mat, b.e_sc, b.e_wn, b.e_wf, b.e_truth_F,
               b.e_truth_mag, b.e_tau_ext)
    return LT_ALL
