"""A CAN bus timing model for the lockstep loop: arbitration, delivery times, errors, bus statistics.

Discrete events in simulated time (no wall clock). Each node has a transmit
queue; whenever the bus is idle the pending frame with the lowest arbitration
field wins (11-bit and 29-bit IDs compared bit by bit, as the wire does) and
takes `frame_bits` at the nominal rate (and the data rate for FD with BRS). A
frame reaches every other node (through its acceptance filter) at the end of
its EOF, with that time as its timestamp; the bus is free again after the
3-bit intermission. Cyclic frames (GenMsgSendType "Cyclic" in the DBC) replace
an unsent frame of the same ID in their node's queue, as joint modules do with
a stale sample; event frames queue behind each other.

Errors and fault confinement (ISO 11898-1, the rules that matter here):
- a corrupted frame (CRC error) runs to the ACK delimiter, then an error frame
  (6-bit flag + 8-bit delimiter) and intermission follow; the frame is sent
  again automatically;
- a transmitter whose transceiver is broken sees a bit error right after the
  arbitration field (error frame, then retransmission);
- transmitter TEC += 8 per error, -1 per success; receivers REC += 1 per error,
  -1 per frame received without error (every node that is not bus off, whatever
  its acceptance filter takes: the filter sits behind the CAN controller; from
  above 127 back to 127); error passive at TEC or REC >= 128 (ESI set, 8-bit
  suspend transmission after each frame), bus off at TEC > 255: the node neither
  sends nor receives; it recovers (counters 0) after 128 occurrences of 11
  consecutive recessive bits, only if set to auto-recover. Recessive runs are
  counted as the wire has them: the 11-bit tail of every frame and of every
  error frame (ACK delimiter, EOF, intermission; error delimiter, intermission)
  plus the idle time after it, up to the next start of frame or to the end of
  the simulated window (an idle bus lets a node recover).
Not modelled: ACK errors, overload frames, bit-level synchronisation.

The model runs compiled (`bus_run` and the functions it calls, on flat arrays of pending frames and
nodes); `TimedBus` keeps the python-can messages, inboxes, taps, watchers and the fault rules (which
draw from Python's random), and handles the events each run writes, in bus order.
"""
from __future__ import annotations

import enum
import math
import random
from collections import defaultdict
from dataclasses import dataclass
from typing import Callable

import can
import numpy as np

from arm_description.jit import njit
from joint_firmware import protocol, wire

from .canframe import ERROR_FRAME_BITS, IFS_BITS, TAIL_BITS, bits_of_frame, wire_dlc

ERROR_PASSIVE_AT, BUS_OFF_ABOVE = 128, 255
SUSPEND_BITS = 8
RECOVERY_SEQUENCES = 128  # 11-recessive-bit sequences a bus-off node must see before it is back
RECESSIVE_SEQUENCE_BITS = 11
RECESSIVE_TAIL_BITS = 11  # ACK delimiter + EOF + intermission, or error delimiter + intermission


class ErrorState(enum.Enum):
    ACTIVE = "error active"
    PASSIVE = "error passive"
    BUS_OFF = "bus off"


def arbitration_key(msg: can.Message) -> tuple:
    """Order of the arbitration field on the wire: the lower key wins (dominant 0 bits first)."""
    fid, rtr = msg.arbitration_id, int(msg.is_remote_frame)
    if msg.is_extended_id:
        return (fid >> 18) & 0x7FF, 1, 1, fid & 0x3FFFF, rtr  # base ID, SRR, IDE, extension, RTR
    return fid & 0x7FF, rtr, 0, 0, 0  # ID, RTR, IDE (a standard data frame beats an extended one)


@dataclass
class NodeConfig:
    sample_to_send_s: float = 20e-6  # joint modules: SYNC received -> sensor frame queued
    receive_to_act_s: float = 50e-6  # command received -> new torque at the motor
    compute_s: float = 100e-6  # controller: sensor deadline -> its frames queued
    tx_queue_frames: int = 32  # transmit queue depth; a frame beyond it is lost and counted
    auto_recovery: bool = False  # leave bus off by itself (like SocketCAN's restart-ms > 0)


# ---- the compiled core: pending frames, nodes and the bus as flat arrays (one row per frame / node)
# pending frames: pi (P, PI_COLS) int64, pf (P,) ready time, pdata (P, 64) payload bytes
(P_STATE, P_SEQ, P_KEY, P_NODE, P_CYCLIC, P_FID, P_EXT, P_FD, P_BRS, P_ESI, P_REMOTE, P_DLC, P_N, P_WATCHED,
 P_BABBLE) = range(15)
PI_COLS = 15
# a slot: free; queued; sent (delivered, waiting for the Python side); a babbler's, idle
FREE, QUEUED, SENT, RESERVED = range(4)
# nodes: ni (NN, NI_COLS) int64, nf (NN, NF_COLS)
(N_STATE, N_TEC, N_REC, N_TXF, N_AUTO, N_RSEEN, N_TXN, N_TXERR, N_LOST, N_OFFN, N_QUEUED, N_LIMIT, N_OVW, N_RXN,
 N_ROWS, N_ACCALL, N_RBN, N_RXOVR) = range(18)
NI_COLS = 18
N_SUSPEND, N_OFF_AT, N_REC_AT = range(3)
NF_COLS = 3
S_ACTIVE, S_PASSIVE, S_OFF = range(3)
# a row node's inbox (the kernel delivers into it): rbi (NN, CAP, RB_COLS) int64, rbt (NN, CAP), rbd (NN, CAP, 64)
RB_FID, RB_EXT, RB_FD, RB_BRS, RB_ESI, RB_REMOTE, RB_DLC, RB_N, RB_SEQ = (
    wire.ROW_FID, wire.ROW_EXT, wire.ROW_FD, wire.ROW_BRS, wire.ROW_ESI, wire.ROW_REMOTE, wire.ROW_DLC, wire.ROW_N,
    wire.ROW_SEQ)  # the firmware's frame rows (joint_firmware/wire.py)
RB_COLS = wire.ROW_COLS
RB_CAP = 256  # frames a row node can hold between two reads (a receive FIFO); beyond: counted, lost
# bus scalars: bs float64, bi int64
B_FREE, B_RUN_START, B_T_END, B_BIT, B_DBIT, B_INFL_EOF, B_PICK_START = range(7)
BS_LEN = 7
B_INFL, B_RUN_CRED, B_ANY_OFF, B_ANY_REC, B_ERRORS, B_FRAMES, B_NNODES, B_SEQ, B_PICK, B_NEV, B_TAPS, B_DELIVERED, \
    B_LOG, B_NLOG = range(14)
BI_LEN = 14
N_STD_IDS = 2048
# events for the Python side, in bus order: ev (E, EV_COLS) int64: kind, slot or node, node or the bus-off
# mask; for a frame also its sequence number, sender, ID, flags (EF_*), DLC << 8 | length; evt (E, 2) times
EV_SENT, EV_DELIVER, EV_ERROR, EV_BUSOFF = range(4)
EV_KIND, EV_A, EV_B, EV_SEQ, EV_SENDER, EV_FID, EV_FLAGS, EV_LEN = range(8)
EV_COLS = 8
EF_EXT, EF_FD, EF_BRS, EF_ESI, EF_REMOTE, EF_WATCHED = 1, 2, 4, 8, 16, 32
EF_ERROR = 64  # in the frame log: an error frame
EF_BABBLE_SHIFT = 8  # flags >> 8: the babbler's index + 1 (0: not a babbler's frame)
# the frame log (row taps): every delivery and error frame in bus order; lgi (L, LG_COLS) int64, lgt (L,),
# lgd (L, 64) payloads
LG_FID, LG_FLAGS, LG_DLC, LG_N, LG_SENDER = range(5)
LG_COLS = 5
LG_CAP = 512
# what a run returned for
RUN_DONE, RUN_WATCH, RUN_DECIDE, RUN_FULL = range(4)
# what enqueue returned besides a slot
ENQ_LOST, ENQ_NO_SLOT = -1, -2
_STATE_OF = {S_ACTIVE: ErrorState.ACTIVE, S_PASSIVE: ErrorState.PASSIVE, S_OFF: ErrorState.BUS_OFF}


def arbitration_int(msg: can.Message) -> int:
    """arbitration_key packed into one integer with the same order (base ID, SRR/RTR, IDE, extension, RTR)."""
    a, b, c, d, e = arbitration_key(msg)
    return (a << 21) | (b << 20) | (c << 19) | (d << 1) | e


@njit(inline="always")
def _emit(bi, ev, evt, kind, a, b, t0, t1):
    k = bi[B_NEV]
    ev[k, EV_KIND], ev[k, EV_A], ev[k, EV_B] = kind, a, b
    evt[k, 0], evt[k, 1] = t0, t1
    bi[B_NEV] = k + 1


