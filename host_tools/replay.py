"""Replay captured logs: timed playback onto a bus, and an offline re-run through a fresh firmware core.

Reading: every format python-can's LogReader reads (ASC, BLF, candump .log, TRC,
CSV, SQLite .db, .gz variants) plus MCAP through host_tools.mcap_io. A damaged
file yields the frames before the damage and a note saying where it failed
(byte offset for binary formats, the frame count and last log time for all).
Where python-can's readers end quietly, the damage is found here: a BLF shorter
than its header says, a text log whose last line lost its newline and holds a
frame (it may be cut off in it: that line is not read), a frame record with
fewer data bytes than its DLC (dropped).

Timed playback: frame k goes out at t0 + (ts_k - ts_0 - skipped_k) / speed on
the monotonic clock (absolute schedule, no drift accumulation); coarse sleep,
then a short spin. `--skip-gaps S` shortens every gap longer than S to S.

Offline re-run: the log's joint and host frames drive a fresh Firmware tick by
tick, each tick opened by a SYNC frame of the log; the controller frames the
log holds for that tick are what the fresh core must reproduce.
"""
from __future__ import annotations

import io
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from joint_firmware import protocol

from .mcap_io import McapCanReader, McapLogError

SPIN_S = 300e-6
GIL_SWITCH_S = 100e-6
PYTHON_CAN_SUFFIXES = (".asc", ".blf", ".log", ".trc", ".csv", ".db", ".mf4")


class LogError(Exception):
    """A log that cannot be read (fully): names the file and where it failed."""


@dataclass
class LogRead:
    frames: list[can.Message]
    error: str | None = None


def _suffix(path: Path) -> str:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz" and len(suffixes) >= 2:
        return suffixes[-2] + ".gz"
    return suffixes[-1] if suffixes else ""


def read_log(path: str | Path) -> LogRead:
    """All frames of a log, in file order; a damaged tail is reported, not raised."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if not path.is_file():
        raise LogError(f"{path}: not a file")
    suffix = _suffix(path)
    allowed = ", ".join(PYTHON_CAN_SUFFIXES + (".mcap",)) + " (and .gz of the text formats)"
    frames: list[can.Message] = []
    problems: list[str] = []
    reader = None
    cut_line = None
    try:
        if suffix == ".mcap":
            reader = McapCanReader(path)
        elif suffix in _TEXT_READERS and not _ends_with_newline(path):
            # every writer ends its lines: a last line without its newline was cut off in the middle, and
            # python-can would read a shortened frame from it (a candump line keeps fewer data bytes)
            raw = path.read_bytes()
            cut_line = raw[raw.rfind(b"\n") + 1:]
            reader = _TEXT_READERS[suffix](io.StringIO(raw[: len(raw) - len(cut_line)].decode("utf-8")))
        elif suffix in PYTHON_CAN_SUFFIXES or (suffix.endswith(".gz") and suffix[:-3] in PYTHON_CAN_SUFFIXES):
            reader = can.LogReader(str(path))
        else:
            raise LogError(f"{path}: unknown log format {suffix or '(no suffix)'!r}; allowed: {allowed}")
        for msg in reader:
            frames.append(msg)
        if isinstance(reader, can.BLFReader):  # before any frame is dropped: it counts what the file holds
            problems.append(_blf_cut(path, reader, frames))
        if cut_line is not None and _line_is_a_frame(path, len(frames)):
            last = f" (log time {frames[-1].timestamp:.6f} s)" if frames else ""
            problems.append(f"{path}: the last line has no newline, so it may be cut off in the middle of a "
                            f"frame, and is not read ({cut_line[:40]!r}); {len(frames)} frames read up to it{last}")
    except LogError:
        raise
    except McapLogError as e:
        problems.append(f"{e}; {len(frames)} frames read before that")
    except PermissionError as e:
        raise LogError(f"{path}: cannot read ({e.strerror})") from None
    except Exception as e:  # noqa: BLE001 - each python-can parser fails in its own way on a damaged file
        where = f"after frame {len(frames)}"
        if frames:
            where += f" (log time {frames[-1].timestamp:.6f} s)"
        pos = _position(reader)
        if pos is not None:
            where += f", near byte {pos}"
        problems.append(f"{path}: cannot parse {where}: {type(e).__name__}: {e}")
    finally:
        if reader is not None:
            try:
                reader.stop()
            except Exception:  # a reader that failed half-way may not close cleanly; nothing is lost
                pass
    problems.append(_short_frames(path, frames))
    problems = [p for p in problems if p]
    return LogRead(frames, "; ".join(problems) if problems else None)


_TEXT_READERS = {".asc": can.ASCReader, ".log": can.CanutilsLogReader, ".trc": can.TRCReader, ".csv": can.CSVReader}


def _line_is_a_frame(path: Path, frames_before: int) -> bool:
    """Whether python-can reads a frame from the whole file's last line (or fails on it): a closing
    line without its newline ("End TriggerBlock") is no damage."""
    try:
        with can.LogReader(str(path)) as reader:
            return sum(1 for _ in reader) > frames_before
    except Exception:  # noqa: BLE001 - the line is broken in a way python-can's parser refuses
        return True


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        if f.seek(0, 2) == 0:
            return True  # empty: nothing was cut
        f.seek(-1, 2)
        return f.read(1) == b"\n"


def _short_frames(path: Path, frames: list[can.Message]) -> str | None:
    """Drop (in place) data frames with fewer data bytes than their DLC says: a damaged record, not
    what was on the bus. Classic DLC 9..15 means 8 bytes; python-can gives an FD frame's DLC in bytes."""
    bad = [i for i, m in enumerate(frames) if not (m.is_remote_frame or m.is_error_frame)
           and len(m.data) < (m.dlc if m.is_fd else min(m.dlc, 8))]
    if not bad:
        return None
    first = frames[bad[0]]
    note = (f"{path}: {len(bad)} frame record{'s' if len(bad) > 1 else ''} with fewer data bytes than "
            f"{'their' if len(bad) > 1 else 'its'} DLC dropped (the first: frame {bad[0] + 1}, log time "
            f"{first.timestamp:.6f} s, ID 0x{first.arbitration_id:X}, DLC {first.dlc}, {len(first.data)} bytes)")
    for i in reversed(bad):
        del frames[i]
    return note


