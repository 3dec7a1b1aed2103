"""The lockstep HIL loop: firmware core, joint electronics, plant and a scripted host on one CAN bus.

Each tick k (t0 = k dt, simulated time; wall clock is never read here):
 1. the controller queues SYNC at t0; the joint modules sample their encoders when it
    arrives and queue their sensor (and aux) frames `sample_to_send` later;
 2. scripted host commands due by t0 are queued;
 3. at t0 + sensor_deadline (a firmware parameter) the firmware steps on the frames
    received in the window [SYNC received, deadline]; a sensor frame outside it is
    late: counted, only E2E-checked by the core, and its joint is missing that tick;
 4. its commands, responses and telemetry are queued `compute` later;
 5. each joint module takes the commands it received before t0 + dt; the drivers
    update; the plant integrates one tick, the new torques taking effect at the
    command's arrival plus `receive_to_act` (on a substep boundary).

The bus in between is pluggable (the `Bus` protocol). `IdealBus`: every frame
reaches every other node at once, in send order, timestamped when sent; the
firmware steps at t0 and commands act a fixed `command_delay_s` after it.
`canbus.TimedBus`: arbitration, bit-exact frame times, errors and statistics.
Neither the firmware nor the plant knows which one it runs on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import can
import numpy as np

from host_tools import builders
from joint_firmware import params as fw_params
from joint_firmware.config import FirmwareConfig
from joint_firmware import core
from joint_firmware.core import Firmware
from joint_firmware import protocol, wire

from . import canbus
from . import kernels as hk
from . import lockstep
from .canbus import NodeConfig, TimedBus
from .canframe import wire_dlc
from .electronics import JointElectronics
from .errors import ConfigError
from .plant import FlexibleJointPlant
from .scenario import BusSettings, HostCommand, Scenario

NODE_CONTROLLER, NODE_JOINTS, NODE_HOST = "controller", "joints", "host"
SYNC_ID = protocol.codec("SYNC").frame_id
# the SYNC-synchronous frames, judged against the receive window (JOINT_AUX is not time-critical)
_SENSOR_IDS = protocol.sensor_ids()
_CMD_FD_ID = protocol.codec("JOINT_CMD_FD").frame_id
_HOST_RX_IDS = frozenset((protocol.codec("HOST_RESP").frame_id, protocol.codec("PARAM_RESP").frame_id))


class Bus(Protocol):
    """What the loop needs of a bus: nodes queue frames at a time, time advances, nodes receive."""

    model: str

    def send(self, sender: str, msg: can.Message, t_s: float | None = None) -> None: ...

    def run_until(self, t_s: float) -> None: ...

    def receive(self, node: str) -> list[can.Message]: ...

    def add_tap(self, tap: Callable[[can.Message, str], None], ids: frozenset[int] | None = None) -> None: ...

    def watch(self, frame_id: int, callback: Callable[[can.Message, float], None]) -> None: ...


class IdealBus:
    """In-process broadcast bus: each frame reaches every other node at once, in send order."""

    model = "ideal"

    def __init__(self, nodes=(NODE_CONTROLLER, NODE_JOINTS, NODE_HOST)):
        self.inbox: dict[str, list[can.Message]] = {n: [] for n in nodes}
        self.taps: list[Callable[[can.Message, str], None]] = []
        self._filtered: list[tuple[frozenset[int], Callable[[can.Message, str], None]]] = []
        self.watchers: dict[int, list[Callable[[can.Message, float], None]]] = {}
        # the frame log for row taps (canbus' LG_* columns, as the timed bus keeps it); the sender column
        # indexes `senders` (the nodes, then any other sender as it first sends: serve's "external"); the
        # bus's counters in a timed bus's scalar layout (B_DELIVERED, B_LOG, B_NLOG): canbus.log_rows
        self.row_taps: list[Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]] = []
        self.senders = list(nodes)
        self._bi = np.zeros(canbus.BI_LEN, dtype=np.int64)
        self._lgi = np.zeros((canbus.LG_CAP, canbus.LG_COLS), dtype=np.int64)
        self._lgt = np.zeros(canbus.LG_CAP)
        self._lgd = np.zeros((canbus.LG_CAP, 64), dtype=np.uint8)

    @property
    def frames(self) -> int:
        return int(self._bi[canbus.B_DELIVERED])

    @property
    def log_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(scalars, log rows, times, payloads), as canbus.log_rows takes them."""
        return self._bi, self._lgi, self._lgt, self._lgd

    @property
    def delivered(self) -> int:
        return int(self._bi[canbus.B_DELIVERED])

    def add_tap(self, tap, ids: frozenset[int] | None = None) -> None:
        """Call tap(msg, sender) for every frame sent (ids: only for these IDs)."""
        if ids is None:
            self.taps.append(tap)
        else:
            self._filtered.append((ids, tap))

    def add_row_tap(self, tap: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]) -> None:
        """Call tap(count, rows, times, payloads) with every frame sent, in send order, in batches (rows of
        canbus' LG_* columns, flags EF_*, valid during the call; at the latest at the end of each tick,
        flush_rows): as TimedBus.add_row_tap, so a recorder takes either bus's frames the same way."""
        self.row_taps.append(tap)
        self._bi[canbus.B_LOG] = 1

    def watch(self, frame_id: int, callback) -> None:
        self.watchers.setdefault(frame_id, []).append(callback)

    def rows_only(self) -> bool:
        """True when no consumer needs a python-can message per frame: no message tap, no watcher but the
        loop's own of SYNC, nothing waiting in an inbox (the loop's row path then moves the tick's frames
        as rows: Loop._ideal_rows_tick)."""
        w = self.watchers
        return (not self.taps and not self._filtered and len(w.get(SYNC_ID, ())) <= 1 and len(w) <= 1
                and (not w or SYNC_ID in w) and not any(self.inbox.values()))

    def sender_index(self, sender: str) -> int:
        """The frame log's index of a sender (a new one is appended)."""
        try:
            return self.senders.index(sender)
        except ValueError:
            self.senders.append(sender)
            return len(self.senders) - 1

    def room(self, count: int) -> None:
        """Room for count more frames in the frame log (flushed to the row taps if it has not)."""
        if self._bi[canbus.B_NLOG] + count > canbus.LG_CAP:
            self.flush_rows()

    def log_rows(self, count: int, sender: int, fids, fd, lens, data: np.ndarray, t_s: float) -> None:
        """count standard data frames sent by sender (its log index) at t_s, as rows (canbus.log_rows)."""
        self.room(count)
        canbus.log_rows(self._bi, self._lgi, self._lgt, self._lgd, count, sender, fids, fd, lens, data, t_s)

    def log_message(self, sender: str, msg: can.Message) -> None:
        """One frame sent by sender, counted and logged for the row taps (send does this, and delivers)."""
        bi = self._bi
        bi[canbus.B_DELIVERED] += 1
        if not bi[canbus.B_LOG]:
            return
        self.room(1)
        k, lgi = int(bi[canbus.B_NLOG]), self._lgi
        n = 0 if msg.is_remote_frame else min(len(msg.data or b""), 64)  # a longer one is no CAN frame
        lgi[k, canbus.LG_FID], lgi[k, canbus.LG_DLC], lgi[k, canbus.LG_N] = msg.arbitration_id, wire_dlc(msg, n), n
        lgi[k, canbus.LG_FLAGS] = canbus.EF_ERROR if msg.is_error_frame else (
            (canbus.EF_EXT if msg.is_extended_id else 0) | (canbus.EF_FD if msg.is_fd else 0)
            | (canbus.EF_BRS if msg.bitrate_switch else 0) | (canbus.EF_ESI if msg.error_state_indicator else 0)
            | (canbus.EF_REMOTE if msg.is_remote_frame else 0))
        lgi[k, canbus.LG_SENDER] = self.sender_index(sender)
        self._lgt[k] = msg.timestamp
        if n:
            self._lgd[k, :n] = np.frombuffer(bytes(msg.data[:64]), dtype=np.uint8)
        bi[canbus.B_NLOG] = k + 1

    def flush_rows(self) -> None:
        """Hand the frame log to the row taps (the loop calls it at the end of each tick)."""
        count = int(self._bi[canbus.B_NLOG])
        if count:
            self._bi[canbus.B_NLOG] = 0
            for tap in self.row_taps:
                tap(count, self._lgi, self._lgt, self._lgd)

    def send(self, sender: str, msg: can.Message, t_s: float | None = None) -> None:
        if t_s is not None:
            msg.timestamp = t_s
        self.log_message(sender, msg)
        for node, box in self.inbox.items():
            if node != sender:
                box.append(msg)
        for tap in self.taps:
            tap(msg, sender)
        for ids, tap in self._filtered:
            if msg.arbitration_id in ids:
                tap(msg, sender)
        for cb in self.watchers.get(msg.arbitration_id, ()):
            cb(msg, msg.timestamp)

    def run_until(self, t_s: float) -> None:
        pass  # nothing is ever in flight

    def receive(self, node: str) -> list[can.Message]:
        box = self.inbox[node]
        self.inbox[node] = []
        return box