@njit
def _log(bi, lgi, lgt, lgd, pi, pdata, slot, t, error_node):
    """Append a delivered frame (error_node < 0) or an error frame (seen by error_node) to the frame log."""
    k = bi[B_NLOG]
    lgt[k] = t
    if error_node >= 0:
        lgi[k, LG_FID], lgi[k, LG_FLAGS], lgi[k, LG_DLC], lgi[k, LG_N], lgi[k, LG_SENDER] = 0, EF_ERROR, 0, 0, error_node
    else:
        lgi[k, LG_FID], lgi[k, LG_DLC], lgi[k, LG_N], lgi[k, LG_SENDER] = pi[slot, P_FID], pi[slot, P_DLC], \
            pi[slot, P_N], pi[slot, P_NODE]
        lgi[k, LG_FLAGS] = (EF_EXT if pi[slot, P_EXT] else 0) | (EF_FD if pi[slot, P_FD] else 0) | (
            EF_BRS if pi[slot, P_BRS] else 0) | (EF_ESI if pi[slot, P_ESI] else 0) | (
            EF_REMOTE if pi[slot, P_REMOTE] else 0)
        for i in range(pi[slot, P_N]):
            lgd[k, i] = pdata[slot, i]
    bi[B_NLOG] = k + 1


@njit
def log_rows(bi, lgi, lgt, lgd, count, sender, fids, fd, lens, data, t):
    """count standard data frames sent by `sender` at t, from rows (IDs, FD flags: an FD frame goes with
    bit-rate switch, as protocol.message makes it; lengths, which are the DLC; payload rows), counted as
    delivered and, with the log on (B_LOG), appended to the frame log: an ideal bus's frames (IdealBus),
    whose every frame reaches every other node as it is sent. The caller leaves room for them."""
    bi[B_DELIVERED] += count
    if bi[B_LOG] == 0:
        return
    k = bi[B_NLOG]
    for r in range(count):
        n = lens[r]
        lgt[k] = t
        lgi[k, LG_FID], lgi[k, LG_DLC], lgi[k, LG_N], lgi[k, LG_SENDER] = fids[r], n, n, sender
        lgi[k, LG_FLAGS] = (EF_FD | EF_BRS) if fd[r] != 0 else 0
        for i in range(n):
            lgd[k, i] = data[r, i]
        k += 1
    bi[B_NLOG] = k


@njit
def log_pick(count, lgi, want, picked):
    """The rows among a frame log's first count that are standard data frames (not remote, not error) whose
    ID is marked in want (a flag per 11-bit ID), their indices left in picked; returns how many: what a
    row tap that reads a few frame types looks at, found without a Python step per frame."""
    m = 0
    for k in range(count):
        fid = lgi[k, LG_FID]
        if lgi[k, LG_FLAGS] & (EF_EXT | EF_REMOTE | EF_ERROR) == 0 and 0 <= fid < want.shape[0] and want[fid] != 0:
            picked[m] = k
            m += 1
    return m


@njit
def log_demand(count, lgi, lgt, lgd, bitrate, data_bitrate, ring_v, ring_k, tot, cycle_s):
    """The bus time each frame of a frame log asks of its cycle (load_at), at the bit rates, no queuing:
    an ideal bus's frames priced as a real bus would carry them (hil_sim.run.IdealBusMeter). LG_DLC is
    the DLC on the wire (canframe.wire_dlc); an error frame asks nothing."""
    for k in range(count):
        flags = lgi[k, LG_FLAGS]
        if flags & EF_ERROR:
            continue
        fd = flags & EF_FD != 0
        nominal, fast = bits_of_frame(lgi[k, LG_FID], flags & EF_EXT != 0, flags & EF_REMOTE != 0, fd,
                                      fd and flags & EF_BRS != 0, fd and flags & EF_ESI != 0,
                                      0 if fd else lgi[k, LG_DLC], lgd[k], lgi[k, LG_N])
        load_at(ring_v, ring_k, tot, int(lgt[k] / cycle_s + 1e-9), nominal / bitrate + fast / data_bitrate)


@njit(inline="always")
def _emit_frame(bi, ev, evt, kind, slot, b, t0, t1, pi):
    """An event about the frame in slot, with what the Python side needs to make its message."""
    k = bi[B_NEV]
    _emit(bi, ev, evt, kind, slot, b, t0, t1)
    ev[k, EV_SEQ], ev[k, EV_SENDER], ev[k, EV_FID] = pi[slot, P_SEQ], pi[slot, P_NODE], pi[slot, P_FID]
    flags = (EF_EXT if pi[slot, P_EXT] else 0) | (EF_FD if pi[slot, P_FD] else 0) | (
        EF_BRS if pi[slot, P_BRS] else 0) | (EF_ESI if pi[slot, P_ESI] else 0) | (
        EF_REMOTE if pi[slot, P_REMOTE] else 0) | (EF_WATCHED if pi[slot, P_WATCHED] else 0)
    if pi[slot, P_BABBLE] >= 0:
        flags |= (pi[slot, P_BABBLE] + 1) << EF_BABBLE_SHIFT
    ev[k, EV_FLAGS] = flags
    ev[k, EV_LEN] = (pi[slot, P_DLC] << 8) | pi[slot, P_N]


@njit(inline="always")
def _update_state(ni, node):
    if ni[node, N_STATE] == S_OFF:
        return
    ni[node, N_STATE] = S_PASSIVE if (ni[node, N_TEC] >= ERROR_PASSIVE_AT or ni[node, N_REC] >= ERROR_PASSIVE_AT) \
        else S_ACTIVE


@njit
def _credit_recessive(until_s, ni, nf, bs, bi):
    """Credit bus-off nodes with the 11-bit recessive sequences the current run completed by until_s;
    a node that reaches 128 recovers at the end of its 128th sequence."""
    if bi[B_ANY_OFF] == 0 or until_s <= bs[B_RUN_START]:
        return
    seq_s = RECESSIVE_SEQUENCE_BITS * bs[B_BIT]
    total = int((until_s - bs[B_RUN_START]) / seq_s + 1e-9)
    new = total - bi[B_RUN_CRED]
    if new <= 0:
        return
    for node in range(bi[B_NNODES]):
        if ni[node, N_STATE] != S_OFF or ni[node, N_AUTO] == 0:
            continue
        need = RECOVERY_SEQUENCES - ni[node, N_RSEEN]
        if new >= need:
            t = bs[B_RUN_START] + (bi[B_RUN_CRED] + need) * seq_s
            ni[node, N_STATE], ni[node, N_TEC], ni[node, N_REC] = S_ACTIVE, 0, 0
            ni[node, N_RSEEN] = RECOVERY_SEQUENCES
            nf[node, N_SUSPEND] = t
            nf[node, N_REC_AT] = t
        else:
            ni[node, N_RSEEN] += new
    bi[B_RUN_CRED] = total


@njit(inline="always")
def _new_run(bs, bi, start_s):
    """A run of recessive bits begins (the tail of a frame or error frame)."""
    bs[B_RUN_START] = start_s
    bi[B_RUN_CRED] = 0


@njit
def _bus_off(node, t, pi, ni, nf, bi, ev, evt):
    bi[B_ANY_OFF] = 1
    ni[node, N_STATE] = S_OFF
    ni[node, N_OFFN] += 1
    nf[node, N_OFF_AT] = t
    ni[node, N_RSEEN] = 0
    ni[node, N_LOST] += ni[node, N_QUEUED]
    for s in range(pi.shape[0]):
        if pi[s, P_STATE] == QUEUED and pi[s, P_NODE] == node:
            pi[s, P_STATE] = RESERVED if pi[s, P_BABBLE] >= 0 else FREE
    ni[node, N_QUEUED] = 0
    ni[node, N_RBN] = 0  # what it had received is gone with its controller's state
    _emit(bi, ev, evt, EV_BUSOFF, node, node, t, t)


@njit
def _arbitrate(t_end, pi, pf, nf, bs):
    """(start, slot) of the next frame to go, slot -1 for none before t_end: at the earliest time a frame
    is ready on an idle bus, the lowest (arbitration key, sequence) wins."""
    free = bs[B_FREE]
    earliest = math.inf
    best = -1
    for s in range(pi.shape[0]):
        if pi[s, P_STATE] != QUEUED:
            continue
        sus = nf[pi[s, P_NODE], N_SUSPEND]
        r = pf[s] if pf[s] > sus else sus
        if r <= free:
            if best < 0 or pi[s, P_KEY] < pi[best, P_KEY] or (pi[s, P_KEY] == pi[best, P_KEY]
                                                               and pi[s, P_SEQ] < pi[best, P_SEQ]):
                best = s
        elif r < earliest:
            earliest = r
    if best >= 0:
        return (free, best) if free < t_end else (0.0, -1)
    if earliest >= t_end:
        return 0.0, -1
    for s in range(pi.shape[0]):  # the bus was idle: the frames ready at the earliest time compete
        if pi[s, P_STATE] != QUEUED:
            continue
        sus = nf[pi[s, P_NODE], N_SUSPEND]
        r = pf[s] if pf[s] > sus else sus
        if r <= earliest and (best < 0 or pi[s, P_KEY] < pi[best, P_KEY] or (
                pi[s, P_KEY] == pi[best, P_KEY] and pi[s, P_SEQ] < pi[best, P_SEQ])):
            best = s
    return earliest, best


