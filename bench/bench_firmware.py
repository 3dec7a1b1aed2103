"""Time of one firmware tick, median and 99th percentile, for 1 and 7 joints.

Run: .venv/bin/python bench/bench_firmware.py
The per-tick input frames (sensor, aux, host) are recorded from a lockstep run
of a shipped scenario first, then replayed into a fresh firmware core: only
`Firmware.step_rows` (the frame rows both buses' row paths hand it) and `step` on the same frames as
messages, its peer, are timed. Target (issue 15): 7 joints <= 25 us on
this 2-core machine (receive, fault checks, estimation, observer, detection, control law and frame
packing are compiled; the state machine, the host service and, on `step`, the python-can Messages are
Python).
"""
from __future__ import annotations

import platform
import statistics
import sys
import time

import numpy as np

from hil_sim import scenario
from hil_sim.loop import Loop, firmware_config
from joint_firmware import protocol, wire
from joint_firmware.core import Firmware


def record(name: str, seconds: float) -> tuple[scenario.Scenario, list[tuple], bool]:
    """Each tick's firmware input of a lockstep run, as rows (`step_rows`: both buses' row paths) or, on a
    loop on the message path, messages (`step`), copied. The loop's quiet tick in one call runs the
    firmware's kernel inside a larger one, not through `step_rows`: it is off here, so every tick is
    captured."""
    sc = scenario.load(name, {"duration_s": str(seconds)})
    loop = Loop(sc)
    loop.one_call = False
    ticks: list[tuple] = []
    step, step_rows = loop.fw.step, loop.fw.step_rows

    def capture(rx, k, late=()):
        ticks.append((list(rx), list(late)))
        return step(rx, k, late)

    def capture_rows(count, rows, data, late, k):
        ticks.append((count, rows[:count].copy(), data[:count].copy(), late[:count].copy()))
        return step_rows(count, rows, data, late, k)

    loop.fw.step, loop.fw.step_rows = capture, capture_rows
    loop.run()
    return sc, ticks, loop._rows if loop.timed else loop.ideal_rows


def as_messages(tick: tuple) -> tuple[list, list]:
    """A row tick as the messages `step` takes (the message path's peer on the same frames)."""
    count, rows, data, late = tick
    msgs = [protocol.message(int(rows[i, wire.ROW_FID]), data[i, :rows[i, wire.ROW_N]].tobytes(), 0.0,
                             bool(rows[i, wire.ROW_FD])) for i in range(count)]
    return [m for m, x in zip(msgs, late) if not x], [m for m, x in zip(msgs, late) if x]


def time_ticks(sc, ticks, rows: bool, rounds: int = 3) -> tuple[float, float]:
    best_med, best_p99 = float("inf"), float("inf")
    for _ in range(rounds):
        fw = Firmware(firmware_config(sc))
        samples = []
        for k, tick in enumerate(ticks):
            if rows:
                count, r, d, late = tick
                t0 = time.perf_counter()
                fw.step_rows(count, r, d, late, k)
            else:
                rx, late = tick
                t0 = time.perf_counter()
                fw.step(rx, k, late)
            samples.append(time.perf_counter() - t0)
        samples.sort()
        best_med = min(best_med, statistics.median(samples) * 1e6)
        best_p99 = min(best_p99, samples[int(0.99 * len(samples))] * 1e6)
    return best_med, best_p99


def main() -> None:
    x = np.ones(28)
    import timeit
    cal = min(timeit.repeat(lambda: x + x, number=20000, repeat=5)) / 20000 * 1e6
    print(f"machine: {platform.machine()} python {platform.python_version()}; numpy op on a 28-vector {cal:.2f} us")
    print(f"{'scenario':<14} {'joints':>6} {'ticks':>6} {'path':>10} {'median_us':>10} {'p99_us':>8}")
    for name in ("sea_impact", "hand_impact"):
        sc, ticks, rows = record(name, 2.0)
        runs = [("step_rows", ticks, True), ("step", [as_messages(t) for t in ticks], False)] if rows else \
            [("step", ticks, False)]
        for path, data, is_rows in runs:
            med, p99 = time_ticks(sc, data, is_rows)
            print(f"{name:<14} {sc.robot.n:>6} {len(ticks):>6} {path:>10} {med:10.1f} {p99:8.1f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
