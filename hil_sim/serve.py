"""`hil-sim serve`: the lockstep loop paced to the wall clock, its bus open to other processes.

Every frame of the loop is mirrored onto a shared python-can bus, and every
frame another process sends there (jointctl, candump-like loggers, a real
host) enters the loop as if it came from the host node. The shared bus is:
- by default, a python-can-remote server on 127.0.0.1:54701 in front of a
  virtual channel, both in a child process that the loop hands each tick's
  frames to (`ServerProcess`); the server fixes interface and channel, so a
  client's bus request cannot make it open anything else (python-can-remote's
  own server would take any key the server did not set from the client);
- or any python-can interface the user names (`-i socketcan -c vcan0`).

Pacing: an absolute schedule t_k = t_0 + k dt / realtime_factor (no drift);
coarse sleep until 300 us before the tick, then a short spin. Reported: tick
work time, lateness of each tick start, and overruns (ticks whose work ended
after the next tick's start).
"""
from __future__ import annotations

import gc
import json
import math
import logging
import multiprocessing
import os
import queue
import signal
import struct
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
from can_remote import protocol as remote_wire

from .canbus import EF_BRS, EF_ERROR, EF_ESI, EF_EXT, EF_FD, EF_REMOTE, LG_COLS
from .errors import ConfigError
from .loop import Loop
from .recorder import McapRecorder, RecorderProcess, parse_live_address
from .scene3d import Scene3D

SLEEP_MARGIN_S = 300e-6  # --low-cpu: sleep until this long before a tick, then spin
YIELD_ABOVE_S = 200e-6  # busy wait: yield the GIL (sleep(0)) until this close to the tick, then pure spin
GIL_SWITCH_S = 100e-6  # the interpreter's thread switch interval while serving (see cmd_serve)
log = logging.getLogger("hil_sim.serve")


CLIENT_BACKLOG_BATCHES = 2000  # a client's unsent ticks (2 s at 1 kHz) before its frames are dropped