@njit
def _deliver(slot, eof, pi, pdata, ni, bi, ev, evt, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd):
    """The frame reaches the other nodes at its end of frame: the row nodes that accept it get it in their
    inboxes here; the Python side gets an event when a tap, a Python node or a watcher wants the frame.
    The slot is free at once (its payload stays until Python next queues a frame, after it has handled
    the events; a babbler's payload is its template), but a watched frame's, which the watchers get.
    True when someone watches its ID."""
    sender = pi[slot, P_NODE]
    fid = pi[slot, P_FID]
    std = fid < N_STD_IDS
    off = 0
    for node in range(bi[B_NNODES]):
        if ni[node, N_STATE] == S_OFF:
            off |= 1 << node
        elif node != sender and ni[node, N_ROWS] != 0 and (ni[node, N_ACCALL] != 0 or (std and acc[node, fid] != 0)):
            k = ni[node, N_RBN]
            if k >= rbi.shape[1]:
                ni[node, N_RXOVR] += 1  # its receive FIFO is full: the frame is lost to it
                continue
            rbi[node, k, RB_FID], rbi[node, k, RB_EXT], rbi[node, k, RB_FD] = fid, pi[slot, P_EXT], pi[slot, P_FD]
            rbi[node, k, RB_BRS], rbi[node, k, RB_ESI] = pi[slot, P_BRS], pi[slot, P_ESI]
            rbi[node, k, RB_REMOTE], rbi[node, k, RB_DLC] = pi[slot, P_REMOTE], pi[slot, P_DLC]
            n = pi[slot, P_N]
            rbi[node, k, RB_N], rbi[node, k, RB_SEQ] = n, pi[slot, P_SEQ]
            rbt[node, k] = eof
            for i in range(n):
                rbd[node, k, i] = pdata[slot, i]
            ni[node, N_RBN] = k + 1
            ni[node, N_RXN] += 1
    bi[B_DELIVERED] += 1
    if bi[B_LOG] != 0:
        _log(bi, lgi, lgt, lgd, pi, pdata, slot, eof, np.int64(-1))
    if bi[B_TAPS] != 0 or not std or pyn[fid] != 0 or pi[slot, P_WATCHED] != 0:
        _emit_frame(bi, ev, evt, EV_DELIVER, slot, off, eof, eof, pi)
    if pi[slot, P_WATCHED] == 0:
        pi[slot, P_STATE] = RESERVED if pi[slot, P_BABBLE] >= 0 else FREE
    if bi[B_ANY_REC] != 0:
        # every node's controller received it without error, whatever its filter passes on
        left = 0
        for node in range(bi[B_NNODES]):
            if ni[node, N_REC] > 0 and node != sender and ni[node, N_STATE] != S_OFF:
                ni[node, N_REC] = 127 if ni[node, N_REC] > 127 else ni[node, N_REC] - 1
                _update_state(ni, node)
            if ni[node, N_REC] > 0:
                left = 1
        bi[B_ANY_REC] = left
    return pi[slot, P_WATCHED] != 0


@njit
def _transmit(start, slot, rule_corrupt, t_end, pi, pf, pdata, ni, nf, bs, bi, ev, evt, ld_v, ld_k, ld_tot, cycle_s,
              cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd):
    """One transmission attempt from start; RUN_WATCH when it delivered a watched frame."""
    node = pi[slot, P_NODE]
    passive = ni[node, N_STATE] == S_PASSIVE
    fd = pi[slot, P_FD] != 0
    esi = (passive and fd) or pi[slot, P_ESI] != 0
    nominal, data = bits_of_frame(pi[slot, P_FID], pi[slot, P_EXT] != 0, pi[slot, P_REMOTE] != 0, fd,
                                  pi[slot, P_BRS] != 0, esi, pi[slot, P_DLC], pdata[slot], pi[slot, P_N])
    bit, dbit = bs[B_BIT], bs[B_DBIT]
    _credit_recessive(start, ni, nf, bs, bi)  # its start of frame ends the recessive run
    if ni[node, N_TXF] != 0 or rule_corrupt:
        if ni[node, N_TXF] != 0:  # a bit error seen by the transmitter right after arbitration
            used = (13 if pi[slot, P_EXT] == 0 else 33) * bit
        else:  # a CRC error: the receivers signal it after the ACK delimiter
            used = (nominal - (TAIL_BITS - 3)) * bit + data * dbit
        end = start + used + (ERROR_FRAME_BITS + IFS_BITS) * bit
        load_add(ld_v, ld_k, ld_tot, cycle_s, start, end)
        bs[B_FREE] = end
        _new_run(bs, bi, end - RECESSIVE_TAIL_BITS * bit)
        bi[B_ERRORS] += 1
        ni[node, N_TXERR] += 1
        ni[node, N_TEC] += 8
        for other in range(bi[B_NNODES]):
            if other != node and ni[other, N_STATE] != S_OFF:
                ni[other, N_REC] += 1
                _update_state(ni, other)
                bi[B_ANY_REC] = 1
        if ni[node, N_TEC] > BUS_OFF_ABOVE:
            _bus_off(node, end, pi, ni, nf, bi, ev, evt)
        else:
            _update_state(ni, node)
            if ni[node, N_STATE] == S_PASSIVE:
                nf[node, N_SUSPEND] = end + SUSPEND_BITS * bit
        _emit(bi, ev, evt, EV_ERROR, node, node, start + used, start + used)
        if bi[B_LOG] != 0:
            _log(bi, lgi, lgt, lgd, pi, pdata, slot, start + used, node)
        return RUN_DONE  # the frame stays queued (unless bus off): automatic retransmission
    pi[slot, P_STATE] = SENT
    ni[node, N_QUEUED] -= 1
    end = start + nominal * bit + data * dbit
    eof = end - IFS_BITS * bit
    load_add(ld_v, ld_k, ld_tot, cycle_s, start, end)
    bs[B_FREE] = end
    _new_run(bs, bi, end - RECESSIVE_TAIL_BITS * bit)
    if passive:
        nf[node, N_SUSPEND] = end + SUSPEND_BITS * bit
    ni[node, N_TXN] += 1
    if ni[node, N_TEC] > 0:
        ni[node, N_TEC] -= 1
        _update_state(ni, node)
    bi[B_FRAMES] += 1
    fid, lat = pi[slot, P_FID], eof - pf[slot]
    if pi[slot, P_EXT] == 0:  # statistics by standard ID here; an extended ID's go to Python
        cnt[fid] += 1
        if lat > latmax[fid]:
            latmax[fid] = lat
    else:
        _emit_frame(bi, ev, evt, EV_SENT, slot, node, eof, lat, pi)
    if eof <= t_end:
        if _deliver(slot, eof, pi, pdata, ni, bi, ev, evt, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd):
            return RUN_WATCH
    else:
        bi[B_INFL] = slot
        bs[B_INFL_EOF] = eof
    return RUN_DONE


@njit
def _feed_babblers(pi, pf, pdata, ni, bs, bi, bab, bab_t, tpl_i, tpl_data):
    """A babbling node always has a frame pending from start to end: a copy of its template frame.
    bab (NB, 3): node and two slots reserved for it; bab_t (NB, 2): start, end. False when both of its
    slots still wait for Python to take their message (the run returns so that it can)."""
    for b in range(bab.shape[0]):
        node = bab[b, 0]
        if ni[node, N_QUEUED] != 0 or ni[node, N_STATE] == S_OFF:
            continue
        t = bab_t[b, 0] if bab_t[b, 0] > bs[B_FREE] else bs[B_FREE]
        if t >= bab_t[b, 1]:
            continue
        slot = bab[b, 1] if pi[bab[b, 1], P_STATE] == RESERVED else (
            bab[b, 2] if pi[bab[b, 2], P_STATE] == RESERVED else -1)
        if slot < 0:
            return False
        for c in range(PI_COLS):
            pi[slot, c] = tpl_i[b, c]
        for c in range(64):
            pdata[slot, c] = tpl_data[b, c]
        bi[B_SEQ] += 1
        pi[slot, P_SEQ] = bi[B_SEQ]
        pi[slot, P_STATE] = QUEUED
        pi[slot, P_NODE] = node
        pi[slot, P_BABBLE] = b
        pf[slot] = t
        ni[node, N_QUEUED] += 1
    return True


