"""The simulator's MCAP recording: host_tools.recorder's McapRecorder (topics, encoding, SIGKILL safety are
documented there) plus what only the simulator has: the timed bus's row tap (frames as array rows, no
python-can message made) and the recorder process on the second core.
"""
from __future__ import annotations

import atexit
import binascii
import json
import math
import multiprocessing
import signal
import sys
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
from host_tools import recorder as base
from host_tools.mcap_io import FRAME_FORMAT, frame_parts
from host_tools.recorder import CHUNK_BYTES, SCHEMAS, read_messages  # noqa: F401 (the simulator's recorder API)

from .canbus import EF_BRS, EF_ERROR, EF_EXT, EF_FD, EF_REMOTE, LG_COLS


# a viewer gets the per-tick topics at the telemetry's 100 Hz (the file keeps every tick): at 1 kHz the
# viewer and the server's encoding took the loop's core from it (bench_loop: serve with the live view)
LIVE_PERIOD_S = {"/sim/truth": 0.01}


class McapRecorder(base.McapRecorder):
    """With `scene` (a Scene3D), the 3D topics too (hil_sim.scene3d); with `live` = (host, port), the same
    topics also go to a Foxglove WebSocket server on that address (path None: to the server only), on a
    context of their own so that a topic of LIVE_PERIOD_S reaches a viewer at that period only."""

    def __init__(self, path: str | Path | None, n_joints: int, param_values: dict[str, float] | None = None,
                 chunk_size: int = CHUNK_BYTES, metadata: dict[str, str] | None = None, scene=None,
                 live: tuple[str, int] | None = None):
        self._live_ctx = None
        self._live_ch, self._live_log, self._live_next = {}, {}, {}
        if live is not None:
            import foxglove
            self._live_ctx = foxglove.Context()  # before the base's channels: add_channel makes both
        super().__init__(path, n_joints, param_values, chunk_size, metadata)
        self.scene = scene
        self.server = None
        self._row_kinds: dict[tuple[int, int, int], tuple[bytes, bytes, bool]] = {}
        if scene is not None:
            import foxglove
            from .scene3d import DESCRIPTION_SCHEMA
            for c in scene.body_regions:
                self.contact_limits[c.name] = (c.region.force_transient_N, c.region.force_qs_N)
            self.add_channel("/robot_description", "json", foxglove.Schema(
                name=DESCRIPTION_SCHEMA["title"], encoding="jsonschema",
                data=json.dumps(DESCRIPTION_SCHEMA, sort_keys=True).encode()))
            for topic, schema in scene.schemas.items():
                self.add_channel(topic, "protobuf", schema)
        if live is not None:
            self.server = start_live_server(self._live_ctx, *live)

    def add_channel(self, topic: str, message_encoding: str, schema) -> None:
        super().add_channel(topic, message_encoding, schema)
        if self._live_ctx is not None:
            import foxglove
            ch = foxglove.Channel(topic, message_encoding=message_encoding, context=self._live_ctx, schema=schema)
            self._live_ch[topic], self._live_log[topic] = ch, base._logger(ch)

    def _live_due(self, topic: str, t_s: float) -> bool:
        ch = self._live_ch.get(topic)
        return ch is not None and ch.has_sinks() and t_s >= self._live_next.get(topic, -math.inf) - 1e-9

    def wants(self, topic: str, t_s: float) -> bool:
        return self.w is not None or self._live_due(topic, t_s)

    def _direct(self, topic: str):
        # with a live view, each message goes through _put_bytes (the viewer's period)
        return super()._direct(topic) if self._live_ctx is None and self.w is not None else None

    def _put_bytes(self, topic: str, t_s: float, payload: bytes) -> None:
        if self.w is not None:
            super()._put_bytes(topic, t_s, payload)
        if self._live_due(topic, t_s):
            self._live_log[topic](payload, int(round(t_s * 1e9)))
            period = LIVE_PERIOD_S.get(topic)
            if period is not None:
                self._live_next[topic] = t_s + period

    def on_contact(self, t_s: float, contact: dict, force_N: list[float]) -> None:
        if self.scene is not None:
            self.scene.estimate(t_s, contact["LINK"], (contact["POINT_X"], contact["POINT_Y"], contact["POINT_Z"]),
                                force_N)

    def truth(self, t_s: float, tau_ext_Nm, contacts, q_rad=None) -> None:
        super().truth(t_s, tau_ext_Nm, contacts, q_rad)
        if self.scene is not None and q_rad is not None:
            for topic, t, payload in self.scene.truth(t_s, q_rad, contacts):
                self._put_bytes(topic, t, payload)

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None
        super().close()

    def frame_rows(self, count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray) -> None:
        """A row-tap batch (TimedBus.add_row_tap, IdealBus.add_row_tap): each frame as `frame` records it (the same
        bytes; no python-can message made). Where only the file takes /can, straight from the rows to its
        channel (a recording's most frequent call: one per frame)."""
        if not count:
            return
        payloads, width = lgd[:count].tobytes(), lgd.shape[1]  # one copy, sliced per frame
        ts, rows = lgt[:count].tolist(), lgi[:count].tolist()
        log = self._direct("/can") if self.wants("/can", ts[0]) else None
        if log is None:  # /can goes nowhere or to a live view too: frame by frame
            # an error frame as python-can flags one: ID 0, no data
            self.record_frames([(t, 0, False, False, False, False, True, 0, b"") if flags & EF_ERROR else
                                (t, fid, flags & EF_EXT != 0, flags & EF_FD != 0, flags & EF_BRS != 0,
                                 flags & EF_REMOTE != 0, False, dlc, payloads[k * width:k * width + n])
                                for k, ((fid, flags, dlc, n, _), t) in enumerate(zip(rows, ts))])
            return
        kinds, fmt, b64 = self._row_kinds, FRAME_FORMAT, binascii.b2a_base64
        for k, (fid, flags, dlc, n, _) in enumerate(rows):
            t = ts[k]
            kind = kinds.get((fid, flags, dlc))
            if kind is None:
                kind = self._row_kind(fid, flags, dlc)
            data = payloads[k * width:k * width + n]
            log(fmt % (t, kind[0], b64(data, newline=False), kind[1]), int(round(t * 1e9)))
            if kind[2]:
                self._decode(t, fid, data)
        self._logged(count)

    def _row_kind(self, fid: int, flags: int, dlc: int) -> tuple[bytes, bytes, bool]:
        """A frame log row's /can text around its time and data (mcap_io.frame_parts) and whether it has
        decoded topics, by (ID, flags, DLC)."""
        if len(self._row_kinds) >= 4096:
            self._row_kinds.clear()  # random IDs (a babbler) do not grow it without bound
        if flags & EF_ERROR:
            parts = frame_parts(0, False, False, False, False, True, 0, "hil")
        else:
            parts = frame_parts(fid, flags & EF_EXT != 0, flags & EF_FD != 0, flags & EF_BRS != 0,
                                flags & EF_REMOTE != 0, False, dlc, "hil")
        kind = self._row_kinds[fid, flags, dlc] = (
            *parts, fid in self._decoded and not flags & (EF_EXT | EF_ERROR | EF_REMOTE))
        return kind