@dataclass
class ScriptedHost:
    """Sends a scenario's host commands at their times, with increasing sequence numbers."""

    commands: list[HostCommand]
    heartbeat_period_s: float = 0.0  # > 0: a HEARTBEAT every period, from the first command on
    heartbeat_until_s: float = math.inf  # the host stops its heartbeat here (fault injection)
    seq: int = 0
    next_index: int = 0
    sent: list[tuple[float, str]] = field(default_factory=list)
    next_heartbeat_s: float | None = None

    def due(self, t_s: float) -> list[can.Message]:
        out = []
        if self.heartbeat_period_s > 0 and t_s < self.heartbeat_until_s - 1e-9:
            if self.next_heartbeat_s is None:
                self.next_heartbeat_s = self.commands[0].t_s if self.commands else 0.0
            if t_s + 1e-9 >= self.next_heartbeat_s:
                out.append(builders.heartbeat(self._next_seq()))
                self.next_heartbeat_s += self.heartbeat_period_s
        while self.next_index < len(self.commands) and self.commands[self.next_index].t_s <= t_s + 1e-9:
            c = self.commands[self.next_index]
            self.next_index += 1
            out.extend(self._frames(c))
            self.sent.append((t_s, c.cmd))
        return out

    def _next_seq(self) -> int:
        s = self.seq
        self.seq = (self.seq + 1) & 0xFF
        return s

    def _frames(self, c: HostCommand) -> list[can.Message]:
        b = builders
        if c.cmd == "move":
            frames = [b.set_target(self._next_seq(), j + 1, q) for j, q in enumerate(c.q_rad)]
            return frames + [b.move(self._next_seq(), c.duration_s)]
        if c.cmd == "strategy":
            return [b.set_strategy(self._next_seq(), c.strategy)]
        if c.cmd == "param":
            return [b.param_write(self._next_seq(), c.param, c.value)]
        simple = {"enable": b.enable, "disable": b.disable, "stop": b.stop, "ack": b.ack, "reset": b.reset_fault,
                  "heartbeat": b.heartbeat}
        return [simple[c.cmd](self._next_seq())]


