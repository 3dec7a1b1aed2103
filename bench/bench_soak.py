"""Memory over a long run (issue 15, no allocation in the tick): lockstep and served loops stay flat.

Run: .venv/bin/python bench/bench_soak.py [--sim-minutes 10] [--serve-minutes 10]
- lockstep: the 7-DoF free-motion scenario's arm moving back and forth between two poses without end
  (a move every 1.5 s), --sim-minutes of simulated time at full speed, unrecorded, in this process: the
  process RSS (from /proc) every simulated minute; then one more simulated minute under tracemalloc (which
  slows the loop about 5x): the bytes the ticks keep, and where;
- serve: `hil-sim serve hand_impact` (wall clock, python-can-remote server, no recording) for
  --serve-minutes, its RSS read from /proc/PID/status every minute from outside.
A flat line is the claim: growth per minute is printed against the first minute.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from hil_sim import scenario
from hil_sim.loop import Loop
from hil_sim.scenario import HostCommand

PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024



def _where(frame) -> str:
    """file:line of an allocation, relative to the checkout (the page must not name this machine's paths)."""
    root = Path(__file__).resolve().parents[1]
    try:
        name = Path(frame.filename).resolve().relative_to(root)
    except ValueError:
        name = Path(frame.filename).name  # outside the checkout: the library's file name
    return f"{name}:{frame.lineno}"

def rss_mb(pid: int | None = None) -> float:
    with open(f"/proc/{pid or 'self'}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return math.nan


def lockstep(sim_minutes: float) -> list[tuple[float, float, float]]:
    sc = scenario.load("free_motion")
    poses = ([math.radians(x) for x in (50, -10, 30, -100, 40, 120, 90)],
             [math.radians(x) for x in (-30, -50, -20, -150, -30, 80, 0)])
    seconds = sim_minutes * 60.0
    sc.commands = [HostCommand(0.05, "enable")] + [
        HostCommand(0.2 + 1.5 * k, "move", q_rad=poses[k % 2], duration_s=1.2)
        for k in range(int(seconds / 1.5) + 1)]
    sc.duration_s = seconds
    loop = Loop(sc)
    loop.run(1.0)  # warm: every kernel and path once
    rows = []
    t0 = time.perf_counter()
    per_minute = int(round(60.0 / sc.dt_s))
    for minute in range(int(sim_minutes)):
        for _ in range(per_minute):
            loop.tick()
        rows.append((minute + 1, math.nan, rss_mb()))
        assert not np.any(np.isnan(loop.plant.x))
    wall = time.perf_counter() - t0
    moved = abs(loop.plant.q[0] - poses[0][0]) < 1.0 or abs(loop.plant.q[0] - poses[1][0]) < 1.0
    print(f"lockstep free motion, {sim_minutes:g} simulated minutes at full speed in {wall:.0f} s wall "
          f"({sim_minutes * 60 / wall:.1f}x real time), state {loop.fw.state.name}, arm moving: {moved}")
    # then tracemalloc (it slows the loop about 5x): what the ticks allocate and keep
    tracemalloc.start(5)
    for _ in range(per_minute // 6):
        loop.tick()
    before = tracemalloc.take_snapshot()
    traced0, _ = tracemalloc.get_traced_memory()
    ticks = per_minute
    for _ in range(ticks):
        loop.tick()
    traced1, _ = tracemalloc.get_traced_memory()
    top = tracemalloc.take_snapshot().compare_to(before, "lineno")[:3]
    tracemalloc.stop()
    print(f"tracemalloc over {ticks} ticks (1 simulated minute, {ticks // 1500} moves): traced memory "
          f"{traced0 / 1e6:.3f} -> {traced1 / 1e6:.3f} MB ({(traced1 - traced0) / ticks:+.1f} bytes per tick); "
          "largest growth:")
    for st in top:
        print(f"  {st.size_diff / 1e3:+.1f} kB in {st.count_diff:+d} blocks at {_where(st.traceback[0])}")
    return rows


def serve(minutes: float) -> list[tuple[float, float]]:
    p = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "hand_impact", "--port", "0", "--json",
                          "--duration", str(minutes * 60.0 + 5.0)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rows = []
    try:
        time.sleep(5.0)  # start-up: imports, kernels from the cache, the server
        for minute in range(int(minutes) + 1):
            rows.append((minute, rss_mb(p.pid)))
            if minute < int(minutes):
                time.sleep(60.0)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim-minutes", type=float, default=10.0)
    ap.add_argument("--serve-minutes", type=float, default=10.0)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{time.strftime('%Y-%m-%d')}")
    rows = lockstep(args.sim_minutes)
    print("RSS MB by simulated minute: " + ", ".join(f"{rss:.1f}" for _, _, rss in rows))
    if args.serve_minutes > 0:
        srows = serve(args.serve_minutes)
        print(f"serve hand_impact, {args.serve_minutes:g} wall minutes: RSS MB by minute: "
              + ", ".join(f"{r:.1f}" for _, r in srows))


if __name__ == "__main__":
    main()