def make_locked_server(host: str, port: int, interface: str, channel: str,
                       backlog_batches: int = CLIENT_BACKLOG_BATCHES):
    """A python-can-remote server whose bus is exactly (interface, channel), whatever a client asks.
    The loop's frames reach each client through `broadcast`; a client that stops reading has at most
    backlog_batches of them waiting, the rest dropped and counted (server.client_dropped)."""
    from can_remote import server as rs
    from can_remote.protocol import RemoteProtocolBase

    locked = {"interface": interface, "channel": channel}

    class LockedProtocol(rs.RemoteServerProtocol):
        def __init__(self, config, websocket):  # noqa: D401 - mirrors the parent, minus the client's config
            RemoteProtocolBase.__init__(self, websocket)
            event = self.recv()
            if not event or event.get("type") != "bus_request":
                raise rs.RemoteServerError("Client did not send a bus request")
            asked = event["payload"].get("config", {})
            ignored = {k: v for k, v in asked.items() if k not in ("bitrate", "data_bitrate", "fd", "receive_own_messages")}
            if ignored:
                log.info("ignoring client bus settings %r: this server serves %r only", ignored, locked)
            self.config = dict(locked)
            self.bus = can.Bus(**self.config)
            self.send_bus_response(self.bus.channel_info)
            self.running = True
            self._send_tasks = {}
            self._send_thread = threading.Thread(target=self._send_to_client, daemon=True)
            # the loop's frames come as one batch a tick (post), not through the virtual channel
            self._batches: queue.SimpleQueue = queue.SimpleQueue()
            self._batch_thread = threading.Thread(target=self._send_batches, daemon=True)
            self._behind = False  # said once that it fell behind

        def post(self, frames: list[tuple], wire: bytes) -> int:
            """A tick's frames for this client: as wire_frames' tuples and, encoded, the binary
            protocol's WebSocket frames of them all (sent in one write). Returns how many it dropped:
            all of them while backlog_batches wait unsent (a client that stopped reading would
            otherwise hold the server's memory without bound)."""
            if not self.running:
                return 0
            if self._batches.qsize() >= backlog_batches:
                if not self._behind:
                    self._behind = True
                    print(f"hil-sim serve: a client fell {backlog_batches} ticks behind; its frames are dropped "
                          "until it reads again", file=sys.stderr, flush=True)
                return len(frames)
            self._behind = False
            self._batches.put((frames, wire))
            return 0

        def _send_batches(self):
            ws = self._ws
            try:
                while self.running:
                    try:
                        frames, wire = self._batches.get(timeout=0.5)
                    except queue.Empty:
                        continue
                    if self._use_binary:
                        with ws._send_lock:  # as WebSocket.send_frame writes a frame: whole frames only
                            if ws.closed:
                                break
                            ws.socket.sendall(wire)
                    else:  # a can.json.v1 client: the library's own encoding, frame by frame
                        for m in frames:
                            self.send_msg(wire_message(m, time.time()))
            except OSError as exc:
                log.info("client gone: %s", exc)
            finally:
                self.running = False

        def _send_to_client(self):
            # the parent's loop dies with a traceback when a client goes away; end quietly instead
            try:
                while self.running:
                    msg = self.bus.recv(0.5)
                    if msg is not None:
                        self.send_msg(msg)
            except OSError as exc:
                log.info("client gone: %s", exc)
            finally:
                self.running = False
                self.bus.shutdown()

        def run(self):
            self._send_thread.start()
            self._batch_thread.start()
            try:
                self._receive_from_client()
            except Exception as exc:  # noqa: BLE001 - a broken client connection, whatever its form
                log.info("client connection ended: %s", exc)
            finally:
                self.running = False
                for th in (self._send_thread, self._batch_thread):
                    if th.is_alive():
                        th.join(3)

    class LockedHandler(rs.ClientRequestHandler):
        def log_message(self, fmt, *args):  # keep the terminal for the loop's own reports
            log.debug(fmt, *args)

        def start_websocket(self):
            from can_remote.websocket import WebSocket, get_accept_key
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            protocols = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
            proto = "can.binary+json.v1" if "can.binary+json.v1" in protocols else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", proto)
            self.end_headers()
            websocket = WebSocket(None, proto, sock=self.request)
            try:
                protocol = LockedProtocol(self.server.config, websocket)
            except Exception as exc:  # a client that does not speak the protocol: drop it, keep serving
                log.info("client refused: %s", exc)
                return
            self.server.clients.append(protocol)
            try:
                protocol.run()
            finally:
                self.server.clients.remove(protocol)

    class LockedServer(rs.RemoteServer):
        def __init__(self):
            import http.server
            self.config = dict(locked)
            self.clients = []
            self.client_dropped = 0  # the loop's frames dropped for clients that did not read them
            http.server.HTTPServer.__init__(self, (host, port), LockedHandler)

        def handle_error(self, request, client_address):
            log.info("connection from %s ended with an error", client_address)

        def broadcast(self, frames: list[tuple]) -> None:
            """The loop's frames of a tick (wire_frames' tuples) to every client, stamped now (as the
            virtual channel stamps what is sent on it), encoded once for all binary-protocol clients."""
            clients = list(self.clients)
            if frames and clients:
                wire = wire_frames(frames, time.time())
                for c in clients:
                    self.client_dropped += c.post(frames, wire)

    return LockedServer()


# python-can-remote's binary protocol (can.binary+json.v1), in its own constants, as its
# RemoteProtocolBase.send_msg writes a message: the message type, then BINARY_MSG_STRUCT (timestamp, ID,
# DLC, flags) and the data; one unmasked binary WebSocket frame each (a server's frames are not masked),
# short enough for a one-byte length
_WIRE_HEAD = struct.Struct(">BBB" + remote_wire.BINARY_MSG_STRUCT.format.lstrip(">"))
_WIRE_FLAGS = ((EF_EXT, remote_wire.IS_EXTENDED_ID), (EF_REMOTE, remote_wire.IS_REMOTE_FRAME),
               (EF_FD, remote_wire.IS_FD), (EF_BRS, remote_wire.IS_BRS), (EF_ESI, remote_wire.IS_ESI))
_WS_BINARY_FINAL = 0x82  # FIN and the binary opcode
_WIRE_LEN0 = 1 + remote_wire.BINARY_MSG_STRUCT.size  # a message's length before its data