# ---- the same recorder on the second core
_FRAME, _TRUTH, _STATS, _FAULT_ENTRY, _FRAMES = range(5)
_BATCH_ITEMS = 256  # about 20 ticks of a 7-joint loop per pipe write


class RecorderProcess:
    """McapRecorder in a child process, with the same methods.

    The loop hands over plain tuples; the child formats the JSON, decodes the telemetry and writes the
    MCAP, which is about a quarter of a recorded lockstep tick (bench/bench_loop.py). The child gets the
    calls in the order they were made, so the file is byte-identical to the in-process recorder's. The
    child ignores SIGINT/SIGTERM (the parent closes it); if the parent dies (even by SIGKILL), the pipe
    ends and the child finishes the file with everything it was handed. Errors (the file cannot be
    opened, the disk fills) are raised in the parent: at start, or at close().
    """

    def __init__(self, path: str | Path | None, n_joints: int, param_values: dict[str, float] | None = None,
                 chunk_size: int = CHUNK_BYTES, metadata: dict[str, str] | None = None, scene=None,
                 live: tuple[str, int] | None = None):
        ctx = multiprocessing.get_context("fork")  # no re-import of the world; callers fork before threads
        self._conn, child = ctx.Pipe(duplex=True)
        # forked: the scene (a Pinocchio model inside) reaches the child as it is, never pickled
        self._proc = ctx.Process(target=_recorder_child, name="hil-sim recorder", daemon=True, args=(
            child, self._conn, None if path is None else str(path), n_joints, dict(param_values or {}), chunk_size,
            metadata, scene, live))
        self._proc.start()
        child.close()
        # a recorder its owner never closed must not hang the interpreter's exit: multiprocessing's own exit
        # handler would SIGTERM the child (which ignores it) and join it forever, the pipe held open by this
        # process. This handler runs first (atexit is last in, first out) and finishes the file.
        atexit.register(self._close_at_exit)
        self.path = Path(path) if path is not None else None
        self._batch: list[tuple] = []
        self.closed = False
        self.messages = 0
        status = self._recv()
        if status[0] != "ready":
            self.closed = True
            self._proc.join(10)
            raise status[1]

    def _recv(self):
        try:
            return self._conn.recv()
        except EOFError:
            return ("error", OSError(f"the recorder process for {self.path} ended unexpectedly "
                                     f"(exit code {self._proc.exitcode})"))

    def _add(self, item: tuple) -> None:
        self._batch.append(item)
        if len(self._batch) >= _BATCH_ITEMS:
            self.flush()

    def flush(self) -> None:
        """Hand over what is batched. A paced loop calls it every tick: a full batch (256 items, about 80
        ticks of hand_impact) took 0.8 to 1.2 ms to pickle and write, which overran the tick it fell in;
        one tick's items take about 50 us (serve hand_impact recording under --rt-priority, 20 s, three
        interleaved pairs: 17, 52, 686 overruns against 217, 834, 921 with whole batches)."""
        if self._batch:
            try:
                self._conn.send(self._batch)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the child is gone: close() reports why
            self._batch = []

    def frame(self, msg: can.Message, channel: str = "hil") -> None:
        self._add((_FRAME, msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_fd, bool(msg.bitrate_switch),
                   msg.is_remote_frame, msg.is_error_frame, msg.dlc, bytes(msg.data), channel))

    def frame_rows(self, count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray) -> None:
        """A row-tap batch (either bus's add_row_tap), sent as its arrays' bytes: no message per frame here."""
        self._add((_FRAMES, count, lgi[:count].tobytes(), lgt[:count].tobytes(), lgd[:count].tobytes()))

    def truth(self, t_s: float, tau_ext_Nm, contacts, q_rad=None) -> None:
        # tolist(): the same Python floats as float() of each element, without a numpy scalar each
        self._add((_TRUTH, t_s, np.asarray(tau_ext_Nm, dtype=float).tolist(), [
            (c.name, c.link, np.asarray(c.force_N, dtype=float).tolist(), c.force_mag_N, c.in_contact)
            for c in contacts], None if q_rad is None else np.asarray(q_rad, dtype=float).tolist()))

    def bus_stats(self, t_s: float, stats: dict) -> None:
        self._add((_STATS, t_s, stats))

    def injected_fault(self, entry: dict) -> None:
        self._add((_FAULT_ENTRY, dict(entry)))

    def _close_at_exit(self) -> None:
        try:
            self.close()
        except Exception as e:  # noqa: BLE001 (at exit there is nobody to raise to)
            print(f"hil-sim recorder: {self.path}: {e}", file=sys.stderr)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        atexit.unregister(self._close_at_exit)
        self.flush()
        try:
            self._conn.send(None)
        except (BrokenPipeError, ConnectionResetError):
            pass
        status = self._recv()
        self._proc.join(30)
        self._conn.close()
        if status[0] != "closed":
            raise status[1]
        self.messages = status[1]