def _blf_cut(path: Path, reader: can.BLFReader, frames: list[can.Message]) -> str | None:
    """python-can's BLF reader ends quietly where a file was cut off; its header says how long it was.

    A writer that closed the file wrote its size and object count there; one that never closed it
    (killed) left the placeholder header of an empty file.
    """
    size = path.stat().st_size
    last = f" (last frame at log time {frames[-1].timestamp:.6f} s)" if frames else ""
    if reader.object_count == 0 and frames:
        return (f"{path}: the BLF header was never completed (its writer did not close the file): "
                f"{len(frames)} frames read{last}; the frames after them may be lost")
    if size < reader.file_size or len(frames) < reader.object_count:
        return (f"{path}: cut off: {size} of {reader.file_size} bytes, {len(frames)} of {reader.object_count} "
                f"frames{last}")
    return None


def _position(reader) -> int | None:
    f = getattr(reader, "file", None)
    try:
        return f.tell() if f is not None else None
    except (OSError, ValueError):
        return None  # text files refuse tell() while being iterated


@dataclass
class Selection:
    start_s: float | None = None
    stop_s: float | None = None
    ids: set[int] | None = None
    channel: str | None = None

    def keep(self, msg: can.Message, t0: float) -> bool:
        rel = msg.timestamp - t0
        if self.start_s is not None and rel < self.start_s:
            return False
        if self.stop_s is not None and rel > self.stop_s:
            return False
        if self.ids is not None and msg.arbitration_id not in self.ids:
            return False
        if self.channel is not None and str(msg.channel) != self.channel:
            return False
        return True


def schedule(frames: list[can.Message], speed: float = 1.0, skip_gaps_s: float | None = None) -> list[float]:
    """Send offsets (s from the start) of each frame: log timing, gaps above skip_gaps_s shortened to it."""
    out, skipped = [], 0.0
    if not frames:
        return out
    t0 = frames[0].timestamp
    prev = t0
    for m in frames:
        gap = m.timestamp - prev
        if skip_gaps_s is not None and gap > skip_gaps_s:
            skipped += gap - skip_gaps_s
        prev = m.timestamp
        out.append((m.timestamp - t0 - skipped) / speed)
    return out


