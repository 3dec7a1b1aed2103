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
"""
from __future__ import annotations

import enum
import random
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Callable

import can

from .canframe import ERROR_FRAME_BITS, IFS_BITS, TAIL_BITS, frame_bits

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


@dataclass
class _Pending:
    ready_s: float
    seq: int
    msg: can.Message
    key: tuple
    cyclic: bool
    node: "Node | None" = None


@dataclass
class Node:
    name: str
    cfg: NodeConfig
    accept: frozenset[int] | None = None  # acceptance filter: standard IDs this node receives; None: all
    tec: int = 0
    rec: int = 0
    state: ErrorState = ErrorState.ACTIVE
    queue: list[_Pending] = field(default_factory=list)
    inbox: list[can.Message] = field(default_factory=list)
    suspend_until_s: float = 0.0
    transceiver_fault: bool = False
    recovery_seen: int = 0
    tx_frames: int = 0
    rx_frames: int = 0
    tx_errors: int = 0
    overwritten: int = 0  # cyclic frames replaced in the queue by a newer one before they were sent
    lost: int = 0  # frames refused: queue full or the node bus off
    bus_off_count: int = 0
    bus_off_at_s: float | None = None
    recovered_at_s: float | None = None

    def accepts(self, fid: int) -> bool:
        return self.accept is None or fid in self.accept

    def update_state(self) -> None:
        if self.state is ErrorState.BUS_OFF:
            return
        self.state = (ErrorState.PASSIVE if self.tec >= ERROR_PASSIVE_AT or self.rec >= ERROR_PASSIVE_AT
                      else ErrorState.ACTIVE)

    def summary(self) -> dict:
        return {"name": self.name, "state": self.state.value, "tec": self.tec, "rec": self.rec,
                "tx_frames": self.tx_frames, "rx_frames": self.rx_frames, "tx_errors": self.tx_errors,
                "overwritten": self.overwritten, "lost": self.lost, "bus_off_count": self.bus_off_count,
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


class CycleLoad:
    """Bus time per control cycle k (t in [k c, (k+1) c)): the load figures of both bus models.

    Memory stays bounded however long a run lasts (hil-sim serve runs for hours): the last
    `keep_cycles` cycles are kept one by one (for window() and late additions); older ones are folded into a running
    total and peak."""

    def __init__(self, cycle_s: float, keep_cycles: int = 4096):
        self.cycle_s = cycle_s
        self.keep_cycles = keep_cycles
        self.busy: dict[int, float] = defaultdict(float)  # the recent cycles
        self._folded_s = 0.0  # bus time of the cycles folded away
        self._folded_peak_s = 0.0
        self._folded_below = 0  # every cycle below this index is folded

    def _fold(self) -> None:
        newest = max(self.busy)
        keep_from = newest - self.keep_cycles
        for k in [k for k in self.busy if k < keep_from]:
            v = self.busy.pop(k)
            self._folded_s += v
            if v > self._folded_peak_s:
                self._folded_peak_s = v
        self._folded_below = max(self._folded_below, keep_from)

    def _at(self, k: int, v: float) -> None:
        if k < self._folded_below:  # far behind the newest cycle: straight into the totals
            self._folded_s += v
            self._folded_peak_s = max(self._folded_peak_s, v)
            return
        self.busy[k] += v
        if len(self.busy) > 2 * self.keep_cycles:
            self._fold()

    def add(self, start: float, end: float) -> None:
        """Bus time on the wire, split over the cycles it falls in."""
        c = self.cycle_s
        k = int(start / c + 1e-12)
        t = start
        while t < end - 1e-15:
            edge = (k + 1) * c
            seg_end = end if end < edge else edge
            self._at(k, seg_end - t)
            t, k = seg_end, k + 1

    def add_demand(self, t: float, duration_s: float) -> None:
        """Bus time a frame sent at t asks of its cycle (no queuing: may exceed the cycle)."""
        self._at(int(t / self.cycle_s + 1e-9), duration_s)

    def mean(self, duration_s: float) -> float:
        """Mean load over the cycles of the first duration_s (the folded ones all lie within it)."""
        cycles = max(1, int(round(duration_s / self.cycle_s)))
        recent = sum(v for k, v in self.busy.items() if k < cycles)
        return (self._folded_s + recent) / (cycles * self.cycle_s)

    def peak(self) -> float:
        return max(self._folded_peak_s, max(self.busy.values(), default=0.0)) / self.cycle_s

    def window(self, k0: int, k1: int) -> tuple[float, float]:
        """(mean, peak) load over cycles [k0, k1), of those still kept one by one."""
        loads = [self.busy.get(k, 0.0) / self.cycle_s for k in range(max(k0, self._folded_below), k1)]
        return sum(loads) / max(1, len(loads)), max(loads, default=0.0)


class TimedBus:
    """The loop's bus with timing (see the module doc). Implements the loop's Bus protocol."""

    model = "timed"

    def __init__(self, bitrate: float, data_bitrate: float | None, cycle_s: float, cyclic_ids: frozenset[int]):
        self.bitrate = float(bitrate)
        self.data_bitrate = float(data_bitrate or bitrate)
        self.cycle_s = cycle_s
        self.cyclic_ids = cyclic_ids
        self.nodes: dict[str, Node] = {}
        self.taps: list[Callable[[can.Message, str], None]] = []
        self.watchers: dict[int, list[Callable[[can.Message, float], None]]] = defaultdict(list)
        self.rules: list[FrameRule] = []
        self.babblers: list[Babbler] = []
        self.free_s = 0.0  # the bus is idle from this time
        self._inflight: tuple[float, can.Message, str] | None = None
        self._seq = 0
        self._bit_s = 1.0 / self.bitrate
        self._data_bit_s = 1.0 / self.data_bitrate
        self._receivers: dict[int, list[Node]] = {}
        self._pending: list[_Pending] = []  # every node's queued frames, for one-pass arbitration
        self._any_off = False  # has any node ever gone bus off (the recovery bookkeeping runs only then)
        self._any_rec = False  # does any node have REC > 0 (the decrement on good frames runs only then)
        self._run_start_s = 0.0  # the current run of recessive bits on the wire began here
        self._run_credited = 0  # 11-bit sequences of that run already credited to bus-off nodes
        # statistics
        self.frames = 0
        self.load = CycleLoad(cycle_s)
        self.count_by_id: dict[int, int] = defaultdict(int)
        self.latency_max_by_id: dict[int, float] = defaultdict(float)
        self.late_by_id: dict[int, int] = defaultdict(int)
        self.overwritten_by_id: dict[int, int] = defaultdict(int)  # cyclic frames replaced before being sent
        self.error_frames = 0
        self.t_end_s = 0.0

    # ---- nodes
    def add_node(self, name: str, cfg: NodeConfig | None = None, accept: frozenset[int] | None = None) -> Node:
        node = self.nodes[name] = Node(name, cfg or NodeConfig(), accept)
        self._receivers.clear()
        return node

    def node(self, name: str) -> Node:
        """The named node; one first met as a sender (an outside process, a babbler) only transmits:
        nobody would read its inbox."""
        n = self.nodes.get(name)
        if n is None:
            n = self.add_node(name, accept=frozenset())
        return n

    def add_tap(self, tap: Callable[[can.Message, str], None]) -> None:
        self.taps.append(tap)

    def watch(self, frame_id: int, callback: Callable[[can.Message, float], None]) -> None:
        """Call back at each delivery of this ID (the joint modules sample on SYNC this way)."""
        self.watchers[frame_id].append(callback)

    # ---- sending and receiving
    def send(self, sender: str, msg: can.Message, t_s: float | None = None) -> None:
        """Queue a frame at `sender`, ready at t_s (default: its timestamp)."""
        node = self.node(sender)
        t = msg.timestamp if t_s is None else t_s
        for rule in self.rules:
            if rule.action in ("drop", "delay", "payload") and rule.fires(msg, sender, t):
                if rule.action == "drop":
                    return  # lost in the sender before it reached its CAN controller
                if rule.action == "delay":
                    t += rule.delay_s
                else:
                    msg = _flip_payload_bit(msg, rule.rng)
        if node.state is ErrorState.BUS_OFF:
            node.lost += 1
            return
        cyclic = msg.arbitration_id in self.cyclic_ids and not msg.is_extended_id
        if cyclic:
            for i, p in enumerate(node.queue):
                if p.msg.arbitration_id == msg.arbitration_id and p.cyclic:
                    node.overwritten += 1
                    self.overwritten_by_id[msg.arbitration_id] += 1
                    del node.queue[i]
                    self._pending.remove(p)
                    break
        if len(node.queue) >= node.cfg.tx_queue_frames:
            node.lost += 1
            return
        self._seq += 1
        self._enqueue(node, _Pending(t, self._seq, msg, arbitration_key(msg), cyclic))

    def _enqueue(self, node: Node, p: _Pending) -> None:
        p.node = node
        node.queue.append(p)
        self._pending.append(p)

    def receive(self, node: str) -> list[can.Message]:
        n = self.node(node)
        box, n.inbox = n.inbox, []
        return box

    def count_late(self, frame_id: int) -> None:
        self.late_by_id[frame_id] += 1

    # ---- time
    def run_until(self, t_end: float) -> None:
        """Arbitrate, transmit and deliver every frame that starts before t_end."""
        if self._inflight is not None and self._inflight[0] <= t_end:
            eof, msg, sender = self._inflight
            self._inflight = None
            self._deliver(msg, sender, eof)
        while self._inflight is None:
            self._feed_babblers()
            pick = self._arbitrate(t_end)
            if pick is None:
                break
            start, node, pending = pick
            self._transmit(start, node, pending, t_end)
        if self._inflight is None:
            self._credit_recessive(t_end)  # the bus idles to the window's end
        self.t_end_s = max(self.t_end_s, t_end)

    def _feed_babblers(self) -> None:
        if not self.babblers:
            return
        for b in self.babblers:
            node = self.node(b.node)
            if not node.queue and node.state is not ErrorState.BUS_OFF:
                t = max(b.start_s, self.free_s)
                if t < b.end_s:
                    self._seq += 1
                    m = can.Message(arbitration_id=b.msg.arbitration_id, is_extended_id=b.msg.is_extended_id,
                                    data=b.msg.data, timestamp=t)
                    self._enqueue(node, _Pending(t, self._seq, m, arbitration_key(m), False))

    def _arbitrate(self, t_end: float) -> tuple[float, Node, _Pending] | None:
        """The next frame to go: at the earliest time a frame is ready on an idle bus, the lowest key wins.

        One pass over all pending frames (a bus-off node has none): usually the bus is busy and frames
        are waiting, so the winner is the lowest key among those ready when it frees."""
        pending = self._pending
        if not pending:
            return None
        free = self.free_s
        earliest = None
        best = None
        for p in pending:
            sus = p.node.suspend_until_s
            r = p.ready_s if p.ready_s > sus else sus
            if r <= free:
                if best is None or (p.key, p.seq) < (best.key, best.seq):
                    best = p
            elif earliest is None or r < earliest:
                earliest = r
        if best is not None:
            return (free, best.node, best) if free < t_end else None
        if earliest >= t_end:
            return None
        for p in pending:  # the bus was idle: the frames ready at the earliest time compete
            sus = p.node.suspend_until_s
            r = p.ready_s if p.ready_s > sus else sus
            if r <= earliest and (best is None or (p.key, p.seq) < (best.key, best.seq)):
                best = p
        return earliest, best.node, best

    def _transmit(self, start: float, node: Node, p: _Pending, t_end: float) -> None:
        msg = p.msg
        passive = node.state is ErrorState.PASSIVE
        nominal, data = frame_bits(msg, esi=passive and msg.is_fd)
        bit, dbit = self._bit_s, self._data_bit_s
        self._credit_recessive(start)  # its start of frame ends the recessive run
        corrupt = node.transceiver_fault or (bool(self.rules) and any(
            r.action == "corrupt" and r.fires(msg, node.name, start) for r in self.rules))
        if corrupt:
            if node.transceiver_fault:  # a bit error seen by the transmitter right after arbitration
                used = (13 if not msg.is_extended_id else 33) * bit
            else:  # a CRC error: the receivers signal it after the ACK delimiter
                used = (nominal - (TAIL_BITS - 3)) * bit + data * dbit
            end = start + used + (ERROR_FRAME_BITS + IFS_BITS) * bit
            self._busy(start, end)
            self.free_s = end
            self._new_run(end - RECESSIVE_TAIL_BITS * bit)
            self.error_frames += 1
            node.tx_errors += 1
            node.tec += 8
            for other in self.nodes.values():
                if other is not node and other.state is not ErrorState.BUS_OFF:
                    other.rec += 1
                    other.update_state()
                    self._any_rec = True
            if node.tec > BUS_OFF_ABOVE:
                self._bus_off(node, end)
            else:
                node.update_state()
                if node.state is ErrorState.PASSIVE:
                    node.suspend_until_s = end + SUSPEND_BITS * bit
            err = can.Message(timestamp=start + used, is_error_frame=True, arbitration_id=0, is_extended_id=False,
                              dlc=0, data=b"")
            for tap in self.taps:
                tap(err, node.name)
            return  # the frame stays queued: automatic retransmission
        node.queue.remove(p)
        self._pending.remove(p)
        dur = nominal * bit + data * dbit
        end = start + dur
        eof = end - IFS_BITS * bit
        self._busy(start, end)
        self.free_s = end
        self._new_run(end - RECESSIVE_TAIL_BITS * bit)
        if passive:
            node.suspend_until_s = end + SUSPEND_BITS * bit
        node.tx_frames += 1
        if node.tec > 0:
            node.tec -= 1
            node.update_state()
        fid = msg.arbitration_id
        self.frames += 1
        self.count_by_id[fid] += 1
        lat = eof - p.ready_s
        if lat > self.latency_max_by_id[fid]:
            self.latency_max_by_id[fid] = lat
        if eof <= t_end:
            self._deliver(msg, node.name, eof)
        else:
            self._inflight = (eof, msg, node.name)

    def _deliver(self, msg: can.Message, sender: str, eof: float) -> None:
        msg.timestamp = eof
        fid = msg.arbitration_id
        receivers = self._receivers.get(fid)
        if receivers is None:
            receivers = self._receivers[fid] = [n for n in self.nodes.values() if n.accepts(fid)]
        for node in receivers:
            if node.name == sender or node.state is ErrorState.BUS_OFF:
                continue
            node.inbox.append(msg)
            node.rx_frames += 1
        if self._any_rec:
            # every node's controller received it without error, whatever its filter passes on
            any_left = False
            for node in self.nodes.values():
                if node.rec > 0 and node.name != sender and node.state is not ErrorState.BUS_OFF:
                    node.rec = 127 if node.rec > 127 else node.rec - 1
                    node.update_state()
                any_left = any_left or node.rec > 0
            self._any_rec = any_left
        for tap in self.taps:
            tap(msg, sender)
        for cb in self.watchers.get(fid, ()):
            cb(msg, eof)

    def _off_nodes(self) -> list[Node]:
        return [n for n in self.nodes.values() if n.state is ErrorState.BUS_OFF] if self._any_off else []

    def _bus_off(self, node: Node, t: float) -> None:
        self._any_off = True
        node.state = ErrorState.BUS_OFF
        node.bus_off_count += 1
        node.bus_off_at_s = t
        node.recovery_seen = 0
        node.lost += len(node.queue)
        self._pending = [p for p in self._pending if p.node is not node]
        node.queue.clear()
        node.inbox.clear()

    def _new_run(self, start_s: float) -> None:
        """A run of recessive bits begins (the tail of a frame or error frame)."""
        self._run_start_s = start_s
        self._run_credited = 0

    def _credit_recessive(self, until_s: float) -> None:
        """Credit bus-off nodes with the 11-bit recessive sequences the current run completed by until_s;
        a node that reaches 128 recovers at the end of its 128th sequence."""
        if not self._any_off or until_s <= self._run_start_s:
            return
        seq_s = RECESSIVE_SEQUENCE_BITS * self._bit_s
        total = int((until_s - self._run_start_s) / seq_s + 1e-9)
        new = total - self._run_credited
        if new <= 0:
            return
        for node in self._off_nodes():
            if not node.cfg.auto_recovery:
                continue
            need = RECOVERY_SEQUENCES - node.recovery_seen
            if new >= need:
                t = self._run_start_s + (self._run_credited + need) * seq_s
                node.state, node.tec, node.rec = ErrorState.ACTIVE, 0, 0
                node.recovery_seen = RECOVERY_SEQUENCES
                node.suspend_until_s = t
                node.recovered_at_s = t
            else:
                node.recovery_seen += new
        self._run_credited = total

    def _busy(self, start: float, end: float) -> None:
        self.load.add(start, end)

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
            "nodes": [n.summary() for n in self.nodes.values()],
        }

    def _queued_by_id(self) -> dict[int, int]:
        out: dict[int, int] = defaultdict(int)
        for p in self._pending:
            out[p.msg.arbitration_id] += 1
        return out

    def window_stats(self, k0: int, k1: int) -> dict:
        """Load over cycles [k0, k1) and the node states now (the /bus/stats topic)."""
        mean, peak = self.load.window(k0, k1)
        return {"load": round(mean, 4), "load_peak": round(min(peak, 1.0), 4), "frames": self.frames,
                "late_frames": sum(self.late_by_id.values()), "error_frames": self.error_frames,
                "nodes": [{"name": n.name, "state": n.state.value, "tec": n.tec, "rec": n.rec}
                          for n in self.nodes.values()]}


def _flip_payload_bit(msg: can.Message, rng: random.Random) -> can.Message:
    data = bytearray(msg.data)
    if data:
        i = rng.randrange(len(data) * 8)
        data[i // 8] ^= 1 << (i % 8)
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       data=bytes(data), is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch)