def row_frames(count: int, lgi: np.ndarray, lgd: np.ndarray, skip_sender: int) -> list[tuple]:
    """A row-tap batch as (ID, bus-log flags, DLC, data) tuples: its error frames (statistics of the
    timing model, not frames) and what came from sender skip_sender (the shared bus itself) left out."""
    return [(fid, flags, dlc, lgd[k, :n].tobytes())
            for k, (fid, flags, dlc, n, sender) in enumerate(lgi[:count].tolist())
            if not flags & EF_ERROR and sender != skip_sender]


def message_frame(fid: int, ext: bool, fd: bool, brs: bool, remote: bool, dlc: int, data: bytes) -> tuple:
    """A python-can message's fields as row_frames' tuple."""
    flags = (EF_EXT if ext else 0) | (EF_FD if fd else 0) | (EF_BRS if brs else 0) | (EF_REMOTE if remote else 0)
    return fid, flags, dlc, data


def wire_frames(frames: list[tuple], t_s: float) -> bytes:
    """row_frames' tuples as the WebSocket frames python-can-remote's binary protocol sends, stamped t_s."""
    out = bytearray()
    for fid, flags, dlc, data in frames:
        wf = 0
        for ef, bit in _WIRE_FLAGS:
            if flags & ef:
                wf |= bit
        out += _WIRE_HEAD.pack(_WS_BINARY_FINAL, _WIRE_LEN0 + len(data), remote_wire.BINARY_MESSAGE_TYPE, t_s, fid,
                               dlc, wf)
        out += data
    return bytes(out)


def wire_message(frame: tuple, t_s: float) -> can.Message:
    """row_frames' tuple as a python-can message stamped t_s (a can.json.v1 client's frames)."""
    fid, flags, dlc, data = frame
    return can.Message(timestamp=t_s, arbitration_id=fid, is_extended_id=bool(flags & EF_EXT),
                       is_remote_frame=bool(flags & EF_REMOTE), is_fd=bool(flags & EF_FD),
                       bitrate_switch=bool(flags & EF_BRS), error_state_indicator=bool(flags & EF_ESI), dlc=dlc,
                       data=data)


class Durations:
    """Streaming distribution of durations: 1 us bins up to max_s, a count above, the exact maximum.

    Fixed memory however long serve runs (a list of every tick's figure grew by about 117 bytes per
    tick); percentiles to the bin's 1 us."""

    def __init__(self, max_s: float = 0.1):
        self.bins = [0] * (int(max_s * 1e6) + 1)
        self.above = 0
        self.count = 0
        self.max_s = 0.0

    def add(self, x_s: float) -> None:
        self.count += 1
        if x_s > self.max_s:
            self.max_s = x_s
        i = int(x_s * 1e6) if x_s > 0.0 else 0
        if i < len(self.bins):
            self.bins[i] += 1
        else:
            self.above += 1

    def percentile_us(self, p: float) -> float:
        """The p-quantile (0..1) in us: the lower edge of the bin it falls in (the maximum if above)."""
        if not self.count:
            return 0.0
        rank = min(self.count - 1, int(p * self.count))
        seen = 0
        for i, c in enumerate(self.bins):
            seen += c
            if seen > rank:
                return float(i)
        return self.max_s * 1e6