@njit
def bus_run(t_end, need_decision, decision, pi, pf, pdata, ni, nf, bs, bi, bab, bab_t, tpl_i, tpl_data, ev, evt,
            ld_v, ld_k, ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd):
    """Arbitrate, transmit and deliver every frame that starts before t_end, writing events for the Python
    side. Returns RUN_DONE when the window is done; RUN_WATCH after a delivery someone watches (it may
    queue new frames), RUN_DECIDE when a transmission needs Python's fault rules (pick in bi[B_PICK]),
    RUN_FULL when the event buffer is full: each of those is continued by calling again."""
    bi[B_NEV] = 0
    room = ev.shape[0] - 8  # one attempt writes at most 4 events
    if bi[B_PICK] >= 0:  # resuming with Python's decision on the picked frame
        slot = bi[B_PICK]
        bi[B_PICK] = -1
        if _transmit(bs[B_PICK_START], slot, decision, t_end, pi, pf, pdata, ni, nf, bs, bi, ev, evt, ld_v, ld_k,
                     ld_tot, cycle_s, cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd) == RUN_WATCH:
            return RUN_WATCH
    elif bi[B_INFL] >= 0 and bs[B_INFL_EOF] <= t_end:
        slot = bi[B_INFL]
        bi[B_INFL] = -1
        if _deliver(slot, bs[B_INFL_EOF], pi, pdata, ni, bi, ev, evt, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd):
            return RUN_WATCH
    while bi[B_INFL] < 0:
        if bi[B_NEV] >= room or bi[B_NLOG] >= lgi.shape[0] - 4:
            return RUN_FULL
        if bab.shape[0] and not _feed_babblers(pi, pf, pdata, ni, bs, bi, bab, bab_t, tpl_i, tpl_data):
            return RUN_FULL
        start, slot = _arbitrate(t_end, pi, pf, nf, bs)
        if slot < 0:
            break
        if need_decision and ni[pi[slot, P_NODE], N_TXF] == 0:
            bi[B_PICK] = slot
            bs[B_PICK_START] = start
            return RUN_DECIDE
        if _transmit(start, slot, np.bool_(False), t_end, pi, pf, pdata, ni, nf, bs, bi, ev, evt, ld_v, ld_k, ld_tot, cycle_s,
                     cnt, latmax, acc, pyn, rbi, rbt, rbd, lgi, lgt, lgd) == RUN_WATCH:
            return RUN_WATCH
    if bi[B_INFL] < 0:
        _credit_recessive(t_end, ni, nf, bs, bi)  # the bus idles to the window's end
    if t_end > bs[B_T_END]:
        bs[B_T_END] = t_end
    return RUN_DONE


@njit(inline="always")
def _free_slot(pi):
    for s in range(pi.shape[0]):
        if pi[s, P_STATE] == FREE:
            return s
    return -1


@njit(inline="always")
def _enqueue(pi, pf, pdata, ni, bi, ovw, key, node, cyclic, fid, ext, fd, brs, esi, remote, dlc, n, watched, t, data):
    """A frame into a free slot of the pending table, queued at its node. A cyclic frame replaces the frame of
    its ID still queued at the node; a node that is bus off, or whose queue is full, loses the frame.
    Returns the slot, ENQ_LOST, or ENQ_NO_SLOT (nothing changed: grow the table and call again)."""
    slot = _free_slot(pi)
    if slot < 0:
        return ENQ_NO_SLOT
    if ni[node, N_STATE] == S_OFF:
        ni[node, N_LOST] += 1
        return ENQ_LOST
    if cyclic:
        for s in range(pi.shape[0]):
            if pi[s, P_STATE] == QUEUED and pi[s, P_NODE] == node and pi[s, P_FID] == fid and pi[s, P_CYCLIC] != 0:
                pi[s, P_STATE] = FREE  # the stale sample is never sent
                ni[node, N_QUEUED] -= 1
                ni[node, N_OVW] += 1
                ovw[fid] += 1
                break
    if ni[node, N_QUEUED] >= ni[node, N_LIMIT]:
        ni[node, N_LOST] += 1
        return ENQ_LOST
    bi[B_SEQ] += 1
    pi[slot, P_STATE], pi[slot, P_SEQ], pi[slot, P_KEY], pi[slot, P_NODE] = QUEUED, bi[B_SEQ], key, node
    pi[slot, P_CYCLIC], pi[slot, P_FID], pi[slot, P_EXT], pi[slot, P_FD] = cyclic, fid, ext, fd
    pi[slot, P_BRS], pi[slot, P_ESI], pi[slot, P_REMOTE], pi[slot, P_DLC] = brs, esi, remote, dlc
    pi[slot, P_N], pi[slot, P_WATCHED], pi[slot, P_BABBLE] = n, watched, -1
    for i in range(n):
        pdata[slot, i] = data[i]
    pf[slot] = t
    ni[node, N_QUEUED] += 1
    return slot


@njit
def enqueue(pi, pf, pdata, ni, bi, ovw, key, node, cyclic, fid, ext, fd, brs, esi, remote, dlc, n, watched, t, data):
    """One frame from the Python side (see _enqueue)."""
    return _enqueue(pi, pf, pdata, ni, bi, ovw, key, node, cyclic, fid, ext, fd, brs, esi, remote, dlc, n, watched,
                    t, data)


@njit
def enqueue_rows(pi, pf, pdata, ni, bi, ovw, cyc, wat, first, count, nodes, fids, fd, brs, lens, data, t):
    """Standard data frames from rows (node, ID, FD and BRS flags, length, payload row, ready time), rows
    first..count-1 in order. Returns the row it stopped at: count when done, or the first row that found no
    free slot (grow the table and call again from there)."""
    for r in range(first, count):
        fid = fids[r]
        slot = _enqueue(pi, pf, pdata, ni, bi, ovw, (fid & 0x7FF) << 21, nodes[r], cyc[fid], fid, 0, fd[r], brs[r],
                        0, 0, lens[r], lens[r], wat[fid], t[r], data[r])
        if slot == ENQ_NO_SLOT:
            return r
    return count


@njit
def take_inboxes(ni, idx, rbi, rbt, lag, t0, skip_id, common_id, todo):
    """Empty the row inboxes of nodes idx (the joint modules at the end of a cycle): todo gets (node's
    position in idx, row) of every frame but skip_id's (SYNC); returns (the latest receive time + the
    node's lag, relative to t0, 0 for none; the count in todo; 1 when each node got exactly one frame and
    it is the same common_id frame, so that one decoding serves them all)."""
    act = 0.0
    n = 0
    common = 1
    seq = -1
    for p in range(idx.shape[0]):
        node = idx[p]
        got = 0
        for i in range(ni[node, N_RBN]):
            if rbi[node, i, RB_FID] == skip_id and rbi[node, i, RB_EXT] == 0:
                continue
            a = rbt[node, i] + lag[p] - t0
            if a > act:
                act = a
            todo[n, 0], todo[n, 1] = p, i
            n += 1
            got += 1
            if rbi[node, i, RB_FID] != common_id or rbi[node, i, RB_EXT] != 0 or (seq >= 0 and rbi[node, i, RB_SEQ] != seq):
                common = 0
            seq = rbi[node, i, RB_SEQ]
        if got != 1:
            common = 0
        ni[node, N_RBN] = 0
    return act, n, common


@njit
def late_flags(count, rbi, rbt, is_sensor, opened_s, late):
    """late[i] = 1 for each received standard sensor frame (is_sensor by ID) that arrived before opened_s
    (this cycle's SYNC reception, inf when none came); returns how many."""
    n = 0
    for i in range(count):
        fid = rbi[i, RB_FID]
        x = 1 if (rbi[i, RB_EXT] == 0 and 0 <= fid < is_sensor.shape[0] and is_sensor[fid] != 0
                  and rbt[i] < opened_s) else 0
        late[i] = x
        n += x
    return n


class _IntField:
    def __init__(self, col: int):
        self.col = col

    def __get__(self, obj, cls=None):
        return self if obj is None else int(obj._bus._ni[obj.index, self.col])

    def __set__(self, obj, value) -> None:
        obj._bus._ni[obj.index, self.col] = int(value)


class _TimeField:
    def __init__(self, col: int, none_if_nan: bool = True):
        self.col, self.none_if_nan = col, none_if_nan

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        v = float(obj._bus._nf[obj.index, self.col])
        return None if (self.none_if_nan and v != v) else v

    def __set__(self, obj, value) -> None:
        obj._bus._nf[obj.index, self.col] = math.nan if value is None else float(value)


