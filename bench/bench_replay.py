"""Replay benchmarks: playback timing against python-can's player, and throughput.

Run: .venv/bin/python bench/bench_replay.py
- timing: a 2 s recording of a 1 kHz hil-sim run (about 10k frames/s) is played at 1x by
  `jointctl replay` and by `python -m can.player` (both in this process, on the same virtual
  bus; a receiver thread timestamps arrivals); error = arrival time - schedule - the smallest such
  difference (each player starts its schedule at its own instant), median and p99, over all frames
  and over the first frame of each burst of frames sharing a schedule time;
- throughput: offline re-run (frames per second), and playback as fast as possible against
  `can.player --ignore-timestamps` on the same file and bus.
Targets (issue 7): timing median < 200 us and no worse than can.player; fast playback >= 2x can.player.
"""
from __future__ import annotations

import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from hil_sim import scenario
from hil_sim.loop import firmware_config
from hil_sim.run import run_scenario
from host_tools.replay import read_log, schedule
from hil_sim.rerun import rerun
from joint_firmware.core import Firmware


def receive(channel: str, n: int, out: list, ready: threading.Event) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    ready.set()
    deadline = time.monotonic() + 120
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(0.2)
        if m is not None:
            out.append(time.monotonic())
    bus.shutdown()


def timed(play, n: int, channel: str) -> list[float]:
    got: list[float] = []
    ready = threading.Event()
    th = threading.Thread(target=receive, args=(channel, n, got, ready), daemon=True)
    th.start()
    ready.wait(5)
    play()
    th.join(120)
    return got


def errors(arrivals: list[float], offsets: list[float], first_of_burst: bool = False) -> tuple[float, float]:
    """|arrival - schedule| after the constant offset; optionally only the first frame of each burst
    (frames sharing a schedule time: at 1 kHz about ten do, and each later one waits for the ones before)."""
    k = min(len(arrivals), len(offsets))
    raw = [a - o for a, o in zip(arrivals[:k], offsets[:k])]
    base = min(raw)  # the schedule's zero is each player's own start: take the best-case delivery as zero
    idx = [i for i in range(k) if not first_of_burst or i == 0 or offsets[i] != offsets[i - 1]]
    err = sorted(abs(raw[i] - base) for i in idx)
    return statistics.median(err) * 1e6, err[int(0.99 * len(err))] * 1e6


def run_player(path: Path, channel: str, extra: list[str]) -> None:
    from can import player
    argv = sys.argv
    sys.argv = ["can.player", "-i", "virtual", "-c", channel, *extra, str(path)]
    try:
        player.main()
    finally:
        sys.argv = argv


def run_ours(path: Path, channel: str, extra: list[str]) -> None:
    from host_tools.cli import main
    main(["-i", "virtual", "-c", channel, "replay", str(path), *extra])


def main() -> None:
    print(f"machine: {platform.machine()} python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.mcap"
        sc = scenario.load("hand_impact", {"duration_s": "2.0"})
        run_scenario(sc, out=path)
        frames = read_log(path).frames
        offsets = schedule(frames)
        n = len(frames)
        print(f"log: {n} frames over {frames[-1].timestamp - frames[0].timestamp:.2f} s")
        for name, fn in (("jointctl replay", run_ours), ("can.player", run_player)):
            ch = f"bench-{time.monotonic_ns()}"
            arr = timed(lambda: fn(path, ch, []), n, ch)
            med, p99 = errors(arr, offsets)
            fmed, fp99 = errors(arr, offsets, first_of_burst=True)
            print(f"1x timing  {name:<16} received {len(arr)}/{n}  all frames: median {med:7.1f} us p99 "
                  f"{p99:7.1f} us; first of each burst: median {fmed:7.1f} us p99 {fp99:7.1f} us")
        rates = {}
        for name, fn, extra in (("jointctl replay", run_ours, ["--fast"]),
                                ("can.player", run_player, ["--ignore-timestamps"])):
            ch = f"bench-{time.monotonic_ns()}"
            t0 = time.monotonic()
            arr = timed(lambda: fn(path, ch, extra), n, ch)
            rates[name] = len(arr) / (time.monotonic() - t0)
            print(f"fast       {name:<16} {rates[name]:10.0f} frames/s")
        print(f"fast playback ratio jointctl/can.player: {rates['jointctl replay'] / rates['can.player']:.2f}")
        # as jointctl replay --offline does: a run on the timed bus is re-run at its sensor deadline
        deadline = Firmware(firmware_config(sc)).pv["sensor_deadline_us"] * 1e-6 if sc.bus.model == "timed" else None
        t0 = time.perf_counter()
        rep = rerun(frames, lambda: Firmware(firmware_config(sc)), deadline_s=deadline)
        dt = time.perf_counter() - t0
        print(f"offline re-run: {rep['frames_read'] / dt:.0f} frames/s ({rep['ticks']} ticks, identical "
              f"{rep['identical']})")


if __name__ == "__main__":
    main()
