"""Runtime adapter: binds the pure firmware core to a python-can bus and a monotonic clock.

This is the only firmware module that reads a clock or touches a bus. Each
cycle k, on an absolute schedule t_k = t_0 + k dt (no drift accumulates):
  take what arrived since the last deadline -> send SYNC(k) -> collect frames
  until t_k + sensor_deadline -> step(rx, k, late) -> send its frames -> sleep
  until t_{k+1}  (sensor_deadline: the firmware's parameter sensor_deadline_us,
  read each cycle; the core refuses a value the cycle cannot hold).
A cycle that starts more than one period late (the process was descheduled, a
stall) does not run the missed cycles back to back with empty receive windows:
the schedule skips to the current cycle and counts the skipped ones
(`missed_cycles`), as a controller with a watchdog-driven scheduler does; the
joint modules saw no SYNC in between, so no frame of theirs was lost.
A sensor frame that arrives after its cycle's deadline, before the next SYNC,
is late, as in the lockstep loop: the core E2E-checks it (its alive counter
stays in step) but does not use its data, so that joint is missing for a
cycle. Other frames that arrive then (host requests) count for the next
cycle. On stop
(SIGINT/SIGTERM or `stop()`), it sends one last set of disabled, braked
commands before closing the bus.

    python -m joint_firmware -i virtual -c hil --robot lwr7
    python -m joint_firmware -i socketcan -c vcan0 --fd
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import can

from . import protocol
from .config import FirmwareConfig
from .core import Firmware

_SENSOR_IDS = protocol.sensor_ids()


class Runtime:
    def __init__(self, firmware: Firmware, bus: can.BusABC, sensor_deadline_s: float | None = None):
        self.fw = firmware
        self.bus = bus
        self.dt = firmware.dt
        self._fixed_deadline_s = sensor_deadline_s  # None: the firmware's parameter, each cycle
        self._stop = threading.Event()
        self.k = 0
        self.cycles_run = 0
        self.missed_cycles = 0  # cycles skipped after a stall
        self.late_ticks = 0
        self.late_frames = 0  # sensor frames that missed their cycle's deadline
        self.max_lateness_s = 0.0

    def stop(self) -> None:
        self._stop.set()

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError:
            pass  # a full queue or a bus-off: the frame is lost, as on a real bus; E2E on the far side sees it

    @property
    def deadline(self) -> float:
        """The receive window's length after the cycle start, s."""
        if self._fixed_deadline_s is not None:
            return self._fixed_deadline_s
        return self.fw.pv["sensor_deadline_us"] * 1e-6

    def run(self, ticks: int | None = None) -> None:
        """Cycles until stop() or `ticks` cycles of the schedule have passed; the joints are left disabled
        and braked however it ends (an exception in a cycle included)."""
        t0 = time.monotonic()
        try:
            while not self._stop.is_set() and (ticks is None or self.k < ticks):
                t_k = t0 + self.k * self.dt
                now = time.monotonic()
                if now < t_k:
                    time.sleep(t_k - now)
                else:
                    behind = int((now - t_k) / self.dt)
                    if behind >= 1:
                        # a stall: skip to the cycle the clock is in, count what was skipped
                        self.missed_cycles += behind
                        self.k += behind
                        t_k += behind * self.dt
                        if ticks is not None and self.k >= ticks:
                            break
                    lateness = now - t_k
                    self.max_lateness_s = max(self.max_lateness_s, lateness)
                    if lateness > 0.5 * self.dt:
                        self.late_ticks += 1
                self.cycle(self.k, t_k)
                self.cycles_run += 1
                self.k += 1
        finally:
            self._shutdown()

    def cycle(self, k: int, t_k: float) -> None:
        """One cycle at wall time t_k (monotonic): SYNC, the receive window, the core's step."""
        rx, late = [], []
        while True:  # what came after the last deadline: of the previous cycle, or not bound to one
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                break
            (late if msg.arbitration_id in _SENSOR_IDS and not msg.is_extended_id else rx).append(msg)
        self.late_frames += len(late)
        self._send(self.fw.sync(k))
        until = t_k + self.deadline
        while True:
            remaining = until - time.monotonic()
            if remaining <= 0:
                break
            msg = self.bus.recv(timeout=remaining)
            if msg is not None:
                rx.append(msg)
        for msg in self.fw.step(rx, k, late):
            self._send(msg)

    def _shutdown(self) -> None:
        # leave the joints disabled and braked whatever state the core was in
        for msg in self.fw.shutdown_frames():
            self._send(msg)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m joint_firmware",
                                 description="Run the firmware core on a python-can bus against real or emulated "
                                             "joint electronics.")
    ap.add_argument("-i", "--interface", default=None, help="python-can interface (virtual, socketcan, remote, ...)")
    ap.add_argument("-c", "--channel", default=None, help="python-can channel (e.g. vcan0, or ws://127.0.0.1:54701/)")
    ap.add_argument("-b", "--bitrate", type=int, default=None)
    ap.add_argument("--fd", action="store_true", help="CAN FD: one JOINT_CMD_FD frame for all joints (up to 7)")
    ap.add_argument("--robot", default="lwr7", help="built-in arm description (lwr7, sea1) or a robot .toml file")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--set", action="append", default=[], metavar="PARAM=VALUE", help="firmware parameter override")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from arm_description import ConfigError, builtin_robots, load_builtin, load_robot_file
    try:
        robot = load_builtin(args.robot) if args.robot in builtin_robots() else load_robot_file(args.robot)
        overrides = {}
        for item in args.set:
            key, sep, value = item.partition("=")
            if not sep:
                raise ConfigError("--set", item, None, "PARAM=VALUE")
            overrides[key] = float(value)
        cfg = FirmwareConfig.from_description(robot, dt_s=1.0 / args.rate_hz,
                                              command_frames="fd" if args.fd else "classic", param_values=overrides)
        from arm_description import jit
        from .warmup import warm_firmware
        jit.ensure_compiled(warm_firmware)  # before the first paced cycle
        fw = Firmware(cfg)
    except (ConfigError, ValueError, KeyError) as e:
        print(f"joint_firmware: {e}", file=sys.stderr)
        return 2
    kw = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate))
          if v is not None}
    if args.fd:
        kw["fd"] = True
    try:
        bus = can.Bus(**kw)
    except Exception as e:  # python-can raises many kinds (CanInterfaceNotImplementedError, OSError, ...)
        print(f"joint_firmware: cannot open the bus {kw or '(python-can defaults)'}: {e}", file=sys.stderr)
        return 3
    rt = Runtime(fw, bus)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: rt.stop())
    ticks = None if args.duration is None else int(args.duration * args.rate_hz)
    print(f"joint_firmware: {cfg.n} joints at {args.rate_hz:g} Hz on {kw or 'python-can defaults'}; "
          f"protocol v{protocol.PROTOCOL_VERSION}", file=sys.stderr)
    try:
        rt.run(ticks)
    finally:
        bus.shutdown()
    print(f"joint_firmware: stopped after {rt.k} ticks, {rt.cycles_run} run, {rt.missed_cycles} skipped after "
          f"stalls, {rt.late_ticks} late (max lateness "
          f"{rt.max_lateness_s * 1e6:.0f} us), {rt.late_frames} sensor frames after their deadline",
          file=sys.stderr)
    return 0
