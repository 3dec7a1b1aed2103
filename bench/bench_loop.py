"""Real-time factor of `hil-sim run` (lockstep) and tick timing of `hil-sim serve` at 1 kHz.

Run: .venv/bin/python bench/bench_loop.py [--serve-seconds 60] [--rounds 3]
- lockstep: simulated seconds per wall second of the whole loop (plant, electronics, firmware, bus,
  run collector), for the 1-DoF and 7-DoF shipped impact scenarios, without and with the MCAP
  recording; best of interleaved rounds;
- serve: `hil-sim serve` in a subprocess (python-can-remote server included) for --serve-seconds of wall
  time at 1x, once alone and once with `python -m can.logger -i remote` attached as a client writing an
  ASC log: its own statistics, median and p99 lateness of tick starts against the schedule, overruns.
The serve floor runs serve's own pacing around a constant spin as long as hand_impact's median tick
work, with nothing else: the overruns this shared VM causes by itself (stalls of the guest).
Targets (issue 15): hand_impact >= 20x unrecorded, >= 10x with MCAP; sea_impact >= 50x / >= 25x; serve
hand_impact at 1x for 60 s with can.logger attached: <= 60 overruns, p99 lateness <= 200 us.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(name: str, seconds: float, logger: bool) -> dict:
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", name, "--port", str(port), "--json",
                          "--duration", str(seconds)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = None
    with tempfile.TemporaryDirectory() as d:
        if logger:
            time.sleep(3.0)  # the server is up
            log = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "remote", "-c",
                                    f"ws://127.0.0.1:{port}/", "-f", str(Path(d) / "x.asc")],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        out, err = p.communicate(timeout=seconds * 3 + 120)
        if log is not None:
            log.send_signal(signal.SIGINT)
            log.wait(30)
    if p.returncode != 0:
        raise SystemExit(f"serve failed: {err.strip()[-500:]}")
    return json.loads(out)


FLOOR = """
import gc, json, sys, time
from hil_sim.serve import GIL_SWITCH_S, wait_until
work_s, seconds = {work_s!r}, {seconds!r}
sys.setswitchinterval(GIL_SWITCH_S)
gc.collect(); gc.freeze()
late, overruns, t0 = [], 0, time.monotonic() + 0.01
for k in range(int(seconds * 1000)):
    deadline = t0 + k * 1e-3
    start = wait_until(deadline, False)
    late.append(start - deadline)
    while time.monotonic() - start < work_s:
        pass
    if time.monotonic() > deadline + 1e-3:
        overruns += 1
late.sort()
print(json.dumps({{"overruns": overruns, "ticks": len(late), "p99_us": late[int(0.99 * len(late))] * 1e6}}))
"""


def floor(work_us: float, seconds: float) -> dict:
    """serve's pacing (hil_sim.serve.wait_until) around a constant spin of work_us per tick, nothing else:
    the overruns and lateness this VM gives a loop whose work never varies."""
    p = subprocess.run([sys.executable, "-c", FLOOR.format(work_s=work_us * 1e-6, seconds=seconds)],
                       capture_output=True, text=True, timeout=seconds * 3 + 60)
    if p.returncode != 0:
        raise SystemExit(f"floor failed: {p.stderr.strip()[-500:]}")
    return json.loads(p.stdout)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve-seconds", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{time.strftime('%Y-%m-%d')}")
    best: dict[tuple[str, bool], float] = {}
    for _ in range(args.rounds):
        for name in ("sea_impact", "hand_impact"):
            for record in (False, True):
                best[(name, record)] = max(best.get((name, record), 0.0), rtf(name, record))
    print(f"lockstep, best of {args.rounds} interleaved rounds")
    print(f"{'scenario':<14} {'recording':<10} {'real-time factor':>16} {'us per tick':>12}")
    for (name, record), f in best.items():
        print(f"{name:<14} {'mcap' if record else 'none':<10} {f:16.2f} {1000.0 / f:12.0f}")
    for name, logger in (("sea_impact", False), ("hand_impact", False), ("hand_impact", True)):
        st = serve(name, args.serve_seconds, logger)
        client = "with can.logger attached" if logger else "no client"
        print(f"serve {name} 1 kHz x1 for {args.serve_seconds:g} s, {client}: lateness median "
              f"{st['lateness_us']['median']:.0f} us, p99 {st['lateness_us']['p99']:.0f} us, overruns "
              f"{st['overruns']} of {st['ticks']}, tick work median {st['tick_work_us']['median']:.0f} us")
        work = st["tick_work_us"]["median"]
    fl = floor(work, args.serve_seconds)
    print(f"serve floor: the same pacing around a constant {work:.0f} us spin per tick for {args.serve_seconds:g} s "
          f"(no simulation, no client): lateness p99 {fl['p99_us']:.0f} us, overruns {fl['overruns']} of {fl['ticks']}")


if __name__ == "__main__":
    main()