class Node:
    """One bus node: a named view of its row in the bus's arrays, its inbox and acceptance filter."""

    tec = _IntField(N_TEC)
    rec = _IntField(N_REC)
    recovery_seen = _IntField(N_RSEEN)
    tx_frames = _IntField(N_TXN)
    tx_errors = _IntField(N_TXERR)
    lost = _IntField(N_LOST)  # frames refused: queue full or the node bus off
    bus_off_count = _IntField(N_OFFN)
    rx_frames = _IntField(N_RXN)  # frames its acceptance filter passed on
    overwritten = _IntField(N_OVW)  # cyclic frames replaced in the queue by a newer one before they were sent
    rx_overflow = _IntField(N_RXOVR)  # a row node's receive FIFO was full: frames lost to it
    suspend_until_s = _TimeField(N_SUSPEND, none_if_nan=False)
    bus_off_at_s = _TimeField(N_OFF_AT)
    recovered_at_s = _TimeField(N_REC_AT)

    def __init__(self, bus: "TimedBus", index: int, name: str, cfg: NodeConfig, accept: frozenset[int] | None,
                 rows: bool = False):
        self._bus, self.index, self.name, self.cfg, self.accept, self.rows = bus, index, name, cfg, accept, rows
        self.inbox: list[can.Message] = []  # a Python node's (a row node's inbox is in the bus's arrays)

    def accepts(self, fid: int) -> bool:
        return self.accept is None or fid in self.accept

    @property
    def state(self) -> ErrorState:
        return _STATE_OF[int(self._bus._ni[self.index, N_STATE])]

    @property
    def transceiver_fault(self) -> bool:
        return bool(self._bus._ni[self.index, N_TXF])

    @transceiver_fault.setter
    def transceiver_fault(self, on: bool) -> None:
        self._bus._ni[self.index, N_TXF] = 1 if on else 0

    @property
    def queued(self) -> int:
        return int(self._bus._ni[self.index, N_QUEUED])

    def summary(self) -> dict:
        return {"name": self.name, "state": self.state.value, "tec": self.tec, "rec": self.rec,
                "tx_frames": self.tx_frames, "rx_frames": self.rx_frames, "tx_errors": self.tx_errors,
                "overwritten": self.overwritten, "lost": self.lost, "rx_overflow": self.rx_overflow,
                "bus_off_count": self.bus_off_count,
                "bus_off_at_s": None if self.bus_off_at_s is None else round(self.bus_off_at_s, 6)}


@dataclass
class FrameRule:
    """A fault on matching frames: 'drop', 'delay' (delay_s), 'corrupt' (CAN CRC error) or 'payload'
    (a payload bit flipped before the CAN controller: the CAN CRC is good, the E2E CRC is not)."""

    action: str
    ids: frozenset[int] | None  # None: every frame
    start_s: float
    end_s: float
    probability: float
    rng: random.Random
    sender: str | None = None
    delay_s: float = 0.0
    hits: int = 0

    def fires(self, msg: can.Message, sender: str, t_s: float) -> bool:
        if not self.start_s <= t_s < self.end_s:
            return False
        if self.ids is not None and msg.arbitration_id not in self.ids:
            return False
        if self.sender is not None and sender != self.sender:
            return False
        if self.probability < 1.0 and self.rng.random() >= self.probability:
            return False
        self.hits += 1
        return True


@dataclass
class Babbler:
    """A node flooding the bus with one frame from start_s to end_s (it always has one pending)."""

    node: str
    msg: can.Message
    start_s: float
    end_s: float


@njit
def load_at(ring_v, ring_k, tot, k, v):
    """Bus time v in cycle k: kept one by one in a ring of the last cycles; a cycle that leaves the ring
    (or one far behind the newest) is folded into the running total and peak (tot: total, peak, newest)."""
    R = ring_v.shape[0]
    slot = k % R
    occ = ring_k[slot]
    if occ == k:
        ring_v[slot] += v
    elif occ < k:
        if occ >= 0:
            tot[0] += ring_v[slot]
            if ring_v[slot] > tot[1]:
                tot[1] = ring_v[slot]
        ring_k[slot] = k
        ring_v[slot] = v
        if k > tot[2]:
            tot[2] = k
    else:
        tot[0] += v
        if v > tot[1]:
            tot[1] = v


@njit
def load_add(ring_v, ring_k, tot, cycle_s, start, end):
    """Bus time on the wire from start to end, split over the cycles it falls in."""
    k = int(start / cycle_s + 1e-12)
    t = start
    while t < end - 1e-15:
        edge = (k + 1) * cycle_s
        seg_end = end if end < edge else edge
        load_at(ring_v, ring_k, tot, k, seg_end - t)
        t = seg_end
        k += 1


class CycleLoad:
    """Bus time per control cycle k (t in [k c, (k+1) c)): the load figures of both bus models.

    Memory stays bounded however long a run lasts (hil-sim serve runs for hours): the last
    2 x `keep_cycles` cycles are kept one by one in a ring (for window() and late additions); older ones
    are folded into a running total and peak. The compiled bus adds to the arrays directly."""

    def __init__(self, cycle_s: float, keep_cycles: int = 4096):
        self.cycle_s = cycle_s
        self.keep_cycles = keep_cycles
        self.ring_v = np.zeros(2 * keep_cycles)
        self.ring_k = np.full(2 * keep_cycles, -1, dtype=np.int64)
        self.tot = np.array([0.0, 0.0, -1.0])  # folded bus time, folded peak, newest cycle

    @property
    def busy(self) -> dict[int, float]:
        """The cycles kept one by one."""
        return {int(k): float(v) for k, v in zip(self.ring_k, self.ring_v) if k >= 0}

    def add(self, start: float, end: float) -> None:
        """Bus time on the wire, split over the cycles it falls in."""
        load_add(self.ring_v, self.ring_k, self.tot, self.cycle_s, float(start), float(end))

    def add_demand(self, t: float, duration_s: float) -> None:
        """Bus time a frame sent at t asks of its cycle (no queuing: may exceed the cycle)."""
        load_at(self.ring_v, self.ring_k, self.tot, int(t / self.cycle_s + 1e-9), float(duration_s))

    def mean(self, duration_s: float) -> float:
        """Mean load over the cycles of the first duration_s (the folded ones all lie within it)."""
        cycles = max(1, int(round(duration_s / self.cycle_s)))
        kept = (self.ring_k >= 0) & (self.ring_k < cycles)
        return (float(self.tot[0]) + float(self.ring_v[kept].sum())) / (cycles * self.cycle_s)

    def peak(self) -> float:
        return max(float(self.tot[1]), float(self.ring_v.max(initial=0.0))) / self.cycle_s

    def window(self, k0: int, k1: int) -> tuple[float, float]:
        """(mean, peak) load over cycles [k0, k1), of those still kept one by one."""
        R = len(self.ring_v)
        first = max(k0, int(self.tot[2]) - R + 1)
        loads = [float(self.ring_v[k % R]) / self.cycle_s if self.ring_k[k % R] == k else 0.0
                 for k in range(first, k1)]
        return sum(loads) / max(1, len(loads)), max(loads, default=0.0)


