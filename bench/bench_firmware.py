"""Time of one firmware tick, median and 99th percentile, for 1 and 7 joints.

Run: .venv/bin/python bench/bench_firmware.py
The per-tick input frames (sensor, aux, host) are recorded from a lockstep run
of a shipped scenario first, then replayed into a fresh firmware core: only
`Firmware.step` is timed. Target (issue 15): 7 joints <= 25 us on this 2-core
machine (receive, fault checks, estimation, observer, detection, control law and
frame packing are compiled; sorting frames by ID, the state machine, the host
service and the python-can Messages are Python).
"""
from __future__ import annotations

import platform
import statistics
import sys
import time

import numpy as np

from hil_sim import scenario
from hil_sim.loop import Loop, firmware_config
from joint_firmware.core import Firmware


def record(name: str, seconds: float) -> tuple[scenario.Scenario, list[tuple[list, list]]]:
    sc = scenario.load(name, {"duration_s": str(seconds)})
    loop = Loop(sc)
    ticks: list[tuple[list, list]] = []
    orig = loop.fw.step

    def capture(rx, k, late=()):
        ticks.append((list(rx), list(late)))
        return orig(rx, k, late)

    loop.fw.step = capture
    loop.run()
    return sc, ticks


def time_ticks(sc, ticks, rounds: int = 3) -> tuple[float, float]:
    best_med, best_p99 = float("inf"), float("inf")
    for _ in range(rounds):
        fw = Firmware(firmware_config(sc))
        samples = []
        for k, (rx, late) in enumerate(ticks):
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
    print(f"{'scenario':<14} {'joints':>6} {'ticks':>6} {'median_us':>10} {'p99_us':>8}")
    for name in ("sea_impact", "hand_impact"):
        sc, ticks = record(name, 2.0)
        med, p99 = time_ticks(sc, ticks)
        print(f"{name:<14} {sc.robot.n:>6} {len(ticks):>6} {med:10.1f} {p99:8.1f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
