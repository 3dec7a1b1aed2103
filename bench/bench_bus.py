"""Overhead of the CAN bus timing model per tick, 7-DoF CAN FD scenario, against the ideal bus (issue 8).

Run: .venv/bin/python bench/bench_bus.py [--seconds 2] [--rounds 3]
Both sides run the same scenario (bus_fd: 7-DoF, CAN FD 1/5 Mbit/s, a hand impact) through the whole
lockstep loop without a recording; the ideal side only switches `bus.model` to "ideal". Rounds are
interleaved and the best of each side is kept (this VM's speed drifts by up to 2x over minutes).
Printed: both real-time factors and the wall time per tick of each (noisy: the plant and firmware
dominate and drift with the VM), then the bus on its own: the exact sequence of one run's bus
operations (sends, SYNC-triggered sends, time steps, receives) replayed through a fresh timed and a
fresh ideal bus, whose difference per tick is the timing model's overhead without the noise of the
rest; and the cost of one frame-length computation. The loop runs the timed bus on its row path (frames
as arrays, hil_sim/loop.py) and the ideal bus on messages; the replay is of the message API on both.
"""
from __future__ import annotations

import argparse
import platform
import time
import timeit

import can

from hil_sim import scenario
from hil_sim.canbus import TimedBus
from hil_sim.canframe import frame_bits
from hil_sim.loop import SYNC_ID, IdealBus, Loop, make_bus


def loop_seconds(model: str, seconds: float) -> tuple[float, int, int]:
    sc = scenario.load("bus_fd", {"bus.model": model, "duration_s": str(seconds)})
    loop = Loop(sc)
    ticks = int(round(seconds / sc.dt_s))
    t0 = time.perf_counter()
    for _ in range(ticks):
        loop.tick()
    wall = time.perf_counter() - t0
    frames = loop.bus.frames
    return wall, ticks, frames


def per_frame_costs() -> tuple[float, float]:
    m = can.Message(arbitration_id=0x113, is_extended_id=False, data=bytes(range(8)), is_fd=True, bitrate_switch=True)
    n = 20000
    bits_us = min(timeit.repeat(lambda: frame_bits(m), number=n, repeat=5)) / n * 1e6
    bus = TimedBus(1_000_000, 5_000_000, 1e-3, frozenset({0x113}))
    for name in ("a", "b", "c"):
        bus.add_node(name)
    k = [0]

    def one():
        t = k[0] * 60e-6
        bus.send("a", can.Message(arbitration_id=0x113, is_extended_id=False, data=bytes(8), is_fd=True,
                                  bitrate_switch=True), t)
        bus.run_until(t + 60e-6)
        bus.receive("b")
        bus.receive("c")
        k[0] += 1
    bus_us = min(timeit.repeat(one, number=n, repeat=5)) / n * 1e6
    return bits_us, bus_us