class TimedBus:
    """The loop's bus with timing (see the module doc). Implements the loop's Bus protocol.

    The arbitration, transmission, error confinement and delivery run in the compiled `bus_run` on flat
    arrays. A row node (`add_node(..., rows=True)`) receives into arrays that the kernel fills
    (`receive_rows`); frames can be queued from rows (`send_rows`) without a python-can message: one is
    made only when a tap, a Python node or a watcher wants the frame. This class keeps the messages,
    the Python nodes' inboxes, taps, watchers, fault rules and statistics by ID, and handles the events
    each run writes, in bus order."""

    model = "timed"
    _EVENTS = 256
    _MAX_NODES = 62  # the delivery event carries the bus-off nodes as a bit mask

    def __init__(self, bitrate: float, data_bitrate: float | None, cycle_s: float, cyclic_ids: frozenset[int]):
        self.bitrate = float(bitrate)
        self.data_bitrate = float(data_bitrate or bitrate)
        self.cycle_s = cycle_s
        self.cyclic_ids = cyclic_ids
        self.nodes: dict[str, Node] = {}
        self._node_list: list[Node] = []
        self.taps: list[Callable[[can.Message, str], None]] = []
        self._tap_ids: list[frozenset[int] | None] = []
        self.watchers: dict[int, list[Callable[[can.Message, float], None]]] = defaultdict(list)
        self.rules: list[FrameRule] = []
        self.babblers: list[Babbler] = []
        self._receivers: dict[int, list[Node]] = {}
        self._watched_ids: set[int] = set()
        # the compiled core's arrays
        self._run_args: tuple | None = None  # run_arrays()'s, made on first use
        self._pi = np.zeros((0, PI_COLS), dtype=np.int64)
        self._pf = np.zeros(0)
        self._pdata = np.zeros((0, 64), dtype=np.uint8)
        self._msgs: list[can.Message | None] = []  # the message of a frame queued from Python, by slot
        self._mseq: list[int] = []  # ... and the sequence number it was queued with (a row frame has none)
        self._grow(64)
        self._ni = np.zeros((0, NI_COLS), dtype=np.int64)
        self._nf = np.full((0, NF_COLS), math.nan)
        self._acc = np.zeros((0, N_STD_IDS), dtype=np.uint8)
        self._rbi = np.zeros((0, RB_CAP, RB_COLS), dtype=np.int64)
        self._rbt = np.zeros((0, RB_CAP))
        self._rbd = np.zeros((0, RB_CAP, 64), dtype=np.uint8)
        self._grow_nodes(8)
        self._bs = np.zeros(BS_LEN)
        self._bs[B_BIT], self._bs[B_DBIT] = 1.0 / self.bitrate, 1.0 / self.data_bitrate
        self._bi = np.zeros(BI_LEN, dtype=np.int64)
        self._bi[B_INFL] = self._bi[B_PICK] = -1
        self._ev = np.zeros((self._EVENTS, EV_COLS), dtype=np.int64)
        self._lgi = np.zeros((LG_CAP, LG_COLS), dtype=np.int64)
        self._lgt = np.zeros(LG_CAP)
        self._lgd = np.zeros((LG_CAP, 64), dtype=np.uint8)
        self.row_taps: list[Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]] = []
        self._evt = np.zeros((self._EVENTS, 2))
        self._bab_synced = 0
        self._bab = np.zeros((0, 3), dtype=np.int64)
        self._bab_t = np.zeros((0, 2))
        self._tpl_i = np.zeros((0, PI_COLS), dtype=np.int64)
        self._tpl_data = np.zeros((0, 64), dtype=np.uint8)
        # by standard ID: cyclic, watched, wanted by the Python side (a Python node, a watcher or a filtered tap)
        self._cyc = np.zeros(N_STD_IDS, dtype=np.uint8)
        for fid in cyclic_ids:
            if 0 <= fid < N_STD_IDS:
                self._cyc[fid] = 1
        self._wat = np.zeros(N_STD_IDS, dtype=np.uint8)
        self._pyn = np.zeros(N_STD_IDS, dtype=np.uint8)
        self._python_ids: set[int] = set()
        self._pyn_dirty = False
        # statistics
        self.load = CycleLoad(cycle_s)
        self._cnt = np.zeros(N_STD_IDS, dtype=np.int64)  # frames sent by standard ID (the kernel counts them)
        self._latmax = np.zeros(N_STD_IDS)  # worst queued-to-received latency by standard ID
        self._ovw = np.zeros(N_STD_IDS, dtype=np.int64)  # cyclic frames replaced before being sent, by ID
        self._count_ext: dict[int, int] = defaultdict(int)
        self._latency_ext: dict[int, float] = defaultdict(float)
        self.late_by_id: dict[int, int] = defaultdict(int)

    @property
    def frames(self) -> int:
        return int(self._bi[B_FRAMES])

    @property
    def delivered(self) -> int:
        """Frames that reached the other nodes (a frame still on the wire at the end is sent, not delivered)."""
        return int(self._bi[B_DELIVERED])

    @property
    def count_by_id(self) -> dict[int, int]:
        """Frames sent by ID."""
        out = {int(k): int(self._cnt[k]) for k in np.flatnonzero(self._cnt)}
        out.update(self._count_ext)
        return out

    @property
    def latency_max_by_id(self) -> dict[int, float]:
        """Worst latency by ID, from the frame being queued to its reception."""
        out = {int(k): float(self._latmax[k]) for k in np.flatnonzero(self._cnt)}
        out.update(self._latency_ext)
        return out

    @property
    def overwritten_by_id(self) -> dict[int, int]:
        """Cyclic frames replaced in their node's queue before they were sent, by ID."""
        return {int(k): int(self._ovw[k]) for k in np.flatnonzero(self._ovw)}

    @property
    def error_frames(self) -> int:
        return int(self._bi[B_ERRORS])

    @property
    def free_s(self) -> float:
        """The bus is idle from this time."""
        return float(self._bs[B_FREE])

    @property
    def t_end_s(self) -> float:
        return float(self._bs[B_T_END])

    def _grow(self, extra: int) -> None:
        self._run_args = None
        self._pi = np.concatenate([self._pi, np.zeros((extra, PI_COLS), dtype=np.int64)])
        self._pf = np.concatenate([self._pf, np.zeros(extra)])
        self._pdata = np.concatenate([self._pdata, np.zeros((extra, 64), dtype=np.uint8)])
        self._msgs.extend([None] * extra)
        self._mseq.extend([-1] * extra)

    def _grow_nodes(self, extra: int) -> None:
        self._run_args = None
        self._ni = np.concatenate([self._ni, np.zeros((extra, NI_COLS), dtype=np.int64)])
        self._nf = np.concatenate([self._nf, np.full((extra, NF_COLS), math.nan)])
        self._acc = np.concatenate([self._acc, np.zeros((extra, N_STD_IDS), dtype=np.uint8)])
        self._rbi = np.concatenate([self._rbi, np.zeros((extra, RB_CAP, RB_COLS), dtype=np.int64)])
        self._rbt = np.concatenate([self._rbt, np.zeros((extra, RB_CAP))])
        self._rbd = np.concatenate([self._rbd, np.zeros((extra, RB_CAP, 64), dtype=np.uint8)])

    # ---- nodes
    def add_node(self, name: str, cfg: NodeConfig | None = None, accept: frozenset[int] | None = None,
                 rows: bool = False) -> Node:
        """A node with its acceptance filter (None: every frame). rows: it receives into the bus's arrays
        (receive_rows; receive() still makes messages of them), which needs a filter of standard IDs."""
        k = len(self._node_list)
        if k >= self._MAX_NODES:
            raise ValueError(f"node {name!r}: the bus model holds at most {self._MAX_NODES} nodes")
        if rows and accept is not None and any(not 0 <= fid < N_STD_IDS for fid in accept):
            raise ValueError(f"node {name!r}: a row node's acceptance filter takes standard IDs only (0 to 0x7FF)")
        if k >= len(self._ni):
            self._grow_nodes(len(self._ni))
        cfg = cfg or NodeConfig()
        self._ni[k] = 0
        self._ni[k, N_AUTO] = 1 if cfg.auto_recovery else 0
        self._ni[k, N_LIMIT] = cfg.tx_queue_frames
        self._ni[k, N_ROWS] = 1 if rows else 0
        self._ni[k, N_ACCALL] = 1 if accept is None else 0
        self._acc[k] = 0
        for fid in accept or ():
            if 0 <= fid < N_STD_IDS:
                self._acc[k, fid] = 1
        self._nf[k] = (0.0, math.nan, math.nan)
        node = self.nodes[name] = Node(self, k, name, cfg, accept, rows)
        self._node_list.append(node)
        self._bi[B_NNODES] = k + 1
        self._receivers.clear()
        self._pyn_dirty = True
        return node

    def node(self, name: str) -> Node:
        """The named node; one first met as a sender (an outside process, a babbler) only transmits:
        nobody would read its inbox."""
        n = self.nodes.get(name)
        if n is None:
            n = self.add_node(name, accept=frozenset())
        return n

    def sender_index(self, name: str) -> int:
        """The frame log's sender index of the named node (LG_SENDER; node() makes a sender-only one)."""
        return self.node(name).index

    def add_tap(self, tap: Callable[[can.Message, str], None], ids: frozenset[int] | None = None) -> None:
        """Call tap(msg, sender) at each delivery, in bus order (and for each error frame, with a message
        flagged as one); ids: only the deliveries of these standard IDs (no error frames)."""
        self.taps.append(tap)
        self._tap_ids.append(ids)
        self._pyn_dirty = True

    def add_row_tap(self, tap: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]) -> None:
        """Call tap(count, rows, times, payloads) with every delivered frame and error frame in bus order, in
        batches (rows of LG_* columns, flags EF_*; valid during the call): a recorder that needs no
        python-can message per frame."""
        self.row_taps.append(tap)
        self._bi[B_LOG] = 1

    def watch(self, frame_id: int, callback: Callable[[can.Message, float], None]) -> None:
        """Call back at each delivery of this ID (the joint modules sample on SYNC this way)."""
        self.watchers[frame_id].append(callback)
        self._watched_ids.add(frame_id)
        if 0 <= frame_id < N_STD_IDS:
            self._wat[frame_id] = 1
        self._pyn_dirty = True

    def _update_python_wants(self) -> None:
        """Which standard IDs the Python side must see (for the kernel's delivery)."""
        pyn = self._pyn
        pyn[:] = 0
        for n in self._node_list:
            if n.rows:
                continue
            if n.accept is None:
                pyn[:] = 1
                break
            for fid in n.accept:
                if 0 <= fid < N_STD_IDS:
                    pyn[fid] = 1
        # what Python nodes and taps see, watchers aside (sole_watcher)
        self._python_ids = set(np.flatnonzero(pyn).tolist())
        for ids in self._tap_ids:
            self._python_ids.update(ids or ())
        for fid in self._watched_ids:
            if 0 <= fid < N_STD_IDS:
                pyn[fid] = 1
        for ids in self._tap_ids:
            for fid in ids or ():
                if 0 <= fid < N_STD_IDS:
                    pyn[fid] = 1
        self._bi[B_TAPS] = 1 if any(ids is None for ids in self._tap_ids) else 0
        self._pyn_dirty = False

    # ---- sending and receiving
    def send(self, sender: str, msg: can.Message, t_s: float | None = None) -> None:
        """Queue a frame at `sender`, ready at t_s (default: its timestamp)."""
        node = self.nodes.get(sender) or self.node(sender)
        t = msg.timestamp if t_s is None else t_s
        for rule in self.rules:
            if rule.action in ("drop", "delay", "payload") and rule.fires(msg, sender, t):
                if rule.action == "drop":
                    return  # lost in the sender before it reached its CAN controller
                if rule.action == "delay":
                    t += rule.delay_s
                else:
                    msg = _flip_payload_bit(msg, rule.rng)
        fid = msg.arbitration_id
        remote, ext = msg.is_remote_frame, msg.is_extended_id
        cyclic = not ext and fid in self.cyclic_ids
        data = msg.data if type(msg.data) is bytearray else bytearray(msg.data or b"")
        n = 0 if remote else len(data)
        if n > 64:
            raise ValueError(f"frame 0x{fid:X}: {n} data bytes, CAN FD carries at most 64")
        dlc = wire_dlc(msg, n)
        key = (fid & 0x7FF) << 21 if not (ext or remote) else arbitration_int(msg)
        while True:
            slot = enqueue(self._pi, self._pf, self._pdata, self._ni, self._bi, self._ovw, key, node.index, cyclic,
                           fid, ext, bool(msg.is_fd), bool(msg.bitrate_switch), bool(msg.error_state_indicator),
                           remote, dlc, n, fid in self._watched_ids, float(t), data)
            if slot != ENQ_NO_SLOT:
                break
            self._grow(len(self._pf))
        if slot >= 0:
            self._msgs[slot] = msg
            self._mseq[slot] = int(self._pi[slot, P_SEQ])

    def send_rows(self, count: int, nodes: np.ndarray, fids: np.ndarray, fd: np.ndarray, brs: np.ndarray,
                  lens: np.ndarray, data: np.ndarray, t_s: np.ndarray) -> None:
        """Queue `count` standard data frames from rows (int64 node indices, IDs, FD and BRS flags and
        lengths, a uint8 payload row each, float ready times), in row order: no python-can message is made
        unless a tap, a Python node or a watcher wants the frame, or a fault rule may act on it."""
        if self.rules:
            names = self._node_list
            for r in range(count):
                self.send(names[int(nodes[r])].name, can.Message(
                    arbitration_id=int(fids[r]), is_extended_id=False, data=bytes(data[r, :int(lens[r])]),
                    is_fd=bool(fd[r]), bitrate_switch=bool(brs[r]), timestamp=float(t_s[r])), float(t_s[r]))
            return
        r = 0
        while True:
            r = enqueue_rows(self._pi, self._pf, self._pdata, self._ni, self._bi, self._ovw, self._cyc, self._wat, r,
                             count, nodes, fids, fd, brs, lens, data, t_s)
            if r >= count:
                return
            self._grow(len(self._pf))

    def receive(self, node: str) -> list[can.Message]:
        n = self.node(node)
        if n.rows:
            return [self._row_message(n.index, i) for i in range(self.take_rows(node)[0])]
        box, n.inbox = n.inbox, []
        return box

    def take_rows(self, node: str) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """Empty a row node's inbox: (count, int64 rows of RB_COLS, receive times, payloads), the first
        `count` rows of each being the frames in arrival order (valid until the next run)."""
        k = self.nodes[node].index
        count = int(self._ni[k, N_RBN])
        self._ni[k, N_RBN] = 0
        return count, self._rbi[k], self._rbt[k], self._rbd[k]

    def take_inboxes(self, idx: np.ndarray, lag_s: np.ndarray, t0: float, skip_id: int, common_id: int,
                     todo: np.ndarray) -> tuple[float, int, int]:
        """Empty several row inboxes at once (see the kernel take_inboxes); the frames are then in
        rbi, rbt, rbd (row_arrays) until the next run."""
        return take_inboxes(self._ni, idx, self._rbi, self._rbt, lag_s, t0, skip_id, common_id, todo)

    @property
    def row_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every row node's inbox: rbi (nodes, RB_CAP, RB_COLS), rbt, rbd, by node index."""
        return self._rbi, self._rbt, self._rbd

    def _row_message(self, k: int, i: int) -> can.Message:
        r = self._rbi[k, i].tolist()
        if _plain(r[RB_EXT], r[RB_REMOTE], r[RB_ESI], r[RB_FD], r[RB_BRS], r[RB_DLC], r[RB_N]):
            return protocol.message(r[RB_FID], bytes(self._rbd[k, i, :r[RB_N]]), float(self._rbt[k, i]), bool(r[RB_FD]))
        return can.Message(timestamp=float(self._rbt[k, i]), arbitration_id=r[RB_FID], is_extended_id=bool(r[RB_EXT]),
                           is_remote_frame=bool(r[RB_REMOTE]), dlc=r[RB_DLC], data=bytes(self._rbd[k, i, :r[RB_N]]),
                           is_fd=bool(r[RB_FD]), bitrate_switch=bool(r[RB_BRS]), error_state_indicator=bool(r[RB_ESI]))

    def _message(self, slot: int) -> can.Message:
        """The message of a pending frame: the one it was queued with, or made from its row."""
        pi = self._pi[slot].tolist()
        if self._mseq[slot] == pi[P_SEQ]:
            return self._msgs[slot]
        if pi[P_BABBLE] >= 0:  # a copy of the babbler's frame, made when first wanted
            msg = self._babble_msg(slot)
        elif _plain(pi[P_EXT], pi[P_REMOTE], pi[P_ESI], pi[P_FD], pi[P_BRS], pi[P_DLC], pi[P_N]):
            msg = protocol.message(pi[P_FID], bytes(self._pdata[slot, :pi[P_N]]), float(self._pf[slot]), bool(pi[P_FD]))
        else:
            msg = can.Message(timestamp=float(self._pf[slot]), arbitration_id=pi[P_FID], is_extended_id=bool(pi[P_EXT]),
                              is_remote_frame=bool(pi[P_REMOTE]), dlc=pi[P_DLC],
                              data=bytes(self._pdata[slot, :pi[P_N]]), is_fd=bool(pi[P_FD]),
                              bitrate_switch=bool(pi[P_BRS]), error_state_indicator=bool(pi[P_ESI]))
        self._msgs[slot], self._mseq[slot] = msg, pi[P_SEQ]
        return msg

    def count_late(self, frame_id: int) -> None:
        self.late_by_id[frame_id] += 1

    # ---- time
    def run_arrays(self) -> tuple:
        """bus_run's arrays after its first three arguments: one tuple until an array is replaced (the
        pending table and the node arrays grow, a babbler's template is added), the calls come every tick."""
        if self._run_args is not None:
            return self._run_args
        ld = self.load
        self._run_args = (
            self._pi, self._pf, self._pdata, self._ni, self._nf, self._bs, self._bi, self._bab, self._bab_t,
            self._tpl_i, self._tpl_data, self._ev, self._evt, ld.ring_v, ld.ring_k, ld.tot, ld.cycle_s, self._cnt,
            self._latmax, self._acc, self._pyn, self._rbi, self._rbt, self._rbd, self._lgi, self._lgt, self._lgd)
        return self._run_args

    @property
    def row_queue_arrays(self) -> tuple:
        """enqueue_rows's bus arrays after the pending table's: overwrite counts, cyclic and watched IDs."""
        return self._ovw, self._cyc, self._wat

    def sole_watcher(self, frame_id: int) -> bool:
        """True when the one consumer of this standard ID's deliveries on the Python side is its one
        watcher (no tap, Python node or fault rule sees it): a compiled run may then act on it itself."""
        if self._pyn_dirty:
            self._update_python_wants()
        return (not self.rules and not self._bi[B_TAPS] and frame_id not in self._python_ids
                and len(self.watchers.get(frame_id, ())) == 1)

    def run_until(self, t_end: float, run: Callable | None = None) -> None:
        """Arbitrate, transmit and deliver every frame that starts before t_end. run: bus_run's stand-in
        for a run that needs no fault rule's decision, called with t_end (kernels.bus_run_sampling)."""
        self.prepare_run()
        need = any(r.action == "corrupt" for r in self.rules)
        decision = False
        while True:
            if run is not None and not need:
                status = run(t_end)
            else:
                status = bus_run(t_end, need, decision, *self.run_arrays())
            done, decision = self.after_run(status)
            if done:
                return

    def prepare_run(self) -> None:
        """What a run of the kernel needs first: babblers added and the Python side's wants up to date."""
        if len(self.babblers) != self._bab_synced:
            self._sync_babblers()
        if self._pyn_dirty:
            self._update_python_wants()

    def after_run(self, status: int) -> tuple[bool, bool]:
        """The Python side of one kernel run that returned status: its events (statistics, Python inboxes,
        taps), its frame log to the row taps, a watched delivery's watchers, a fault rule's decision.
        Returns (the window is done, the decision to resume with)."""
        watched = self._handle_events() if self._bi[B_NEV] else None
        if self._bi[B_NLOG]:
            count = int(self._bi[B_NLOG])
            self._bi[B_NLOG] = 0
            for tap in self.row_taps:
                tap(count, self._lgi, self._lgt, self._lgd)
        if status == RUN_DONE:
            return True, False
        if status == RUN_WATCH:
            slot, eof = watched
            self._run_watchers(self._take(slot), eof)
        elif status == RUN_DECIDE:
            slot = int(self._bi[B_PICK])
            msg = self._message(slot)
            sender = self._node_list[int(self._pi[slot, P_NODE])].name
            start = float(self._bs[B_PICK_START])
            return False, any(r.action == "corrupt" and r.fires(msg, sender, start) for r in self.rules)
        return False, False

    def _run_watchers(self, msg: can.Message, eof: float) -> None:
        for cb in self.watchers.get(msg.arbitration_id, ()):
            cb(msg, eof)

    def _take(self, slot: int) -> can.Message:
        """The delivered frame's message; its slot is free again."""
        msg = self._message(slot)
        self._msgs[slot], self._mseq[slot] = None, -1
        self._pi[slot, P_STATE] = RESERVED if self._pi[slot, P_BABBLE] >= 0 else FREE
        return msg

    def _handle_events(self) -> tuple[int, float] | None:
        """The Python side of the events of the last run, in order: statistics, Python inboxes, taps.
        Returns (slot, eof) of a final watched delivery, whose watchers the caller runs."""
        nodes, msgs, mseq, ni = self._node_list, self._msgs, self._mseq, self._ni
        watched = None
        n_ev = int(self._bi[B_NEV])
        times = self._evt[:n_ev].tolist()
        for k, (kind, a, b, seq, sender, fid, flags, lens) in enumerate(self._ev[:n_ev].tolist()):
            if kind == EV_DELIVER:
                eof = times[k][0]
                if mseq[a] == seq:
                    msg = msgs[a]
                    msg.timestamp = eof
                else:
                    msg = self._event_message(a, fid, flags, lens, eof)
                receivers = self._receivers.get(fid if not flags & EF_EXT else -1 - fid)
                if receivers is None:
                    receivers = self._receivers[fid if not flags & EF_EXT else -1 - fid] = [
                        n for n in nodes if not n.rows and n.accepts(fid)]
                for node in receivers:
                    if node.index == sender or (b >> node.index) & 1:
                        continue
                    node.inbox.append(msg)
                    ni[node.index, N_RXN] += 1
                if self.taps:
                    name = nodes[sender].name
                    for tap, ids in zip(self.taps, self._tap_ids):
                        if ids is None or fid in ids:
                            tap(msg, name)
                if flags & EF_WATCHED:
                    msgs[a], mseq[a] = msg, seq
                    if k == n_ev - 1:
                        watched = (a, eof)  # the last event of a RUN_WATCH return
                    else:
                        self._take(a)
            elif kind == EV_SENT:  # an extended ID's statistics
                self._count_ext[fid] += 1
                lat = times[k][1]
                if lat > self._latency_ext[fid]:
                    self._latency_ext[fid] = lat
            elif kind == EV_ERROR:
                err = can.Message(timestamp=times[k][0], is_error_frame=True, arbitration_id=0,
                                  is_extended_id=False, dlc=0, data=b"")
                for tap, ids in zip(self.taps, self._tap_ids):
                    if ids is None:
                        tap(err, nodes[a].name)
            elif kind == EV_BUSOFF:
                nodes[a].inbox.clear()
        return watched

    def _event_message(self, slot: int, fid: int, flags: int, lens: int, eof: float) -> can.Message:
        """The message of a delivered frame queued as a row or a babbler's, from its event and payload."""
        b = flags >> EF_BABBLE_SHIFT
        if b:
            m = self.babblers[b - 1].msg
            return can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, data=m.data,
                               timestamp=eof)
        n, dlc, fd = lens & 0xFF, lens >> 8, bool(flags & EF_FD)
        if not flags & (EF_EXT | EF_REMOTE | EF_ESI) and fd == bool(flags & EF_BRS) and dlc == n:
            return protocol.message(fid, self._pdata[slot, :n].tobytes(), eof, fd)
        return can.Message(timestamp=eof, arbitration_id=fid, is_extended_id=bool(flags & EF_EXT),
                           is_remote_frame=bool(flags & EF_REMOTE), dlc=dlc, data=self._pdata[slot, :n].tobytes(),
                           is_fd=fd, bitrate_switch=bool(flags & EF_BRS), error_state_indicator=bool(flags & EF_ESI))

    def _sync_babblers(self) -> None:
        """Babblers added since the last run: their template frames and reserved slots into the arrays."""
        for b in self.babblers[self._bab_synced:]:
            node = self.node(b.node)
            free = np.flatnonzero(self._pi[:, P_STATE] == FREE)
            if len(free) < 2:
                self._grow(len(self._pf))
                free = np.flatnonzero(self._pi[:, P_STATE] == FREE)
            slots = [int(free[0]), int(free[1])]
            for slot in slots:
                self._pi[slot, P_STATE], self._pi[slot, P_BABBLE] = RESERVED, len(self._bab)
            m = b.msg
            data = bytearray(m.data or b"")
            tpl = np.zeros(PI_COLS, dtype=np.int64)
            tpl[P_KEY], tpl[P_FID], tpl[P_EXT] = arbitration_int(m), m.arbitration_id, m.is_extended_id
            tpl[P_DLC], tpl[P_N], tpl[P_WATCHED] = len(data), len(data), m.arbitration_id in self._watched_ids
            tpl_data = np.zeros(64, dtype=np.uint8)
            tpl_data[:len(data)] = data
            self._run_args = None
            self._bab = np.vstack([self._bab, [[node.index, *slots]]]).astype(np.int64)
            self._bab_t = np.vstack([self._bab_t, [[b.start_s, b.end_s]]])
            self._tpl_i = np.vstack([self._tpl_i, tpl[None]])
            self._tpl_data = np.vstack([self._tpl_data, tpl_data[None]])
        self._bab_synced = len(self.babblers)

    def _babble_msg(self, slot: int) -> can.Message:
        b = self.babblers[int(self._pi[slot, P_BABBLE])]
        return can.Message(arbitration_id=b.msg.arbitration_id, is_extended_id=b.msg.is_extended_id,
                           data=b.msg.data, timestamp=float(self._pf[slot]))

    # ---- statistics
    def stats(self, duration_s: float | None = None) -> dict:
        d = duration_s if duration_s else max(self.t_end_s, 1e-12)
        return {
            "model": self.model, "bitrate": int(self.bitrate), "data_bitrate": int(self.data_bitrate),
            "load_mean": round(self.load.mean(d), 4),
            "load_peak": round(min(self.load.peak(), 1.0), 4),
            "frames": self.frames,
            "late_frames": sum(self.late_by_id.values()),
            "error_frames": self.error_frames,
            "frames_per_s": {f"0x{k:03X}": round(v / d, 1) for k, v in sorted(self.count_by_id.items())},
            "latency_max_us": {f"0x{k:03X}": round(v * 1e6, 1) for k, v in sorted(self.latency_max_by_id.items())},
            "late_by_id": {f"0x{k:03X}": v for k, v in sorted(self.late_by_id.items())},
            "unsent_frames": sum(self.overwritten_by_id.values()),
            "unsent_by_id": {f"0x{k:03X}": v for k, v in sorted(self.overwritten_by_id.items())},
            "queued_at_end_by_id": {f"0x{k:03X}": v for k, v in sorted(self._queued_by_id().items())},
            "nodes": [n.summary() for n in self._node_list],
        }

    def _queued_by_id(self) -> dict[int, int]:
        out: dict[int, int] = defaultdict(int)
        for slot in np.flatnonzero(self._pi[:, P_STATE] == QUEUED).tolist():
            out[int(self._pi[slot, P_FID])] += 1
        return out

    def window_stats(self, k0: int, k1: int) -> dict:
        """Load over cycles [k0, k1) and the node states now (the /bus/stats topic)."""
        mean, peak = self.load.window(k0, k1)
        return {"load": round(mean, 4), "load_peak": round(min(peak, 1.0), 4), "frames": self.frames,
                "late_frames": sum(self.late_by_id.values()), "error_frames": self.error_frames,
                "nodes": [{"name": n.name, "state": n.state.value, "tec": n.tec, "rec": n.rec}
                          for n in self._node_list]}


