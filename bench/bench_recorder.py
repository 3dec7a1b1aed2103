"""Can the MCAP recorder keep up (issue 15)? The recording child's work per simulated second.

Run: .venv/bin/python bench/bench_recorder.py
One simulated second of `hand_impact` (7-DoF, timed CAN FD bus, 10.5k frames/s) is captured in memory
(every frame as the bus delivered it, and the plant's truth per tick), then written through
`McapRecorder`, the writer `hil-sim run` runs in its child process (JSON messages, zstd-free chunks):
the time it takes is the child's work per simulated second, so 1 / that is the fastest real-time factor
a recorded run can reach before the recorder holds the loop back. The loop's own cost of recording
(handing tuples to the child) is in bench_loop's "mcap" rows. Best of 3.
"""
from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

import can

from hil_sim import scenario
from hil_sim.loop import Loop
from hil_sim.recorder import McapRecorder


def capture() -> tuple[list[can.Message], list[tuple]]:
    sc = scenario.load("hand_impact", {"duration_s": "1.0"})
    loop = Loop(sc)
    frames, truth = [], []
    loop.bus.add_tap(lambda m, s: frames.append(can.Message(
        arbitration_id=m.arbitration_id, data=bytes(m.data), is_fd=m.is_fd, bitrate_switch=m.bitrate_switch,
        timestamp=m.timestamp, is_extended_id=m.is_extended_id, is_error_frame=m.is_error_frame)))
    loop.run(on_tick=lambda lp: truth.append((lp.t_s, lp.plant.tau_ext_Nm.copy(), list(lp.plant.truth.values()))))
    return frames, truth


def main() -> None:
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{time.strftime('%Y-%m-%d')}")
    frames, truth = capture()
    best = float("inf")
    for _ in range(3):
        with tempfile.TemporaryDirectory() as d:
            rec = McapRecorder(Path(d) / "x.mcap", 7)
            t0 = time.perf_counter()
            k = 0
            for t_s, tau, contacts in truth:
                while k < len(frames) and frames[k].timestamp <= t_s:
                    rec.frame(frames[k])
                    k += 1
                rec.truth(t_s, tau, contacts)
            rec.close()
            best = min(best, time.perf_counter() - t0)
    print(f"one simulated second of hand_impact ({len(frames)} frames, {len(truth)} truth messages): written in "
          f"{best * 1e3:.0f} ms, so the recorder keeps up to {1.0 / best:.1f}x real time "
          f"({len(frames) / best:.0f} frames/s)")


if __name__ == "__main__":
    main()