class SharedBus:
    """The loop's window onto a python-can bus: publish every loop frame, collect outside frames."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.sent = 0
        self.received = 0
        self.dropped = 0

    def publish(self, msg: can.Message, sender: str) -> None:
        if sender == "external":
            return  # it came from there
        if msg.is_error_frame:
            return  # the timing model's error frames are statistics here, not frames for other processes
        out = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, data=msg.data,
                          is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, is_remote_frame=msg.is_remote_frame)
        try:
            self.bus.send(out)
            self.sent += 1
        except can.CanError:
            self.dropped += 1

    def poll(self) -> list[can.Message]:
        out = []
        while True:
            m = self.bus.recv(timeout=0.0)
            if m is None:
                return out
            out.append(m)
            self.received += 1


class ServerProcess:
    """The python-can-remote server in a child process: the loop's window onto it, as SharedBus.

    A client that reads every frame (a logger) costs the server about as much Python per frame as the
    loop spends on it; in the loop's process that competes for the GIL with the ticks (with
    `can.logger -i remote` attached, 28,190 of 30,000 ticks overran before this). Here the loop hands
    each tick's frames to the child in one batch over a pipe; the child writes them to each client's
    connection in one write (LockedServer.broadcast), and sends what clients send, which they put on its
    virtual channel, back the same way. The child ignores
    SIGINT/SIGTERM (the parent stops it) and ends when the pipe does (also if the parent is killed)."""

    def __init__(self, host: str, port: int):
        ctx = multiprocessing.get_context("fork")  # no re-import; the caller forks before it has threads
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_server_child, name="hil-sim server", daemon=True,
                                 args=(child, self._conn, host, port, f"hil-sim-{os.getpid()}"))
        self._proc.start()
        child.close()
        self.sent = self.received = self.dropped = 0
        self.client_dropped = 0  # frames the server dropped for a client that stopped reading (at close)
        self._batch: list[tuple] = []
        # row-tap batches: (count, rows bytes, payloads bytes, sender to skip); no times: a client's frames
        # are stamped as they go out, as the virtual channel stamps them
        self._rows: list[tuple] = []
        try:
            status = self._conn.recv()
        except EOFError:
            status = ("error", f"the server process ended at start (exit code {self._proc.exitcode})")
        if status[0] != "ready":
            self._proc.join(5)
            raise OSError(status[1])
        self.port = status[1]

    def publish(self, msg: can.Message, sender: str) -> None:
        if sender == "external" or msg.is_error_frame:
            return  # it came from there / the timing model's error frames are statistics, not frames
        self._batch.append((msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                            msg.is_remote_frame, msg.dlc, bytes(msg.data)))

    def frame_rows(self, count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray, skip_sender: int) -> None:
        """A bus's row-tap batch (add_row_tap), as its arrays' bytes: the child drops the error
        frames and what came from the shared bus (sender index skip_sender), and counts what it puts on
        the shared bus (`sent`, final after close); no python-can message and no filtering here."""
        self._rows.append((count, lgi[:count].tobytes(), lgd[:count].tobytes(), skip_sender))

    def flush(self) -> None:
        if self._batch or self._rows:
            try:
                self._conn.send((self._batch, self._rows))
                self.sent += len(self._batch)
            except (BrokenPipeError, ConnectionResetError):
                self.dropped += len(self._batch) + sum(r[0] for r in self._rows)
            self._batch, self._rows = [], []

    def poll(self) -> list[can.Message]:
        out = []
        try:
            while self._conn.poll():
                for fid, ext, fd, brs, remote, dlc, data in self._conn.recv():
                    out.append(can.Message(arbitration_id=fid, is_extended_id=ext, is_fd=fd, bitrate_switch=brs,
                                           is_remote_frame=remote, dlc=dlc, data=data))
        except (EOFError, OSError):
            pass  # the server process is gone: no more outside frames
        self.received += len(out)
        return out

    def close(self) -> None:
        try:
            self._conn.send(None)
            # the child's last word: how many row-tap frames it put on the shared bus
            while self._conn.poll(5):
                got = self._conn.recv()
                if isinstance(got, tuple) and got[0] == "closed":
                    self.sent += got[1]
                    self.client_dropped = got[2]
                    break
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            pass
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2)
        self._conn.close()


def _server_child(conn, parent_end, host: str, port: int, channel: str) -> None:
    parent_end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        server = make_locked_server(host, port, "virtual", channel)
    except (OSError, OverflowError) as e:
        conn.send(("error", f"cannot listen on {host}:{port}: {getattr(e, 'strerror', None) or e}"))
        return
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True).start()
    bus = can.Bus(interface="virtual", channel=channel)
    conn.send(("ready", server.server_port))
    rows_sent = 0
    try:
        while True:
            if conn.poll(0.0005):
                batch = conn.recv()
                if batch is None:
                    conn.send(("closed", rows_sent, server.client_dropped))
                    break
                messages, row_batches = batch
                frames = [message_frame(*m) for m in messages]
                for count, lgi, lgd, skip in row_batches:
                    got = row_frames(count, np.frombuffer(lgi, dtype=np.int64).reshape(count, LG_COLS),
                                     np.frombuffer(lgd, dtype=np.uint8).reshape(count, 64), skip)
                    frames += got
                    rows_sent += len(got)
                # straight to the clients' connections: through the virtual channel a frame cost the
                # server a copy per client, a queue and a thread switch, then a write of its own
                server.broadcast(frames)
            back = []
            while True:
                m = bus.recv(timeout=0.0)
                if m is None:
                    break
                back.append((m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, m.is_remote_frame,
                             m.dlc, bytes(m.data)))
            if back:
                conn.send(back)
    except (EOFError, OSError):
        pass  # the loop's process is gone
    finally:
        server.shutdown()
        server.server_close()
        bus.shutdown()


def wait_until(deadline: float, low_cpu: bool) -> float:
    """Wait for a tick's deadline (time.monotonic) and return the time it starts.

    Between ticks the core stays busy by default: a core that sleeps goes cold on this kind of VM and the
    next tick's work doubles (sea_impact: median 754 against 414 us). sleep(0) still lets the
    python-can-remote server thread take the GIL; the last 200 us spin. low_cpu: sleep until
    SLEEP_MARGIN_S before the deadline first."""
    if low_cpu:
        ahead = deadline - time.monotonic() - SLEEP_MARGIN_S
        if ahead > 0.0:
            time.sleep(ahead)
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return time.monotonic()
        if remaining > YIELD_ABOVE_S:
            time.sleep(0)


def realtime_priority(priority: int | None) -> None:
    """The calling thread under SCHED_FIFO at `priority` (None: back to SCHED_OTHER), children forked
    after it reset to SCHED_OTHER. An OSError that says what the kernel refused and what would allow it."""
    if not hasattr(os, "sched_setscheduler"):
        raise OSError("--rt-priority needs Linux's SCHED_FIFO (os.sched_setscheduler): not on this platform")
    if priority is None:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as e:
        import resource
        soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        limit = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
        raise OSError(f"--rt-priority {priority}: the kernel refused SCHED_FIFO priority {priority} ({e.strerror}); "
                      f"run as root, or give this user real-time priority: CAP_SYS_NICE, or an rtprio limit of at "
                      f"least {priority} in /etc/security/limits.conf (this process's limit, ulimit -r: {limit})") from None


def scheduler_name() -> str:
    """The calling thread's scheduling policy as the kernel reports it (what the loop ran under)."""
    if not hasattr(os, "sched_getscheduler"):
        return "unknown"
    policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}
    name = names.get(policy, str(policy))
    prio = os.sched_getparam(0).sched_priority
    return f"{name} {prio}" if prio else name