def log_messages(count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray) -> list[can.Message]:
    """A row tap's batch as python-can messages (an error frame as python-can flags one)."""
    out = []
    for k, (fid, flags, dlc, n, _) in enumerate(lgi[:count].tolist()):
        t = float(lgt[k])
        if flags & EF_ERROR:
            out.append(can.Message(timestamp=t, is_error_frame=True, arbitration_id=0, is_extended_id=False, dlc=0,
                                   data=b""))
        else:
            out.append(can.Message(timestamp=t, arbitration_id=fid, is_extended_id=bool(flags & EF_EXT),
                                   is_remote_frame=bool(flags & EF_REMOTE), dlc=dlc, data=lgd[k, :n].tobytes(),
                                   is_fd=bool(flags & EF_FD), bitrate_switch=bool(flags & EF_BRS),
                                   error_state_indicator=bool(flags & EF_ESI)))
    return out


def _plain(ext: int, remote: int, esi: int, fd: int, brs: int, dlc: int, n: int) -> bool:
    """A standard data frame that protocol.message makes exactly (FD with BRS, or classic; DLC = length)."""
    return not (ext or remote or esi) and fd == brs and dlc == n


def _flip_payload_bit(msg: can.Message, rng: random.Random) -> can.Message:
    data = bytearray(msg.data)
    if data:
        i = rng.randrange(len(data) * 8)
        data[i // 8] ^= 1 << (i % 8)
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       data=bytes(data), is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch)