def firmware_config(sc: Scenario) -> FirmwareConfig:
    """The firmware's configuration for a scenario (the deadline's default for the cycle: FirmwareConfig)."""
    deadline = sc.firmware_params.get("sensor_deadline_us")
    limit = fw_params.sensor_deadline_max_us(sc.dt_s)
    if deadline is not None and deadline > limit:
        where = ("--set", "sensor_deadline_us") if "sensor_deadline_us" in sc.overrides else (
            sc.path, "firmware.sensor_deadline_us")
        raise ConfigError(*where, deadline, f"a deadline below the cycle time: at most {limit:g} us "
                                            f"({fw_params.DEADLINE_CYCLE_FRACTION:g} of the {sc.dt_s * 1e6:g} us cycle)")
    return FirmwareConfig.from_description(sc.robot, sc.sensors, sc.firmware_mass_scale, sc.dt_s,
                                           sc.command_frames, dict(sc.firmware_params))


def make_bus(sc: Scenario, n_joints: int) -> Bus:
    """The scenario's bus: ideal, or timed with its nodes (controller, joint1..jointN, host)."""
    b: BusSettings = sc.bus
    if b.model == "ideal":
        return IdealBus()
    bus = TimedBus(b.bitrate, b.data_bitrate, sc.dt_s, protocol.cyclic_ids())
    cmd_fd = protocol.codec("JOINT_CMD_FD").frame_id
    # the controller and the joint modules receive into the bus's arrays (the loop reads them as rows)
    bus.add_node(NODE_CONTROLLER, b.node(NODE_CONTROLLER), rows=True)  # receives everything (a monitor, too)
    for j in range(1, n_joints + 1):
        accept = frozenset((SYNC_ID, protocol.joint_frame("JOINT_CMD", j).frame_id, cmd_fd))
        bus.add_node(joint_node(j), b.node(joint_node(j)), accept, rows=True)  # acceptance filter: SYNC, its commands
    bus.add_node(NODE_HOST, b.node(NODE_HOST), _HOST_RX_IDS)  # the scripted host reads only its answers
    return bus


def joint_node(j: int) -> str:
    return f"joint{j}"