def _apply(rec: McapRecorder, item: tuple) -> None:
    kind = item[0]
    if kind == _FRAME:
        _, t, fid, ext, fd, brs, rtr, err, dlc, data, channel = item
        rec.record_frames(((t, fid, ext, fd, brs, rtr, err, dlc, data),), channel)  # as rec.frame(message)
    elif kind == _FRAMES:
        _, count, lgi, lgt, lgd = item
        rec.frame_rows(count, np.frombuffer(lgi, dtype=np.int64).reshape(count, LG_COLS), np.frombuffer(lgt),
                       np.frombuffer(lgd, dtype=np.uint8).reshape(count, 64))
    elif kind == _TRUTH:
        _, t, tau_ext, contacts, q = item
        rec.truth(t, tau_ext, [SimpleNamespace(name=name, link=link, force_N=force, force_mag_N=mag, in_contact=on)
                               for name, link, force, mag, on in contacts], q)
    elif kind == _STATS:
        rec.bus_stats(item[1], item[2])
    else:
        rec.injected_fault(item[1])


def _recorder_child(conn, parent_end, path: str | None, n_joints: int, param_values: dict, chunk_size: int,
                    metadata, scene, live) -> None:
    # the forked copy of the parent's end would keep the pipe open: without closing it, the parent's
    # death would never reach recv() as end-of-file
    parent_end.close()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # a Ctrl-C reaches the whole process group: the parent decides
    try:
        rec = McapRecorder(path, n_joints, param_values, chunk_size, metadata, scene, live)
    except Exception as e:  # noqa: BLE001 (handed to the parent, which raises it)
        conn.send(("error", _portable(e)))
        return
    conn.send(("ready",))
    error = None
    while True:
        try:
            batch = conn.recv()
        except EOFError:  # the parent is gone: finish the file with what it handed over
            break
        if batch is None:
            break
        if error is None:
            try:
                for item in batch:
                    _apply(rec, item)
            except Exception as e:  # noqa: BLE001 (keep draining the pipe so the parent never blocks)
                error = e
    try:
        rec.close()
    except Exception as e:  # noqa: BLE001
        error = error or e
    try:
        conn.send(("closed", rec.messages) if error is None else ("error", _portable(error)))
    except OSError:
        pass