OVERRUN_WARN_FRACTION = 0.01  # a one-second window with more overrunning ticks than this gets a live warning
OVERRUN_WARN_EVERY_S = 10.0  # at most one such warning per this many wall seconds


def overrun_advice(work_median_us: float, rate_hz: float, realtime_factor: float, realtime: bool = False) -> str:
    """What to do about overruns, from the median tick work against the wall period of the factor in use
    (realtime: the loop already runs under --rt-priority)."""
    wall_us = 1e6 / (rate_hz * realtime_factor)
    if work_median_us <= 0.7 * wall_us:
        # the typical tick fits: the overruns are stalls (this machine, other processes), not the loop's work
        return (f"the median tick ({work_median_us:.0f} us) fits the {wall_us:.0f} us wall period at "
                f"x{realtime_factor:g}: the overruns are stalls of the machine or other processes; "
                + ("" if realtime else "--rt-priority 50 keeps other processes off the loop's core (Linux), ")
                + f"--realtime-factor {max(0.01, round(realtime_factor / 2, 2)):g} leaves them more margin")
    fit = max(0.01, round(0.7e6 / (work_median_us * rate_hz), 2))  # median work at 70 % of the wall period
    return (f"median work {work_median_us:.0f} us per {wall_us:.0f} us wall period at x{realtime_factor:g}: "
            f"try --realtime-factor {fit:g}")