@dataclass
class PlaybackStats:
    sent: int = 0
    send_errors: int = 0
    lateness_s: list[float] = field(default_factory=list)

    def summary(self) -> dict:
        late = sorted(self.lateness_s)
        pick = lambda p: round(late[min(len(late) - 1, int(p * len(late)))] * 1e6, 1) if late else None  # noqa: E731
        return {"sent": self.sent, "send_errors": self.send_errors,
                "timing_error_us": {"median": pick(0.5), "p99": pick(0.99), "max": pick(1.0)}}


def play(bus: can.BusABC, frames: list[can.Message], speed: float = 1.0, loops: int = 1,
         skip_gaps_s: float | None = None, as_fast_as_possible: bool = False, stop=None) -> PlaybackStats:
    """Put frames on the bus with the log's timing (or as fast as possible)."""
    stats = PlaybackStats()
    offsets = schedule(frames, speed, skip_gaps_s)
    period = (offsets[-1] if offsets else 0.0) + (1e-3 / speed)
    out = [can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, data=m.data,
                       is_fd=m.is_fd, bitrate_switch=m.bitrate_switch, is_remote_frame=m.is_remote_frame,
                       is_error_frame=m.is_error_frame, dlc=m.dlc, check=False) for m in frames]
    t_start = time.monotonic() + 0.005
    send = bus.send
    # the spin below holds the GIL; at Python's default 5 ms switch interval a thread that needs it
    # (a bus's I/O thread, a receiver in this process) waits that long, so hand it over sooner
    switch = sys.getswitchinterval()
    if not as_fast_as_possible:
        sys.setswitchinterval(GIL_SWITCH_S)
    try:
        _play(out, offsets, period, t_start, loops, send, stats, as_fast_as_possible, stop)
    finally:
        sys.setswitchinterval(switch)
    return stats


def _play(out, offsets, period, t_start, loops, send, stats, as_fast_as_possible, stop) -> None:
    for loop in range(loops):
        base = t_start + loop * period
        for msg, off in zip(out, offsets):
            if stop is not None and stop.is_set():
                return
            if not as_fast_as_possible:
                due = base + off
                now = time.monotonic()
                if due - now > SPIN_S:
                    time.sleep(due - now - SPIN_S)
                while time.monotonic() < due:
                    pass
                stats.lateness_s.append(time.monotonic() - due)
            try:
                send(msg)
                stats.sent += 1
            except can.CanError:
                stats.send_errors += 1


# ---- offline re-run

CONTROLLER_NAMES = ("SYNC", "JOINT_CMD", "TELEM", "HOST_RESP", "PARAM_RESP")
INPUT_NAMES = ("JOINT_SENSORS", "JOINT_AUX", "HOST_REQ", "PARAM_REQ")
_EVENT = protocol.choices("TELEM_EVENT", "EVENT")


def classify(msg: can.Message) -> str:
    """'controller', 'input' or 'foreign' (error/remote/extended frames, IDs outside the protocol)."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
        return "foreign"
    c = protocol.CODECS_BY_ID.get(msg.arbitration_id)
    if c is None:
        return "foreign"
    if c.name.startswith(CONTROLLER_NAMES):
        return "controller"
    return "input"


def _detections_from_frames(frames, dt_s: float | None = None) -> list[dict]:
    """Contact/collision events; timed by their TICK field when dt_s is known (a frame on a timed bus
    arrives some time after the tick that sent it), else by the frame's timestamp."""
    out = []
    ev = protocol.codec("TELEM_EVENT")
    for m in frames:
        if m.arbitration_id == ev.frame_id:
            try:
                v = ev.decode(m.data)
            except protocol.ProtocolError:
                continue
            kind = _EVENT.get(v["EVENT"], "")
            if kind in ("CONTACT", "COLLISION"):
                t = v["TICK"] * dt_s if dt_s else m.timestamp
                out.append({"t_s": round(t, 6), "kind": kind.lower(), "joint": v["JOINT"],
                            "isolated_link": v["ISOLATED_LINK"]})
    return out


def _select(frames, channel: str | None) -> tuple[list[tuple[can.Message, str]], int]:
    """The protocol frames of the chosen channel with their kind, and how many others were ignored."""
    out, ignored = [], 0
    for m in frames:
        kind = classify(m)
        if (channel is not None and str(m.channel) != channel) or kind == "foreign":
            ignored += 1
        else:
            out.append((m, kind))
    return out, ignored