class _Recorder(TimedBus):
    """The timed bus of a real run, logging every operation the loop makes on it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.ops: list[tuple] = []
        self._in_delivery = False

    def send(self, sender, msg, t_s=None):
        copy = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, data=msg.data,
                           is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, timestamp=msg.timestamp)
        self.ops.append(("cb" if self._in_delivery else "send", sender, copy, t_s))
        super().send(sender, msg, t_s)

    def run_until(self, t_s):
        self.ops.append(("run", t_s))
        super().run_until(t_s)

    def receive(self, node):
        self.ops.append(("recv", node))
        return super().receive(node)

    def _run_watchers(self, msg, eof):
        self._in_delivery = True
        try:
            super()._run_watchers(msg, eof)
        finally:
            self._in_delivery = False


def record_ops(seconds: float) -> tuple[list[tuple], object]:
    sc = scenario.load("bus_fd", {"duration_s": str(seconds)})
    real = make_bus(sc, sc.robot.n)
    bus = _Recorder(real.bitrate, real.data_bitrate, real.cycle_s, real.cyclic_ids)
    for name, node in real.nodes.items():
        bus.add_node(name, node.cfg, node.accept)
    loop = Loop(sc, bus=bus)
    for _ in range(int(round(seconds / sc.dt_s))):
        loop.tick()
    return bus.ops, sc


def replay_ops(ops, make) -> float:
    """Wall time of replaying the operations; SYNC-triggered sends go out from a SYNC watcher."""
    fresh = [(op[0], op[1], can.Message(arbitration_id=op[2].arbitration_id, is_extended_id=False,
                                        data=op[2].data, is_fd=op[2].is_fd, bitrate_switch=op[2].bitrate_switch,
                                        timestamp=op[2].timestamp), op[3]) if op[0] in ("send", "cb") else op
             for op in ops]
    callbacks = [op for op in fresh if op[0] == "cb"]
    bus = make()
    state = {"i": 0}

    def on_sync(msg, t):
        # the modules' answers to this SYNC: every consecutive "cb" send of the recording
        i = state["i"]
        while i < len(callbacks) and callbacks[i][0] == "cb":
            _, sender, m, t_s = callbacks[i]
            bus.send(sender, m, t_s)
            i += 1
            if i < len(callbacks) and callbacks[i][2].arbitration_id == SYNC_ID:
                break
        state["i"] = i

    bus.watch(SYNC_ID, on_sync)
    t0 = time.perf_counter()
    for op in fresh:
        kind = op[0]
        if kind == "send":
            bus.send(op[1], op[2], op[3])
        elif kind == "run":
            bus.run_until(op[1])
        elif kind == "recv":
            bus.receive(op[1])
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per round")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}")
    best = {"ideal": None, "timed": None}
    for _ in range(args.rounds):
        for model in ("ideal", "timed"):
            r = loop_seconds(model, args.seconds)
            if best[model] is None or r[0] < best[model][0]:
                best[model] = r
    print(f"scenario bus_fd, {args.seconds:g} s simulated per round, best of {args.rounds} interleaved rounds")
    per_tick = {}
    for model, (wall, ticks, frames) in best.items():
        per_tick[model] = wall / ticks * 1e6
        print(f"  {model:<5} bus: real-time factor {args.seconds / wall:5.2f}, {per_tick[model]:7.1f} us per tick, "
              f"{frames / ticks:4.1f} frames per tick")
    over = per_tick["timed"] - per_tick["ideal"]
    print(f"  timing model overhead: {over:.1f} us per tick ({100 * over / per_tick['ideal']:.0f} % of the ideal "
          f"loop's tick); ratio of real-time factors ideal/timed {per_tick['timed'] / per_tick['ideal']:.2f}")
    ops, sc = record_ops(args.seconds)
    ticks = int(round(args.seconds / sc.dt_s))

    def timed():
        # the recorded operations are the message API's (record_ops's nodes are Python nodes): replay them
        # on the same nodes (the loop's row path is in the real-time factors above)
        real = make_bus(sc, sc.robot.n)
        bus = TimedBus(real.bitrate, real.data_bitrate, real.cycle_s, real.cyclic_ids)
        for name, node in real.nodes.items():
            bus.add_node(name, node.cfg, node.accept)
        return bus

    def ideal():
        return IdealBus(nodes=("controller", "host") + tuple(f"joint{j}" for j in range(1, 8)))
    walls = {"ideal": [], "timed": []}
    for _ in range(max(5, args.rounds)):
        walls["timed"].append(replay_ops(ops, timed))
        walls["ideal"].append(replay_ops(ops, ideal))
    t_timed, t_ideal = min(walls["timed"]) / ticks * 1e6, min(walls["ideal"]) / ticks * 1e6
    print(f"  the bus alone (message API), one run's {len(ops)} operations replayed (best of {len(walls['timed'])}): timed "
          f"{t_timed:.1f} us per tick, ideal {t_ideal:.1f} us per tick: overhead {t_timed - t_ideal:.1f} us per tick")
    bits_us, bus_us = per_frame_costs()
    print(f"  one FD frame's exact bit count: {bits_us:.2f} us; one frame through the timed bus (queue, "
          f"arbitrate, deliver to 2 nodes): {bus_us:.2f} us")


if __name__ == "__main__":
    main()