def serve(loop: Loop, shared: "SharedBus | ServerProcess", rate_hz: float, realtime_factor: float,
          duration_s: float | None, stop: threading.Event, recorder: McapRecorder | RecorderProcess | None = None,
          low_cpu: bool = False, realtime: bool = False) -> dict:
    dt_wall = 1.0 / rate_hz / realtime_factor
    # either bus hands every tick's frames over as arrays (its row tap): no python-can message per frame
    # in the paced process, for the server process and for the recorder
    rows = hasattr(loop.bus, "add_row_tap")
    if rows and isinstance(shared, ServerProcess):
        external = loop.bus.sender_index("external")  # what clients send enters here
        loop.bus.add_row_tap(lambda count, lgi, lgt, lgd: shared.frame_rows(count, lgi, lgt, lgd, external))
    else:
        loop.bus.add_tap(shared.publish)
    flush = getattr(shared, "flush", None)  # a server process takes each tick's frames in one batch
    handover = getattr(recorder, "flush", None)  # so does the recorder's process
    if recorder is not None:
        if rows:
            loop.bus.add_row_tap(recorder.frame_rows)
        else:
            loop.bus.add_tap(lambda m, s: recorder.frame(m))
    ticks = None if duration_s is None else int(round(duration_s * rate_hz))
    lateness, work = Durations(), Durations()
    overruns = 0
    t0 = time.monotonic() + 0.01
    # the live warning's window: one wall second (its ticks, its overruns)
    window_t, window_k, window_overruns, last_warning = t0, 0, 0, -math.inf
    k = 0
    while not stop.is_set() and (ticks is None or k < ticks):
        deadline = t0 + k * dt_wall
        start = wait_until(deadline, low_cpu)
        lateness.add(start - deadline)
        for m in shared.poll():
            m.timestamp = loop.t_s
            loop.bus.send("external", m)
        loop.tick()
        if recorder is not None:
            recorder.truth(loop.t_s, loop.plant.tau_ext_Nm, list(loop.plant.truth.values()), loop.plant.q)
            if handover is not None:
                handover()  # this tick's share, not a whole batch in one tick
        if flush is not None:
            flush()
        end = time.monotonic()
        work.add(end - start)
        if end > deadline + dt_wall:
            overruns += 1
        k += 1
        if end - window_t >= 1.0:  # once a wall second: warn while it happens, not only at stop
            late, n = overruns - window_overruns, k - window_k
            if late > OVERRUN_WARN_FRACTION * n and end - last_warning >= OVERRUN_WARN_EVERY_S:
                print(f"hil-sim serve: {late} of the last {n} ticks overran (at t = {k / rate_hz:.1f} s simulated); "
                      f"{overrun_advice(work.percentile_us(0.5), rate_hz, realtime_factor, realtime)}",
                      file=sys.stderr, flush=True)
                last_warning = end
            window_t, window_k, window_overruns = end, k, overruns
    return {"ticks": k, "simulated_s": round(k / rate_hz, 6), "rate_hz": rate_hz, "low_cpu": low_cpu,
            "realtime_factor": realtime_factor, "overruns": overruns,
            "lateness_us": {"median": lateness.percentile_us(0.5), "p99": lateness.percentile_us(0.99),
                            "max": round(lateness.max_s * 1e6, 1)},
            "tick_work_us": {"median": work.percentile_us(0.5), "p99": work.percentile_us(0.99)},
            "frames_to_shared_bus": shared.sent, "frames_from_shared_bus": shared.received,
            "frames_dropped": shared.dropped}


