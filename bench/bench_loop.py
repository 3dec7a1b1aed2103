"""Real-time factor of `hil-sim run` (lockstep) and tick timing of `hil-sim serve` at 1 kHz.

Run: .venv/bin/python bench/bench_loop.py [--serve-seconds 60] [--rounds 3]
- lockstep: simulated seconds per wall second of the whole loop (plant, electronics, firmware, bus,
  run collector), for the 1-DoF and 7-DoF shipped impact scenarios, without and with the MCAP
  recording; best of interleaved rounds; and on the ideal bus (sea_impact, chest_impact) the loop's
  message path, row path and row path in one call against each other;
- serve: `hil-sim serve` in a subprocess (python-can-remote server included) for --serve-seconds of wall
  time at 1x, once alone and once with `python -m can.logger -i remote` attached as a client writing an
  ASC log, and once with the Foxglove live view on (--foxglove) and a WebSocket viewer (Python, on this
  machine) subscribed to the topics of the shipped layout, and once recording; then the hand_impact cases
  again with the loop under `--rt-priority 50` (SCHED_FIFO; this bench runs as root here, a user needs
  CAP_SYS_NICE or an rtprio limit): its own statistics, median and p99 lateness of tick starts against
  the schedule, overruns.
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


def ideal_path_rtf(name: str, rows: bool, one_call: bool) -> float:
    """The real-time factor of an ideal-bus scenario, unrecorded, on the loop's message path (rows False),
    its row path, or the row path with the quiet tick in one call (lockstep.ideal_tick)."""
    from hil_sim import run as run_mod
    from hil_sim.loop import Loop

    class Chosen(Loop):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.ideal_rows, self.one_call = self.ideal_rows and rows, one_call

    sc = scenario.load(name)
    run_mod.Loop = Chosen
    try:
        t0 = time.perf_counter()
        run_mod.run_scenario(sc)
        return sc.duration_s / (time.perf_counter() - t0)
    finally:
        run_mod.Loop = Loop


def rtf(name: str, record: bool) -> float:
    sc = scenario.load(name)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_scenario(sc, Path(d) / "x.mcap" if record else None)
        return sc.duration_s / (time.perf_counter() - t0)


RT_PRIORITY = 50  # serve --rt-priority: the loop under SCHED_FIFO (the machine's other processes off its core)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


VIEWER = """
import json, sys, time
from websockets.sync.client import connect
count, subscribed = 0, 0
TOPICS = set(json.loads(sys.argv[3]))
start = time.time()
deadline = start + float(sys.argv[2])
while True:  # the server may still be starting (a throttled guest: imports, kernels, the recorder process)
    try:
        ws = connect(sys.argv[1], subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=30,
                     max_size=None)
        break
    except ConnectionRefusedError:
        if time.time() > start + 60:
            raise
        time.sleep(0.2)
with ws:
    while time.time() < deadline:
        try:
            msg = ws.recv(timeout=1.0)
        except TimeoutError:
            continue
        except Exception:
            break  # the server stopped
        if isinstance(msg, str):
            doc = json.loads(msg)
            if doc.get("op") == "advertise":  # what Foxglove with the shipped layout subscribes to
                chans = [ch for ch in doc["channels"] if ch["topic"] in TOPICS]
                subs = [{"id": subscribed + i + 1, "channelId": ch["id"]} for i, ch in enumerate(chans)]
                subscribed += len(subs)
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        elif msg[0] == 1:
            count += 1