def rerun(frames: list[can.Message], make_firmware, channel: str | None = None, out=None,
          deadline_s: float | None = None) -> dict:
    """Drive a fresh firmware with the log's inputs, tick by tick on the log's SYNCs; compare outputs.

    deadline_s: the log comes from a timed bus (hil-sim's bus timing model) whose firmware stepped at
    tick * dt + deadline on what had arrived by then: inputs are assigned to ticks by their receive
    time, sensor frames received before their tick's SYNC are late (as in the loop), and the outputs,
    which the bus delivers in arbitration order, are compared ID by ID in sequence.
    """
    if deadline_s is not None:
        return _rerun_timed(frames, make_firmware, channel, out, deadline_s)
    sync_id = protocol.codec("SYNC").frame_id
    read = len(frames)
    used = 0
    ticks: list[tuple[can.Message, list, list]] = []  # (SYNC, inputs, expected outputs)
    selected, ignored = _select(frames, channel)
    for m, kind in selected:
        if m.arbitration_id == sync_id:
            ticks.append((m, [], []))
            used += 1
            continue
        if not ticks:
            ignored += 1  # before the first SYNC nothing can be aligned
            continue
        ticks[-1][1 if kind == "input" else 2].append(m)
        used += 1
    fw = make_firmware()
    first_diff = None
    got_all: list[can.Message] = []
    sync_codec = protocol.codec("SYNC")
    for k, (sync, inputs, expected) in enumerate(ticks):
        try:
            tick = sync_codec.decode(sync.data)["SYNC_TICK"]
        except protocol.ProtocolError:
            tick = k & 0xFFFF
        tick_full = k if (k & 0xFFFF) == tick else tick  # the log's tick counter wraps at 2^16
        for m in inputs:
            m.timestamp = sync.timestamp
        got = [fw.sync(tick_full)] + fw.step(inputs, tick_full)
        got_all.extend(got)
        if out is not None:
            for m in [*got[:1], *inputs, *got[1:]]:
                out.frame(m)
        if first_diff is None:
            exp = [sync] + expected
            for a, b in zip(exp, got):
                if a.arbitration_id != b.arbitration_id or bytes(a.data) != bytes(b.data):
                    first_diff = _diff(a, b)
                    break
            else:
                # the log's last tick may be cut short (a capture stopped, a file cut off): the frames it
                # has are compared, the ones it lacks are not a difference
                cut_short = k == len(ticks) - 1 and len(exp) < len(got)
                if len(exp) != len(got) and not cut_short:
                    longer = exp if len(exp) > len(got) else got
                    extra = longer[min(len(exp), len(got))]  # the first frame only one side has
                    first_diff = {"t_s": round(sync.timestamp, 6), "arbitration_id": extra.arbitration_id,
                                  "expected": bytes(extra.data).hex() if longer is exp else "-",
                                  "got": bytes(extra.data).hex() if longer is got else "-",
                                  "note": f"{len(exp)} frames in the log, {len(got)} from the re-run"}
    log_det = _detections_from_frames((f for f in frames if classify(f) == "controller"), fw.dt)
    det = _detections_from_frames(got_all, fw.dt)
    report = {"frames_read": read, "frames_used": used, "frames_ignored": ignored, "ticks": len(ticks),
              "identical": first_diff is None if ticks else None, "first_difference": first_diff,
              "detections": det, "log_detections": log_det}
    if not ticks:
        report["note"] = NO_SYNC_NOTE
    return report


NO_SYNC_NOTE = "no SYNC frame of the protocol in the log: nothing to align a re-run on"
_SENSOR_IDS = frozenset(protocol.joint_frame("JOINT_SENSORS", j).frame_id for j in range(1, protocol.MAX_JOINTS + 1))