class Loop:
    """One scenario's participants wired together; `tick()` advances one control period."""

    def __init__(self, sc: Scenario, bus: Bus | None = None, command_delay_s: float | None = None):
        self.sc = sc
        self.dt = sc.dt_s
        self.plant = FlexibleJointPlant(sc.robot, contacts=sc.obstacles, forces=sc.forces, substeps=sc.substeps)
        self.plant.set_state(sc.q0_rad)
        self.plant.check_integrable(sc.q0_rad, sc.dt_s)
        self.n = n = sc.robot.n
        self.elec = JointElectronics(sc.robot, sc.sensors, seed=sc.seed, use_fd=sc.command_frames == "fd")
        self.fw = Firmware(firmware_config(sc))
        self.host = ScriptedHost(list(sc.commands), heartbeat_period_s=sc.host_heartbeat_period_s)
        self.bus = bus or make_bus(sc, n)
        self.timed = self.bus.model == "timed"
        # ideal bus: sample-to-effect latency of about half a cycle (bus, compute, driver), on a substep
        self.command_delay_s = 0.5 * sc.dt_s if command_delay_s is None else command_delay_s
        if self.timed:
            self.cfg = {j: sc.bus.node(joint_node(j)) for j in range(1, n + 1)}
            self.ctrl_cfg: NodeConfig = sc.bus.node(NODE_CONTROLLER)
            self._sender = {protocol.joint_frame(f, j).frame_id: joint_node(j)
                            for f in ("JOINT_SENSORS", "JOINT_AUX") for j in range(1, n + 1)}
            self._rows = isinstance(self.bus, TimedBus) and all(
                self.bus.nodes[name].rows for name in [NODE_CONTROLLER, *map(joint_node, range(1, n + 1))]
                if name in self.bus.nodes)
            self._joint_names = [joint_node(j) for j in range(1, n + 1)]
            if self._rows:
                self._setup_rows()
        self.bus.watch(SYNC_ID, self._on_sync)
        # the ideal bus's row path: a tick's frames as rows between the participants and into the bus's frame
        # log, no python-can message (taken while no consumer needs one: IdealBus.rows_only); False: messages
        self._ideal = self.ideal_rows = isinstance(self.bus, IdealBus)
        if self._ideal:
            self._setup_ideal_rows()
        # the timed bus's row path joins the participants in compiled calls (kernels.bus_run_sampling,
        # kernels.cycle_end) where nothing on the Python side needs to see in between; False: each step
        # from Python (the same kernels one by one: the tests compare the two)
        self.compiled_joins = True
        # with the joins on, a quiet tick (the firmware's quiet path applies, no host command due) runs as one
        # compiled call (kernels.lockstep_tick) when nothing on the Python side needs to see into it; False:
        # the joins one by one. one_call_ticks counts the ticks that ran whole in that call.
        self.one_call = True
        self.one_call_ticks = 0
        self.k = 0
        self.sync_rx_s: float | None = None  # when this cycle's SYNC reached the joint modules
        self.late_frames = 0

    def _setup_rows(self) -> None:
        """The timed bus's row path: frames go between the bus's arrays and the participants' without a
        python-can message (the bus makes one only for a tap, e.g. the recorder)."""
        bus, n, elec = self.bus, self.n, self.elec
        self._ctl = bus.nodes[NODE_CONTROLLER].index
        self._is_sensor = np.zeros(canbus.N_STD_IDS, dtype=np.uint8)
        self._is_sensor[list(_SENSOR_IDS)] = 1
        self._late = np.zeros(canbus.RB_CAP, dtype=np.uint8)
        self._joint_idx = np.array([bus.nodes[joint_node(j)].index for j in range(1, n + 1)], dtype=np.int64)
        self._joint_lag = np.array([self.cfg[j].receive_to_act_s for j in range(1, n + 1)])
        self._todo = np.zeros((n * canbus.RB_CAP, 2), dtype=np.int64)
        fd = np.full(2 * n, 1 if elec.use_fd else 0, dtype=np.uint8)
        self._sample_rows = {}
        for aux in (False, True):
            ids = elec.frame_ids(aux)
            nodes = np.array([bus.nodes[self._sender[f]].index for f in ids], dtype=np.int64)
            lag = np.array([self.cfg[int(self._sender[f][5:])].sample_to_send_s for f in ids])
            self._sample_rows[aux] = (len(ids), nodes, np.array(ids, dtype=np.int64), fd, fd,
                                      np.full(len(ids), elec.frame_rows.shape[1], dtype=np.int64), lag)
        self._sample_t = np.zeros(2 * n)
        self._sampled = np.zeros(2)  # bus_run_sampling's [sampled, SYNC reception time]
        self._cycle_args = (self._joint_idx, self._joint_lag)
        self._setup_cycle_end()
        # bus_run_sampling's arguments after the bus's own, but for the noise draws and the aux flag (made
        # once: the plant's state and the modules' arrays are never replaced)
        p = self.plant
        self._sample_mid = (*bus.row_queue_arrays, p.q, p.theta, p.dq, p.dtheta, *elec.module_arrays)
        self._sample_tail = {aux: (*elec.pack_arrays, *self._sample_rows[aux][1:], self._sample_t, self._sampled)
                             for aux in (False, True)}
        self._tx_nodes = np.full(len(self.fw.tx_ids), self._ctl, dtype=np.int64)
        one_fd = np.full(1, 1 if self.fw.fd_bus else 0, dtype=np.uint8)  # SYNC goes as the controller's frames go
        self._sync_send = (np.full(1, self._ctl, dtype=np.int64), np.full(1, SYNC_ID, dtype=np.int64), one_fd, one_fd,
                           np.full(1, self.fw.sync_len, dtype=np.int64))
        self._sync_t = np.zeros(1)
        self._tx_t = np.zeros(len(self.fw.tx_ids))
        self._lt_status = np.zeros(2, dtype=np.int64)  # lockstep_tick's last bus status, the firmware's stage
        self._bag_key, self._bags = None, {}  # lockstep_tick's bags, by aux, for one run_arrays() tuple

    def _setup_cycle_end(self) -> None:
        """cycle_end's arguments around (t0, the IDs) and the plant's clock, made once (lockstep_tick's and
        ideal_tick's end of the cycle too): the modules' command arrays (fixed, and the settings as taken at
        construction), their cycle's, the plant's."""
        ec, es, _, _, tau, brake = self.elec.cycle_arrays  # the modules' ei, ef come with the command arrays
        pl = self.plant.tick_arrays
        self._cycle_done = np.zeros(1, dtype=np.int64)
        self._end_rest = (self._todo, *self.elec.command_arrays, self.dt, ec, es, tau, brake, *pl[:12])
        self._end_tail = (self.plant.substeps, *pl[12:], self._cycle_done)

    def _setup_ideal_rows(self) -> None:
        """The ideal bus's row path's fixed arrays: the send rows of SYNC and of the modules' frames, the
        controller's inbox rows (the modules' frames, then any host frame)."""
        fw, elec, bus, n = self.fw, self.elec, self.bus, self.n
        self._ideal_ctl = bus.sender_index(NODE_CONTROLLER)
        self._ideal_joints = bus.sender_index(NODE_JOINTS)
        self._ideal_host = bus.sender_index(NODE_HOST)
        one_fd = np.full(1, 1 if fw.fd_bus else 0, dtype=np.uint8)
        self._sync_send = (np.full(1, self._ideal_ctl, dtype=np.int64), np.full(1, SYNC_ID, dtype=np.int64), one_fd,
                           one_fd, np.full(1, fw.sync_len, dtype=np.int64))
        self._sync_t = np.zeros(1)
        width = elec.frame_rows.shape[1]
        fd = np.full(2 * n, 1 if elec.use_fd else 0, dtype=np.uint8)
        self._sample_rows = {}
        for aux in (False, True):
            ids = elec.frame_ids(aux)
            self._sample_rows[aux] = (len(ids), np.full(len(ids), self._ideal_joints, dtype=np.int64),
                                      np.array(ids, dtype=np.int64), fd, fd, np.full(len(ids), width, dtype=np.int64),
                                      np.zeros(len(ids)))
        self._inbox_rows(2 * n + 16)
        self._tx_nodes = np.full(len(fw.tx_ids), self._ideal_ctl, dtype=np.int64)
        self._ideal_cmd_ids = frozenset((*elec.cmd_ids, elec.fd_id))
        # ideal_tick's bag (lockstep.LockstepBag, the fields lockstep_tick's bus reads as placeholders of their
        # types: an idle timed bus's arrays)
        placeholder = TimedBus(self.sc.bus.bitrate, self.sc.bus.data_bitrate, self.dt, protocol.cyclic_ids())
        self._placeholder_run = placeholder.run_arrays()
        p = self.plant
        self._ctl = 0  # the inbox's node (_ib has one)
        self._lt_status = np.zeros(2, dtype=np.int64)
        self._sample_t = np.zeros(2 * n)
        self._sampled = np.zeros(2)
        self._sample_mid = (*placeholder.row_queue_arrays, p.q, p.theta, p.dq, p.dtheta, *elec.module_arrays)
        self._sample_tail = {aux: (*elec.pack_arrays, *self._sample_rows[aux][1:], self._sample_t, self._sampled)
                             for aux in (False, True)}
        self._is_sensor = np.zeros(canbus.N_STD_IDS, dtype=np.uint8)
        self._tx_t = np.zeros(len(fw.tx_ids))
        self._cycle_args = (np.zeros(n, dtype=np.int64), np.zeros(n))
        self._todo = np.zeros((1, 2), dtype=np.int64)
        self._setup_cycle_end()
        self._bag_key, self._bags = None, {}

    def _inbox_rows(self, cap: int) -> None:
        """The controller's inbox on the ideal bus: cap rows laid out for the modules' frames."""
        width = self.elec.frame_rows.shape[1]
        fd = 1 if self.elec.use_fd else 0
        rows = np.zeros((1, cap, wire.ROW_COLS), dtype=np.int64)  # one node's, as a timed bus keeps its inboxes
        rows[0, :, wire.ROW_FD] = rows[0, :, wire.ROW_BRS] = fd
        rows[0, :, wire.ROW_DLC] = rows[0, :, wire.ROW_N] = width
        self._ib = (rows, np.zeros((1, cap), dtype=np.float64), np.zeros((1, cap, 64), dtype=np.uint8))
        self._ib_late = self._late = np.zeros(cap, dtype=np.uint8)

    def _ideal_rows_tick(self, k: int, t0: float, due: list[can.Message]) -> None:
        """A tick on the ideal bus with its frames as rows, in the message path's order (SYNC, the modules'
        frames sent at its reception, the host's, the controller's): the same frames reach the same
        participants at the same times, through the same firmware step (step_rows) and command decoding."""
        bus, fw, elec, p = self.bus, self.fw, self.elec, self.plant
        self.sync_rx_s = t0
        fw.sync_row(k)
        _, ids, fd, _, lens = self._sync_send
        bus.log_rows(1, self._ideal_ctl, ids, fd, lens, fw.sync_rows, t0)
        _, aux = elec.sample(p.q, p.theta, p.dq, p.dtheta)
        count, _, ids, fd, _, lens, _ = self._sample_rows[aux]
        bus.log_rows(count, self._ideal_joints, ids, fd, lens, elec.frame_rows, t0)
        if count + len(due) > self._ib_late.shape[0]:
            self._inbox_rows(2 * (count + len(due)))
        rows, data = self._ib[0][0], self._ib[2][0]
        rows[:count, wire.ROW_FID] = ids
        data[:count, :elec.frame_rows.shape[1]] = elec.frame_rows[:count]
        self._ideal_step(k, t0, count, due)

    def _ideal_step(self, k: int, t0: float, count: int, due: list[can.Message]) -> None:
        """The rest of an ideal-bus row tick once the modules' count frames are in the inbox: the host's
        frames after them, the firmware's step, its frames to the log and the modules, the cycle's end."""
        bus, fw, elec = self.bus, self.fw, self.elec
        rows, data = self._ib[0][0], self._ib[2][0]
        total = count
        for m in due:  # the scripted host's frames: well-formed standard data frames (host_tools.builders)
            m.timestamp = t0
            bus.log_message(NODE_HOST, m)
            d = bytes(m.data or b"")
            rows[total] = (m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, m.error_state_indicator,
                           m.is_remote_frame, m.dlc, len(d), 0)
            data[total, :len(d)] = np.frombuffer(d, dtype=np.uint8)
            total += 1
        fw.step_rows(total, rows, data, self._ib_late, k)
        if due:  # the rows after the modules' take their layout back, for a tick with more of those
            rows[count:total] = 0
            rows[count:total, wire.ROW_FD] = rows[count:total, wire.ROW_BRS] = 1 if elec.use_fd else 0
            rows[count:total, wire.ROW_DLC] = rows[count:total, wire.ROW_N] = elec.frame_rows.shape[1]
            data[count:total] = 0
        self._ideal_tail(t0)

    def _ideal_tail(self, t0: float) -> None:
        """The firmware's frames of this tick to the log and the modules (on an ideal bus every module gets
        every frame), the modules' cycle and the plant's tick, commands acting command_delay_s after t0."""
        bus, fw, elec, p, dt = self.bus, self.fw, self.elec, self.plant, self.dt
        m = fw.tx_count
        if m:
            bus.log_rows(m, self._ideal_ctl, fw.tx_ids, fw.tx_fd, fw.tx_len, fw.tx_data, t0)
            cmd = self._ideal_cmd_ids
            for i, fid in enumerate(fw.tx_ids[:m].tolist()):
                if fid in cmd:
                    elec.on_command_row(fid, fw.tx_data[i], int(fw.tx_len[i]), None)
        delay = self.command_delay_s
        tau, brake = elec.end_cycle(dt, p.effective_delay_s(dt, delay))
        p.step(dt, tau, brake, delay_s=delay)

    @property
    def t_s(self) -> float:
        return self.k * self.dt

    def _on_sync(self, msg: can.Message, t_rx: float) -> None:
        """The joint modules sample at SYNC reception and queue their frames (bus-off ones cannot)."""
        if self.sync_rx_s is not None:
            return  # one sample per SYNC, however many module nodes received it
        self.sync_rx_s = t_rx
        p = self.plant
        if self.timed and self._rows:
            rows, aux = self.elec.sample(p.q, p.theta, p.dq, p.dtheta)
            count, nodes, ids, fd, brs, lens, lag = self._sample_rows[aux]
            np.add(lag, t_rx, out=self._sample_t[:count])
            self.bus.send_rows(count, nodes, ids, fd, brs, lens, self.elec.frame_rows, self._sample_t)
            return
        frames = self.elec.on_sync(t_rx, p.q, p.theta, p.dq, p.dtheta)
        if not self.timed:
            for m in frames:
                self.bus.send(NODE_JOINTS, m)
            return
        for m in frames:
            node = self._sender[m.arbitration_id]
            self.bus.send(node, m, t_rx + self.cfg[int(node[5:])].sample_to_send_s)

    def _run_sampling(self, t_step: float, inputs: tuple | None = None, status: int | None = None) -> None:
        """The cycle's first window with the modules' SYNC sampling compiled into the bus run
        (kernels.bus_run_sampling); what it cannot do there (the SYNC with other events), _on_sync does.
        inputs, status: go on after lockstep_tick's run returned status, with the noise draws it took."""
        bus, elec = self.bus, self.elec
        enc, sg, aux = inputs if inputs is not None else elec.sample_inputs()
        mid, tail = self._sample_mid, self._sample_tail[aux]
        sampled = self._sampled
        if status is None:
            sampled[0] = 0.0

        def run(t_end: float) -> int:
            if self.sync_rx_s is not None:
                sampled[0] = 1.0  # _on_sync sampled already: the rest of the window is a plain run
            return hk.bus_run_sampling(t_end, SYNC_ID, *bus.run_arrays(), *mid, enc, sg, aux, *tail)

        if status is None or not bus.after_run(status)[0]:
            bus.run_until(t_step, run)
        if sampled[0] and self.sync_rx_s is None:
            elec.commit_sample(aux)
            self.sync_rx_s = float(sampled[1])

    def _one_call(self, k: int, t0: float, t_step: float, t_tx: float) -> int:
        """The tick in one compiled call (lockstep.lockstep_tick) as far as it goes, with the Python side's
        share of what it did; returns how far the tick got: LT_NONE (nothing done, not taken), LT_RAN (the
        run to the deadline done), LT_FIRMWARE (the firmware stepped, its frames not yet sent), LT_SENT (sent,
        the cycle's end to do the Python way) or LT_ALL."""
        bus, fw = self.bus, self.fw
        if bus.rules or not bus.sole_watcher(SYNC_ID):
            return lockstep.LT_NONE
        fw.tick = k
        quiet = fw.quiet_kind()
        if not quiet:
            return lockstep.LT_NONE
        bus.prepare_run()
        self._sync_t[0] = t0
        enc, sg, aux = inputs = self.elec.sample_inputs()
        self._sampled[0] = 0.0
        hold = quiet == core.QUIET_HOLD
        bad_before, varying, out = fw.quiet_varying(hold)
        tel = fw.quiet_telemetry()
        stage = lockstep.lockstep_tick(k, t0, t_step, t_tx, t0 + self.dt, tel == core.TEL_PYTHON, fw.rx_cap, enc, sg,
                                       *varying, self.plant.t_s, out, tel == core.TEL_KERNEL, self._lockstep_bag(aux))
        st = self._lt_status
        if stage == lockstep.LT_RUN:
            self._run_sampling(t_step, inputs, int(st[0]))
            return lockstep.LT_RAN
        if stage == lockstep.LT_NONE:
            return stage
        self.elec.commit_sample(aux)  # the kernel sampled at SYNC
        self.sync_rx_s = float(self._sampled[1])
        if stage >= lockstep.LT_FIRMWARE:
            rbi, _, rbd = bus.row_arrays
            fw.quiet_done(int(st[1]), rbi[self._ctl], rbd[self._ctl], None, bad_before, hold, (out[0], out[1], out[4]),
                          tel == core.TEL_KERNEL)
        if stage >= lockstep.LT_SENT:
            bus.after_run(int(st[0]))
        if stage == lockstep.LT_ALL:
            self.plant.ticked(self.dt)
            self.one_call_ticks += 1
        return stage

    def _lockstep_bag(self, aux: bool):
        """lockstep_tick's bag for this tick (aux: the modules send their aux frames), made again once the bus
        has replaced an array (its run_arrays() tuple is then a new one): the participants' other arrays in
        it are never replaced (the firmware's that may be go with each call: Firmware.quiet_varying)."""
        ra = self.bus.run_arrays() if self.timed else self._ideal_run_arrays()
        if ra is not self._bag_key:
            self._bag_key, self._bags = ra, {}
        bag = self._bags.get(aux)
        if bag is None:
            bag = self._bags[aux] = lockstep.make_bag(*self._bag_arrays(aux, ra))
        return bag

    def _ideal_run_arrays(self) -> tuple:
        """The bag's bus fields on the ideal bus: the placeholder's, but for the bus's scalars and frame log
        and the controller's inbox (one tuple while the inbox is the same)."""
        key = getattr(self, "_ideal_ra", None)
        if key is None or key[0] is not self._ib:
            ra = list(self._placeholder_run)
            bi, lgi, lgt, lgd = self.bus.log_arrays
            ra[6] = bi
            ra[21:27] = (*self._ib, lgi, lgt, lgd)
            self._ideal_ra = key = (self._ib, tuple(ra))
        return key[1]

    def _ideal_one_call(self, k: int, t0: float) -> bool:
        """A quiet tick on the ideal bus in one compiled call (lockstep.ideal_tick) as far as it goes, the
        Python side's share of what it did, and from where it stopped the rest the row path's way; False:
        not taken (the firmware's quiet tick does not apply, or the frame log is full)."""
        fw, elec = self.fw, self.elec
        fw.tick = k
        quiet = fw.quiet_kind()
        if not quiet:
            return False
        enc, sg, aux = elec.sample_inputs()
        hold = quiet == core.QUIET_HOLD
        bad_before, varying, out = fw.quiet_varying(hold)
        tel = fw.quiet_telemetry()
        stage = lockstep.ideal_tick(k, t0, self.command_delay_s, tel == core.TEL_PYTHON, fw.rx_cap, enc, sg, *varying,
                                    self.plant.t_s, out, tel == core.TEL_KERNEL, self._lockstep_bag(aux))
        if stage == lockstep.LT_NONE:
            return False
        elec.commit_sample(aux)
        self.sync_rx_s = t0
        if stage == lockstep.LT_RAN:
            self._ideal_step(k, t0, self._sample_rows[aux][0], [])
            return True
        rows, data = self._ib[0][0], self._ib[2][0]
        fw.quiet_done(int(self._lt_status[1]), rows, data, None, bad_before, hold, (out[0], out[1], out[4]),
                      tel == core.TEL_KERNEL)
        if stage == lockstep.LT_FIRMWARE:
            self._ideal_tail(t0)
            return True
        self.plant.ticked(self.dt)
        self.one_call_ticks += 1
        return True

    def _bag_arrays(self, aux: bool, run_arrays: tuple) -> tuple:
        """The bag's contents in lockstep.BAG_FIELDS' order."""
        fw = self.fw
        return (self._ctl, self._lt_status, *self._sync_send, fw.sync_rows, self._sync_t, *run_arrays, SYNC_ID,
                *self._sample_mid, aux, *self._sample_tail[aux], self._is_sensor, self._late,
                fw.quiet_bag, self._tx_nodes, self._tx_t, *self._cycle_args,
                _CMD_FD_ID, *self._end_rest, *self._end_tail)

    def _controller_rx(self) -> tuple[list[can.Message], list[can.Message]]:
        """(frames for this step, late ones): on a timed bus a sensor frame received outside this
        cycle's window [SYNC received, deadline] arrived after the deadline of its own cycle."""
        rx = self.bus.receive(NODE_CONTROLLER)
        if not self.timed:
            return rx, []
        opened = self.sync_rx_s
        out, late = [], []
        for m in rx:
            if m.arbitration_id in _SENSOR_IDS and (opened is None or m.timestamp < opened):
                late.append(m)
                self.bus.count_late(m.arbitration_id)
            else:
                out.append(m)
        self.late_frames += len(late)
        return out, late

    def _step_rows(self, k: int, t_tx: float) -> None:
        """The firmware's step on the controller's row inbox; its frames back onto the bus as rows. A sensor
        frame received before this cycle's SYNC (or with no SYNC received) is late."""
        bus, fw = self.bus, self.fw
        count, rbi, rbt, rbd = bus.take_rows(NODE_CONTROLLER)
        opened = math.inf if self.sync_rx_s is None else self.sync_rx_s
        late = self._late
        n_late = canbus.late_flags(count, rbi, rbt, self._is_sensor, opened, late)
        if n_late:
            for fid in rbi[:count, canbus.RB_FID][late[:count] != 0].tolist():
                bus.count_late(fid)
            self.late_frames += n_late
        fw.step_rows(count, rbi, rbd, late, k)

    def _send_tx_rows(self, t_tx: float) -> None:
        """The firmware's frames of this tick onto the bus as rows, from the controller at t_tx."""
        fw, m = self.fw, self.fw.tx_count
        if m:
            self._tx_t[:m] = t_tx
            self.bus.send_rows(m, self._tx_nodes, fw.tx_ids, fw.tx_fd, fw.tx_fd, fw.tx_len, fw.tx_data, self._tx_t)

    def _joints_rx_rows(self, t0: float) -> float:
        """_joints_rx on the modules' row inboxes."""
        bus, elec, todo = self.bus, self.elec, self._todo
        act, count, common = bus.take_inboxes(self._joint_idx, self._joint_lag, t0, SYNC_ID, _CMD_FD_ID, todo)
        if not count:
            return act
        rbi, _, rbd = bus.row_arrays
        idx = self._joint_idx
        if common:  # the one FD command every module received: decoded once
            node, i = int(idx[0]), int(todo[0, 1])
            elec.on_command_row(_CMD_FD_ID, rbd[node, i], int(rbi[node, i, canbus.RB_N]), None)
            return act
        for p, i in todo[:count].tolist():
            node = int(idx[p])
            if rbi[node, i, canbus.RB_EXT] or rbi[node, i, canbus.RB_REMOTE]:
                continue
            elec.on_command_row(int(rbi[node, i, canbus.RB_FID]), rbd[node, i], int(rbi[node, i, canbus.RB_N]), p)
        return act

    def _joints_rx(self, t0: float) -> float:
        """Hand the commands to the modules; return when the last of them acts, relative to t0."""
        if not self.timed:
            for m in self.bus.receive(NODE_JOINTS):
                self.elec.on_frame(m)
            return self.command_delay_s
        act = 0.0
        inboxes = []
        for j in range(1, self.n + 1):
            lag = self.cfg[j].receive_to_act_s
            box = [m for m in self.bus.receive(joint_node(j)) if m.arbitration_id != SYNC_ID]
            for m in box:
                act = max(act, m.timestamp + lag - t0)
            inboxes.append(box)
        first = inboxes[0][0] if inboxes[0] else None
        if first is not None and first.arbitration_id == _CMD_FD_ID and all(
                len(box) == 1 and box[0] is first for box in inboxes):
            self.elec.on_frame(first, None)  # the one FD command every module received: decoded once
            return act
        for j, box in enumerate(inboxes):
            for m in box:
                self.elec.on_frame(m, j)
        return act

    def tick(self) -> None:
        k, dt, bus = self.k, self.dt, self.bus
        t0 = k * dt
        self.sync_rx_s = None
        rows = self.timed and self._rows
        due = self.host.due(t0)
        t_step = t0 + (self.fw.pv["sensor_deadline_us"] * 1e-6 if self.timed else 0.0)
        t_tx = t_step + self.ctrl_cfg.compute_s if self.timed else t0
        if self.ideal_rows and self.bus.rows_only():
            self.bus.room(canbus.LG_CAP // 2)  # a tick's frames fit (flushed at its end)
            if not (self.one_call and not due and self._ideal_one_call(k, t0)):
                self._ideal_rows_tick(k, t0, due)
            self.bus.flush_rows()
            self.k += 1
            return
        joins = rows and self.compiled_joins
        stage = self._one_call(k, t0, t_step, t_tx) if joins and self.one_call and not due else lockstep.LT_NONE
        if stage == lockstep.LT_NONE:
            if rows:
                self.fw.sync_row(k)
                self._sync_t[0] = t0
                nodes, ids, fd, brs, lens = self._sync_send
                bus.send_rows(1, nodes, ids, fd, brs, lens, self.fw.sync_rows, self._sync_t)
            else:
                bus.send(NODE_CONTROLLER, self.fw.sync(k), t0)
            for m in due:
                bus.send(NODE_HOST, m, t0)
            if joins and bus.sole_watcher(SYNC_ID):
                self._run_sampling(t_step)
            else:
                bus.run_until(t_step)
        if stage <= lockstep.LT_RAN:
            if rows:
                self._step_rows(k, t_tx)
            else:
                rx, late = self._controller_rx()
                for m in self.fw.step(rx, k, late):
                    bus.send(NODE_CONTROLLER, m, t_tx)
        if stage <= lockstep.LT_FIRMWARE and rows:
            self._send_tx_rows(t_tx)
        if stage < lockstep.LT_ALL and not (stage < lockstep.LT_SENT and joins and self._cycle_end(t0 + dt, t0)):
            bus.run_until(t0 + dt)
            delay = self._joints_rx_rows(t0) if rows else self._joints_rx(t0)
            tau, brake = self.elec.end_cycle(dt, self.plant.effective_delay_s(dt, delay))
            self.plant.step(dt, tau, brake, delay_s=delay)
        bus.receive(NODE_HOST)  # the scripted host sends on time and reads no answer: drain its inbox
        if self._ideal:
            bus.flush_rows()
        self.k += 1

    def _cycle_end(self, t_end: float, t0: float) -> bool:
        """The bus to the cycle's end, the modules' commands and cycle and the plant's tick in one kernel
        call (kernels.cycle_end); False, with the bus run handled, when it stopped short: the caller goes
        on the Python way."""
        bus = self.bus
        if bus.rules:
            return False
        bus.prepare_run()
        status = hk.cycle_end(t_end, *bus.run_arrays(), *self._cycle_args, t0, SYNC_ID, _CMD_FD_ID, *self._end_rest,
                              self.plant.t_s, *self._end_tail)
        bus.after_run(status)
        if not self._cycle_done[0]:
            return False
        self.plant.ticked(self.dt)
        return True

    def run(self, seconds: float | None = None, on_tick: Callable[["Loop"], None] | None = None) -> None:
        ticks = int(math.floor((self.sc.duration_s if seconds is None else seconds) / self.dt + 1e-9))
        for _ in range(ticks):
            self.tick()
            if on_tick is not None:
                on_tick(self)