print(json.dumps({"channels": subscribed, "messages": count}))
"""


def layout_topics() -> list[str]:
    """The topics the shipped Foxglove layout shows (docs/foxglove_layout.json)."""
    import re
    text = (Path(__file__).resolve().parent.parent / "docs" / "foxglove_layout.json").read_text()
    return sorted(set(re.findall(r'"(/[a-z_/]+)', text)) | {"/tf"})  # the 3D panel follows /tf by itself


def serve(name: str, seconds: float, logger: bool, viewer: bool = False, record: bool = False,
          rt_priority: int | None = None) -> dict:
    port, ws_port = free_port(), free_port()
    cmd = [sys.executable, "-m", "hil_sim.cli", "serve", name, "--port", str(port), "--json", "--duration", str(seconds)]
    if rt_priority is not None:
        cmd += ["--rt-priority", str(rt_priority)]
    if viewer:
        cmd += ["--foxglove", str(ws_port)]
    log = view = None
    with tempfile.TemporaryDirectory() as d:
        if record:
            cmd += ["--out", str(Path(d) / "serve.mcap")]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        head = ""
        if logger or viewer:  # serve says where it serves once its servers are up: the clients start then
            while not head.endswith("\n") or " Hz x" not in head.splitlines()[-1]:
                line = p.stderr.readline()
                if not line:
                    break  # it ended: its error is reported below
                head += line
        if logger:
            log = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "remote", "-c",
                                    f"ws://127.0.0.1:{port}/", "-f", str(Path(d) / "x.asc")],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if viewer:
            view = subprocess.Popen([sys.executable, "-c", VIEWER, f"ws://127.0.0.1:{ws_port}", str(seconds + 60),
                                     json.dumps(layout_topics())],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = p.communicate(timeout=seconds * 3 + 120)
        err = head + err
        if log is not None:
            log.send_signal(signal.SIGINT)
            log.wait(30)
        seen = None
        if view is not None:
            vout, verr = view.communicate(timeout=120)
            seen = json.loads(vout) if view.returncode == 0 and vout.strip() else {"error": verr.strip()[-300:]}
    if p.returncode == 4 and rt_priority is not None:
        return {"refused": err.strip()[-300:]}  # no real-time priority for this user: said on the page
    if p.returncode != 0:
        raise SystemExit(f"serve failed: {err.strip()[-500:]}")
    st = json.loads(out)
    st["viewer"] = seen
    return st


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
    paths = {"messages": (False, False), "rows": (True, False), "rows, one call": (True, True)}
    ideal: dict[tuple[str, str], float] = {}
    for _ in range(args.rounds):
        for name in ("sea_impact", "chest_impact"):
            for label, (rows, one) in paths.items():
                ideal[(name, label)] = max(ideal.get((name, label), 0.0), ideal_path_rtf(name, rows, one))
    print(f"\nthe ideal bus's paths (unrecorded; the loop's default is rows, one call), best of {args.rounds} "
          f"interleaved rounds")
    print(f"{'scenario':<14} {'path':<16} {'real-time factor':>16} {'us per tick':>12} {'x messages':>11}")
    for (name, label), f in ideal.items():
        print(f"{name:<14} {label:<16} {f:16.2f} {1000.0 / f:12.0f} {f / ideal[(name, 'messages')]:11.2f}")
    cases = [(name, logger, viewer, record, rt) for rt in (None, RT_PRIORITY) for name, logger, viewer, record in (
        ("sea_impact", False, False, False), ("hand_impact", False, False, False), ("hand_impact", True, False, False),
        ("hand_impact", False, False, True), ("hand_impact", False, True, False)) if not (rt and name == "sea_impact")]
    for name, logger, viewer, record, rt in cases:
        st = serve(name, args.serve_seconds, logger, viewer, record, rt)
        if "refused" in st:
            print(f"serve {name} --rt-priority {rt}: refused by the kernel here: {st['refused']}")
            continue
        client = "with can.logger attached" if logger else "no client"
        if record:
            client = "recording (--out; the recorder process the live view also runs in), no client"
        if viewer:
            v = st["viewer"]
            client = (f"live view on (--foxglove), a WebSocket viewer subscribed to the layout's {v['channels']} topics "
                      f"received {v['messages']} messages" if "messages" in v else f"live view on, viewer FAILED: {v}")
        if rt:
            client += f", loop under --rt-priority {rt} ({st['scheduler']}; sleeps between ticks)"
        print(f"serve {name} 1 kHz x1 for {args.serve_seconds:g} s, {client}: lateness median "
              f"{st['lateness_us']['median']:.0f} us, p99 {st['lateness_us']['p99']:.0f} us, overruns "
              f"{st['overruns']} of {st['ticks']}, tick work median {st['tick_work_us']['median']:.0f} us")
        if not (viewer or record or rt):
            work = st["tick_work_us"]["median"]
    fl = floor(work, args.serve_seconds)
    print(f"serve floor: the same pacing around a constant {work:.0f} us spin per tick for {args.serve_seconds:g} s "
          f"(no simulation, no client): lateness p99 {fl['p99_us']:.0f} us, overruns {fl['overruns']} of {fl['ticks']}")


if __name__ == "__main__":
    main()