def cmd_serve(args) -> int:
    from . import scenario as scn
    over = scn.parse_set(args.set)
    sc = scn.load(args.scenario, over)
    if args.rate_hz is not None:
        if not 10.0 <= args.rate_hz <= 10000.0:
            raise ConfigError("--rate-hz", "", args.rate_hz, "a rate in [10, 10000] Hz")
        sc.dt_s = 1.0 / args.rate_hz
    if not 0.01 <= args.realtime_factor <= 100.0:
        raise ConfigError("--realtime-factor", "", args.realtime_factor, "a factor in [0.01, 100]")
    if args.no_script:
        sc.commands = []
    if args.rt_priority is not None:
        try:  # asked once here, before anything is built or bound, and given back until the loop starts
            realtime_priority(args.rt_priority)
            realtime_priority(None)
        except OSError as e:
            print(f"hil-sim serve: {e}", file=sys.stderr)
            return 4
    from .warmup import ensure
    ensure()  # before the loop is paced: a compile inside the first ticks would overrun them all
    loop = Loop(sc)
    server = None
    live = None
    if args.foxglove is not None:
        try:
            live = parse_live_address(args.foxglove)
        except ValueError as e:
            raise ConfigError("--foxglove", "", args.foxglove, "[HOST:]PORT, PORT 1 to 65535") from e
    # the recorder's process (the MCAP and the live view) is forked first, before this process has any
    # thread (the server's)
    recorder = None
    if args.out or live:
        try:
            recorder = RecorderProcess(Path(args.out) if args.out else None, sc.robot.n, sc.firmware_params,
                                       scene=Scene3D(sc.robot, sc.obstacles, sc.forces, live=live is not None),
                                       live=live)
        except OSError as e:
            print(f"hil-sim serve: {e}", file=sys.stderr)
            return 4

    def give_up(message: str) -> int:
        print(message, file=sys.stderr)
        if recorder is not None:
            recorder.close()
            if args.out:
                Path(args.out).unlink(missing_ok=True)  # nothing was served: leave no empty recording behind
        return 4

    try:  # until serve's own try/finally takes over: whatever fails here, the recording is closed
        if args.interface:
            kw = {"interface": args.interface}
            if args.channel:
                kw["channel"] = args.channel
            try:
                bus = can.Bus(**kw)
            except Exception as e:  # python-can raises interface-specific errors
                return give_up(f"hil-sim serve: cannot open {kw}: {e}")
            where = f"python-can interface {args.interface} channel {args.channel}"
        else:
            try:
                server = ServerProcess(args.host, args.port)
            except OSError as e:
                return give_up(f"hil-sim serve: {e}")
            where = f"python-can-remote ws://{args.host}:{server.port}/ (clients: -i remote -c ws://{args.host}:{server.port}/)"
    except BaseException:
        if recorder is not None:
            recorder.close()
        raise
    shared = server if server is not None else SharedBus(bus)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rate = 1.0 / sc.dt_s
    print(f"hil-sim serve: {sc.name} at {rate:g} Hz x{args.realtime_factor:g} on {where}; "
          f"{'scripted host commands' if sc.commands else 'no scripted host (external host)'}"
          + (f"; Foxglove live view on ws://{live[0]}:{live[1]}" if live else "")
          + (f"; loop under SCHED_FIFO priority {args.rt_priority}" if args.rt_priority is not None else ""),
          file=sys.stderr, flush=True)
    # the loop holds the GIL for a whole tick; at Python's default 5 ms switch interval the server's
    # thread (frames to and from clients) would wait that long for it
    switch = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_S)
    # everything built so far (models, kernels, codecs) lives as long as the loop: out of the collector's
    # full passes, which would otherwise walk it every few seconds in the middle of a tick
    gc.collect()
    gc.freeze()
    try:
        if args.rt_priority is not None:
            realtime_priority(args.rt_priority)  # the kernel granted it above
        rt = args.rt_priority is not None
        stats = serve(loop, shared, rate, args.realtime_factor, args.duration, stop, recorder, args.low_cpu or rt, rt)
        stats["scheduler"] = scheduler_name()
    finally:
        if args.rt_priority is not None:
            realtime_priority(None)  # closing the recorder and the server is no real-time work
        sys.setswitchinterval(switch)
        if recorder is not None:
            recorder.close()
        if server is not None:
            server.close()
        else:
            bus.shutdown()
    if server is not None:
        stats["frames_to_shared_bus"] = server.sent  # with the row-tap frames, which the server process counts
        stats["frames_dropped_for_slow_clients"] = server.client_dropped  # the server process's count, at close
    if args.json:
        print(json.dumps(stats, indent=2))
    else:
        print(f"hil-sim serve: stopped after {stats['ticks']} ticks ({stats['simulated_s']:g} s); lateness median "
              f"{stats['lateness_us']['median']:.0f} us, p99 {stats['lateness_us']['p99']:.0f} us; tick work median "
              f"{stats['tick_work_us']['median']:.0f} us, p99 {stats['tick_work_us']['p99']:.0f} us; "
              f"{stats['overruns']} overruns", file=sys.stderr)
    if stats.get("frames_dropped_for_slow_clients"):
        print(f"hil-sim serve: {stats['frames_dropped_for_slow_clients']} frames were dropped for clients that "
              f"stopped reading (each may fall {CLIENT_BACKLOG_BATCHES} ticks behind)", file=sys.stderr)
    if stats["ticks"] and stats["overruns"] > 0.01 * stats["ticks"]:
        print(f"hil-sim serve: the loop could not keep up ({stats['overruns']} of {stats['ticks']} ticks overran); "
              f"{overrun_advice(stats['tick_work_us']['median'], rate, args.realtime_factor, args.rt_priority is not None)}",
              file=sys.stderr)
    return 0
