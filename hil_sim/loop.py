"""The lockstep HIL loop: firmware core, joint electronics, plant and a scripted host on one CAN bus.

Each tick k (t = k dt, simulated time; wall clock is never read here):
 1. the controller sends SYNC;
 2. the joint modules sample their encoders at SYNC and send sensor (and aux) frames;
 3. scripted host commands due by t are sent;
 4. the firmware steps on what it received and sends commands, responses, telemetry;
 5. the modules take the commands; the drivers update; the plant integrates one tick,
    the new torques taking effect `command_delay_s` after the sample (bus + driver latency).

Every frame passes through a bus object (`IdealBus` here: delivered at once, in
order, with its simulated timestamp); a timing model with arbitration can
replace it without touching the firmware or the plant (the `Bus` protocol).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import can

from host_tools import builders
from joint_firmware.config import FirmwareConfig
from joint_firmware.core import Firmware
from joint_firmware import protocol

from .electronics import JointElectronics
from .plant import FlexibleJointPlant
from .scenario import HostCommand, Scenario

NODE_CONTROLLER, NODE_JOINTS, NODE_HOST = "controller", "joints", "host"


class Bus(Protocol):
    """What the loop needs of a bus: nodes send, the others receive; taps see every frame."""

    def send(self, sender: str, msg: can.Message) -> None: ...

    def receive(self, node: str) -> list[can.Message]: ...

    def add_tap(self, tap: Callable[[can.Message, str], None]) -> None: ...


class IdealBus:
    """In-process broadcast bus: each frame reaches every other node at once, in send order."""

    def __init__(self, nodes=(NODE_CONTROLLER, NODE_JOINTS, NODE_HOST)):
        self.inbox: dict[str, list[can.Message]] = {n: [] for n in nodes}
        self.taps: list[Callable[[can.Message, str], None]] = []
        self.frames = 0
        self.bits = 0

    def add_tap(self, tap) -> None:
        self.taps.append(tap)

    def send(self, sender: str, msg: can.Message) -> None:
        self.frames += 1
        for node, box in self.inbox.items():
            if node != sender:
                box.append(msg)
        for tap in self.taps:
            tap(msg, sender)

    def receive(self, node: str) -> list[can.Message]:
        box = self.inbox[node]
        self.inbox[node] = []
        return box


@dataclass
class ScriptedHost:
    """Sends a scenario's host commands at their times, with increasing sequence numbers."""

    commands: list[HostCommand]
    seq: int = 0
    next_index: int = 0
    sent: list[tuple[float, str]] = field(default_factory=list)

    def due(self, t_s: float) -> list[can.Message]:
        out = []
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
    return FirmwareConfig.from_description(sc.robot, sc.sensors, sc.firmware_mass_scale, sc.dt_s,
                                           sc.command_frames, sc.firmware_params)


class Loop:
    """One scenario's participants wired together; `tick()` advances one control period."""

    def __init__(self, sc: Scenario, bus: Bus | None = None, command_delay_s: float | None = None):
        self.sc = sc
        self.dt = sc.dt_s
        self.plant = FlexibleJointPlant(sc.robot, contacts=sc.obstacles, forces=sc.forces, substeps=sc.substeps)
        self.plant.set_state(sc.q0_rad)
        self.plant.check_integrable(sc.q0_rad, sc.dt_s)
        self.elec = JointElectronics(sc.robot, sc.sensors, seed=sc.seed, use_fd=sc.command_frames == "fd")
        self.fw = Firmware(firmware_config(sc))
        self.host = ScriptedHost(list(sc.commands))
        self.bus = bus or IdealBus()
        # sample-to-effect latency: about half a cycle (frames on the bus, compute, driver), on a substep
        self.command_delay_s = 0.5 * sc.dt_s if command_delay_s is None else command_delay_s
        self.k = 0
        self.host_rx: list[can.Message] = []

    @property
    def t_s(self) -> float:
        return self.k * self.dt

    def tick(self) -> None:
        k, t, bus, p = self.k, self.k * self.dt, self.bus, self.plant
        bus.send(NODE_CONTROLLER, self.fw.sync(k))
        for m in bus.receive(NODE_JOINTS):
            self.elec.on_frame(m)  # SYNC (ignored by the command path) and anything else on the bus
        for m in self.elec.on_sync(t, p.q, p.theta, p.dq, p.dtheta):
            bus.send(NODE_JOINTS, m)
        for m in self.host.due(t):
            m.timestamp = t
            bus.send(NODE_HOST, m)
        for m in self.fw.step(bus.receive(NODE_CONTROLLER), k):
            bus.send(NODE_CONTROLLER, m)
        for m in bus.receive(NODE_JOINTS):
            self.elec.on_frame(m)
        self.host_rx.extend(m for m in bus.receive(NODE_HOST)
                            if m.arbitration_id in (protocol.codec("HOST_RESP").frame_id,
                                                    protocol.codec("PARAM_RESP").frame_id))
        tau, brake = self.elec.end_cycle(self.dt)
        p.step(self.dt, tau, brake, delay_s=self.command_delay_s)
        self.k += 1

    def run(self, seconds: float | None = None, on_tick: Callable[["Loop"], None] | None = None) -> None:
        ticks = int(math.floor((self.sc.duration_s if seconds is None else seconds) / self.dt + 1e-9))
        for _ in range(ticks):
            self.tick()
            if on_tick is not None:
                on_tick(self)