def _portable(e: Exception) -> Exception:
    """The exception itself when it survives pickling (OSError does, with errno and filename)."""
    import pickle
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(e).__name__}: {e}")


LIVE_DEFAULT = ("127.0.0.1", 8765)  # foxglove-sdk's default port, on loopback


def parse_live_address(text: str) -> tuple[str, int]:
    """`[HOST:]PORT` for --foxglove; the host defaults to 127.0.0.1 (ValueError names what is allowed)."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or LIVE_DEFAULT[0]
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--foxglove {text!r}: expected [HOST:]PORT with PORT 1 to 65535 (default "
                         f"{LIVE_DEFAULT[0]}:{LIVE_DEFAULT[1]})")
    return host, int(port)


def start_live_server(context, host: str, port: int):
    """foxglove-sdk's WebSocket server for `context`'s channels on host:port. An address that cannot be
    bound is an OSError that names it."""
    import logging

    import foxglove
    logging.getLogger("foxglove").setLevel(logging.WARNING)
    try:
        return foxglove.start_server(name="hil-sim", host=host, port=port, context=context)
    except Exception as e:  # noqa: BLE001 (the SDK raises its own type; the caller wants the address)
        raise OSError(f"the Foxglove live view cannot listen on {host}:{port}: {e}") from None