def _rerun_timed(frames, make_firmware, channel, out, deadline_s: float) -> dict:
    sync_id = protocol.codec("SYNC").frame_id
    sync_codec = protocol.codec("SYNC")
    fw = make_firmware()
    dt = fw.dt
    read = len(frames)
    syncs: list[tuple[int, can.Message]] = []
    inputs: list[can.Message] = []
    expected: dict[int, list[can.Message]] = {}
    selected, ignored = _select(frames, channel)
    for m, kind in selected:
        if m.arbitration_id == sync_id:
            try:
                tick = sync_codec.decode(m.data)["SYNC_TICK"]
            except protocol.ProtocolError:
                ignored += 1
                continue
            base = syncs[-1][0] + 1 if syncs else tick
            syncs.append((base + ((tick - base) & 0xFFFF), m))  # unwrap the 16-bit tick counter
        elif kind == "input":
            inputs.append(m)
        else:
            expected.setdefault(m.arbitration_id, []).append(m)
    got: dict[int, list[can.Message]] = {}
    got_all: list[can.Message] = []
    i = 0
    inputs.sort(key=lambda m: m.timestamp)
    for tick, sync in syncs:
        t_step = tick * dt + deadline_s
        rx, late = [], []
        while i < len(inputs) and inputs[i].timestamp <= t_step + 1e-12:
            m = inputs[i]
            i += 1
            (late if m.arbitration_id in _SENSOR_IDS and m.timestamp < sync.timestamp else rx).append(m)
        step = fw.step(rx, tick, late)
        got_all.extend(step)
        if out is not None:
            for m in [fw.sync(tick), *rx, *step]:
                out.frame(m)
        for m in step:
            got.setdefault(m.arbitration_id, []).append(m)
    first_diff = None
    last_tick_s = syncs[-1][0] * dt if syncs else 0.0
    for fid in sorted(set(expected) | set(got)):
        exp, g = expected.get(fid, []), got.get(fid, [])
        for a, b in zip(exp, g):
            if bytes(a.data) != bytes(b.data):
                d = _diff(a, b)
                if first_diff is None or d["t_s"] < first_diff["t_s"]:
                    first_diff = d
                break
        else:
            # frames the re-run made in the log's last tick may be missing from a log cut short there
            if len(exp) < len(g) and syncs and g[len(exp)].timestamp >= last_tick_s - 1e-12:
                continue
            if len(exp) != len(g):
                extra = (exp if len(exp) > len(g) else g)[min(len(exp), len(g))]
                d = {"t_s": round(extra.timestamp, 6), "arbitration_id": fid,
                     "note": f"{len(exp)} frames of ID 0x{fid:03X} in the log, {len(g)} from the re-run"}
                if first_diff is None or d["t_s"] < first_diff["t_s"]:
                    first_diff = d
    used = len(syncs) + i + sum(len(v) for v in expected.values())
    report = {"frames_read": read, "frames_used": used, "frames_ignored": ignored + len(inputs) - i,
              "ticks": len(syncs), "identical": first_diff is None if syncs else None,
              "first_difference": first_diff, "detections": _detections_from_frames(got_all, dt),
              "log_detections": _detections_from_frames((m for v in expected.values() for m in v), dt),
              "bus": "timed"}
    if not syncs:
        report["note"] = NO_SYNC_NOTE
    return report


def _diff(a: can.Message, b: can.Message) -> dict:
    d = {"t_s": round(a.timestamp, 6), "arbitration_id": a.arbitration_id, "expected": bytes(a.data).hex(),
         "got": bytes(b.data).hex()}
    c = protocol.CODECS_BY_ID.get(a.arbitration_id)
    if c is not None and a.arbitration_id == b.arbitration_id:
        d["frame"] = c.name
        try:
            va, vb = c.decode(a.data), c.decode(b.data)
            d["signals"] = {k: [va[k], vb[k]] for k in va if va[k] != vb[k]}
        except protocol.ProtocolError:
            pass
    return d


def describe_changes(report: dict) -> list[str]:
    """Human lines for detections that differ: 'collision detected at t = 1.2345 s on joint 4; in the log: none'."""
    def key(d):
        return (d["kind"], d["joint"])
    lines = []
    log = report["log_detections"]
    for d in report["detections"]:
        match = [x for x in log if key(x) == key(d) and abs(x["t_s"] - d["t_s"]) < 1e-9]
        if not match:
            near = [x for x in log if x["kind"] == d["kind"]]
            was = (f"{near[0]['kind']} at t = {near[0]['t_s']:.4f} s on joint {near[0]['joint']}" if near else "none")
            lines.append(f"{d['kind']} detected at t = {d['t_s']:.4f} s on joint {d['joint']}; in the log: {was}")
    for x in log:
        if not any(key(x) == key(d) and abs(x["t_s"] - d["t_s"]) < 1e-9 for d in report["detections"]):
            near = [d for d in report["detections"] if d["kind"] == x["kind"]]
            if not near:
                lines.append(f"in the log: {x['kind']} at t = {x['t_s']:.4f} s on joint {x['joint']}; "
                             f"the re-run: none")
    return lines


def to_json(report: dict) -> str:
    return json.dumps(report, indent=2)
