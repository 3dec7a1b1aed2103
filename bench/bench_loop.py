"""Real-time factor of `hil-sim run` (lockstep) and tick timing of `hil-sim serve` at 1 kHz.

Run: .venv/bin/python bench/bench_loop.py [--serve-seconds 60]
- lockstep: simulated seconds per wall second of the whole loop (plant, electronics, firmware, bus,
  run collector), for the 1-DoF and 7-DoF shipped scenarios, with and without the MCAP recording;
- serve: `hil-sim serve` in a subprocess (python-can-remote server included, no client), its own
  statistics: median and p99 lateness of tick starts against the schedule, overruns.
Targets (issue 5): lockstep 7-DoF >= 10x real time, 1-DoF >= 50x; serve at 1 kHz with no overruns and
p99 lateness < 200 us, on a 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil_sim import scenario
from hil_sim.run import run_scenario


def rtf(name: str, record: bool) -> float:
    sc = scenario.load(name)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_scenario(sc, Path(d) / "x.mcap" if record else None)
        return sc.duration_s / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve-seconds", type=float, default=60.0)
    args = ap.parse_args()
    print(f"machine: {platform.machine()} python {platform.python_version()}")
    print(f"{'scenario':<14} {'recording':<10} {'real-time factor':>16}")
    for name in ("sea_impact", "hand_impact"):
        for record in (False, True):
            print(f"{name:<14} {'mcap' if record else 'none':<10} {rtf(name, record):16.2f}")
    for sc_name, factor, low_cpu in (("sea_impact", 1.0, False), ("sea_impact", 1.0, True),
                                     ("hand_impact", 1.0, False), ("hand_impact", 0.25, False)):
        seconds = args.serve_seconds * factor
        p = subprocess.run([sys.executable, "-m", "hil_sim.cli", "serve", sc_name, "--port", "0", "--json",
                            "--realtime-factor", str(factor), "--duration", str(seconds)]
                           + (["--low-cpu"] if low_cpu else []),
                           capture_output=True, text=True, timeout=args.serve_seconds * 3 + 120)
        stats = json.loads(p.stdout)
        mode = "sleeping between ticks (--low-cpu)" if low_cpu else "busy between ticks"
        print(f"serve {sc_name} 1 kHz x{factor:g} for {args.serve_seconds:g} s wall, {mode}: lateness median "
              f"{stats['lateness_us']['median']:.0f} us, p99 {stats['lateness_us']['p99']:.0f} us, overruns "
              f"{stats['overruns']} of {stats['ticks']}, tick work median {stats['tick_work_us']['median']:.0f} us")


if __name__ == "__main__":
    main()
