"""Can the MCAP recorder keep up (issue 15)? The recording child's work per simulated second.

Run: .venv/bin/python bench/bench_recorder.py
One simulated second of `hand_impact` (7-DoF, timed CAN FD bus, 10.5k frames/s) is captured in memory
(the items `RecorderProcess` hands its child: the bus's row-tap batches and the plant's truth per
tick), then written as the recording child of `hil-sim run` writes them (`_apply` on a McapRecorder:
JSON messages, the 3D topics, foxglove-sdk's MCAP writer, 32 KiB zstd chunks):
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
from types import SimpleNamespace

from hil_sim import scenario
from hil_sim.loop import Loop
from hil_sim.recorder import _FRAMES, _TRUTH, McapRecorder, RecorderProcess, _apply
from hil_sim.scene3d import Scene3D


def capture() -> list[tuple]:
    """Every item `hil-sim run`'s recorder hands its child over one simulated second, in order, made by
    RecorderProcess's own methods: the bus's row-tap batches and the plant's truth per tick."""
    sc = scenario.load("hand_impact", {"duration_s": "1.0"})
    loop = Loop(sc)
    items: list[tuple] = []
    sink = SimpleNamespace(_add=items.append)  # what RecorderProcess would send down its pipe
    loop.bus.add_row_tap(lambda c, lgi, lgt, lgd: RecorderProcess.frame_rows(sink, c, lgi, lgt, lgd))
    loop.run(on_tick=lambda lp: RecorderProcess.truth(sink, lp.t_s, lp.plant.tau_ext_Nm,
                                                       list(lp.plant.truth.values()), lp.plant.q))
    return sc, items


def main() -> None:
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{time.strftime('%Y-%m-%d')}")
    sc, items = capture()
    frames = sum(it[1] for it in items if it[0] == _FRAMES)
    truth = sum(1 for it in items if it[0] == _TRUTH)
    best = float("inf")
    for _ in range(3):
        with tempfile.TemporaryDirectory() as d:
            rec = McapRecorder(Path(d) / "x.mcap", 7, scene=Scene3D(sc.robot, sc.obstacles, sc.forces))
            t0 = time.perf_counter()
            for it in items:
                _apply(rec, it)  # what the child does with each
            rec.close()
            best = min(best, time.perf_counter() - t0)
    print(f"one simulated second of hand_impact ({frames} frames, {truth} truth messages): written in "
          f"{best * 1e3:.0f} ms, so the recorder keeps up to {1.0 / best:.1f}x real time "
          f"({frames / best:.0f} frames/s)")


if __name__ == "__main__":
    main()
