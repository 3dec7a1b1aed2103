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
from joint_firmware import protocol

from . import canbus
from . import kernels as hk
from . import lockstep
from .canbus import NodeConfig, TimedBus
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
        self.frames = 0

    @property
    def delivered(self) -> int:
        return self.frames

    def add_tap(self, tap, ids: frozenset[int] | None = None) -> None:
        """Call tap(msg, sender) for every frame sent (ids: only for these IDs)."""
        if ids is None:
            self.taps.append(tap)
        else:
            self._filtered.append((ids, tap))

    def watch(self, frame_id: int, callback) -> None:
        self.watchers.setdefault(frame_id, []).append(callback)

    def send(self, sender: str, msg: can.Message, t_s: float | None = None) -> None:
        if t_s is not None:
            msg.timestamp = t_s
        self.frames += 1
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
        ec, es, _, _, tau, brake = elec.cycle_arrays  # the modules' ei, ef come with the command arrays
        self._end_args = (ec, es, tau, brake)
        self._cmd_args = elec.command_arrays  # fixed arrays, and the settings as taken at construction
        self._plant_args = pl = self.plant.tick_arrays
        self._cycle_done = np.zeros(1, dtype=np.int64)
        # cycle_end's arguments around (t0, the IDs) and the plant's clock: made once
        self._end_rest = (self._todo, *self._cmd_args, self.dt, *self._end_args, *pl[:12])
        self._end_tail = (self.plant.substeps, *pl[12:], self._cycle_done)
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
        fw.sync_row(k)
        self._sync_t[0] = t0
        enc, sg, aux = inputs = self.elec.sample_inputs()
        self._sampled[0] = 0.0
        hold = quiet == core.QUIET_HOLD
        bad_before, varying, out = fw.quiet_varying(hold)
        stage = lockstep.lockstep_tick(t0, t_step, t_tx, t0 + self.dt, fw.telemetry_tick(), fw.rx_cap, enc, sg,
                                       *varying, self.plant.t_s, out, self._lockstep_bag(aux))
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
            fw.quiet_done(int(st[1]), rbi[self._ctl], rbd[self._ctl], None, bad_before, hold, (out[0], out[1], out[4]))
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
        ra = self.bus.run_arrays()
        if ra is not self._bag_key:
            self._bag_key, self._bags = ra, {}
        bag = self._bags.get(aux)
        if bag is None:
            bag = self._bags[aux] = lockstep.make_bag(*self._bag_arrays(aux, ra))
        return bag

    def _bag_arrays(self, aux: bool, run_arrays: tuple) -> tuple:
        """The bag's contents in lockstep.BAG_FIELDS' order."""
        fw = self.fw
        return (self._ctl, self._lt_status, *self._sync_send, fw.sync_rows, self._sync_t, *run_arrays, SYNC_ID,
                *self._sample_mid, aux, *self._sample_tail[aux], self._is_sensor, self._late,
                *lockstep.firmware_fixed(fw.quiet_args(False)[1]), self._tx_nodes, self._tx_t, *self._cycle_args,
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
