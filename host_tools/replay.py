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
import os
import re
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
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
    error: str | None = None  # what could not be read (a damaged part: the frames are what came before it)
    note: str | None = None  # what was read other than as written, and how (every frame kept)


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
    note = None
    try:
        if suffix == ".mcap":
            reader = McapCanReader(path)
        elif suffix == ".log" or (suffix in _TEXT_READERS and not _ends_with_newline(path)):
            # every writer ends its lines: a last line without its newline was cut off in the middle, and
            # python-can would read a shortened frame from it (a candump line keeps fewer data bytes)
            raw = path.read_bytes()
            cut_line = raw[raw.rfind(b"\n") + 1:] if raw and not raw.endswith(b"\n") else None
            text = raw[: len(raw) - len(cut_line or b"")].decode("utf-8")
            if suffix == ".log":
                text, note = _candump_stamps(path, text)
            reader = _TEXT_READERS[suffix](io.StringIO(text))
        elif suffix in PYTHON_CAN_SUFFIXES or (suffix.endswith(".gz") and suffix[:-3] in PYTHON_CAN_SUFFIXES):
            reader = can.LogReader(str(path))
        else:
            raise LogError(f"{path}: unknown log format {suffix or '(no suffix)'!r}; allowed: {allowed}")
        for msg in reader:
            frames.append(msg)
        if isinstance(reader, can.BLFReader):  # before any frame is dropped: it counts what the file holds
            problems.append(_blf_cut(path, reader, frames))
        if cut_line is not None:
            whole, extra = _last_line(path, suffix, len(frames), cut_line)
            if whole:
                frames.extend(extra)  # a complete frame that merely lacks its newline (PEAK's TRC files end so)
            elif extra is None:
                last = f" (log time {frames[-1].timestamp:.6f} s)" if frames else ""
                problems.append(f"{path}: the last line has no newline, so it may be cut off in the middle of a "
                                f"frame, and is not read ({cut_line[:40]!r}); {len(frames)} frames read up to "
                                f"it{last}")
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
    return LogRead(frames, "; ".join(problems) if problems else None, note)


# a candump line's time: (seconds.microseconds). can-utils' asc2log carries a microsecond sum into the
# seconds only above 1000000 (calc_tv: tv_usec > 1000000), so a frame at a whole second of its epoch gets
# "(S.1000000)", which a float reads as S + 0.1 s: 0.9 s early, before frames it followed
_ASC2LOG_CARRY = re.compile(r"^\((\d+)\.1000000\)", re.MULTILINE)


def _candump_stamps(path: Path, text: str) -> tuple[str, str | None]:
    """A candump log's text with asc2log's uncarried whole seconds carried ((S.1000000) is (S+1.000000)),
    and a note of them."""
    fixed: list[str] = []

    def carry(m: re.Match) -> str:
        fixed.append(m.group(0))
        return f"({int(m.group(1)) + 1}.000000)"

    text = _ASC2LOG_CARRY.sub(carry, text)
    if not fixed:
        return text, None
    first = fixed[0]
    return text, (f"{path}: {len(fixed)} time{'s' if len(fixed) > 1 else ''} with 1000000 microseconds read as the "
                  f"next whole second (the first: {first} as ({int(first[1:first.index('.')]) + 1}.000000); "
                  f"can-utils' asc2log writes a whole second so)")


def log_epoch_s() -> int:
    """The wall-clock time a simulated run's log is stamped from (its tick 0), as a capture is: now in whole
    seconds, or SOURCE_DATE_EPOCH when set (the reproducible-builds convention: byte-identical logs)."""
    pinned = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if pinned:
        try:
            return int(pinned)
        except ValueError:
            raise LogError(f"SOURCE_DATE_EPOCH={pinned!r}: expected whole seconds since 1970") from None
    return int(time.time())


def log_writer(path: str | Path, start_s: float):
    """python-can's writer for the file's suffix, for frames stamped from start_s (epoch seconds). An ASC's
    header date is start_s too (python-can writes the time the file was opened there, and its first
    frame's time in "Begin Triggerblock": two dates for one start)."""
    if _suffix(Path(path)) == ".asc":
        return _AscWriter(str(path), start_s)
    return can.Logger(str(path))


class _AscWriter(can.ASCWriter):
    def __init__(self, file, start_s: float, **kwargs):
        self._header_at = datetime.fromtimestamp(start_s)
        super().__init__(file, **kwargs)

    def _format_header_datetime(self, dt):
        if self._header_at is not None:  # the first call writes the header's date
            dt, self._header_at = self._header_at, None
        # milliseconds in three digits, as CANoe writes them (python-can 4.6 writes 20:04:48.5 for .005)
        return dt.strftime(f"%a %b %d %H:%M:%S.{dt.microsecond // 1000:03d} %Y")


_TEXT_READERS = {".asc": can.ASCReader, ".log": can.CanutilsLogReader, ".trc": can.TRCReader, ".csv": can.CSVReader}


def _last_line(path: Path, suffix: str, frames_before: int, line: bytes) -> tuple[bool, list | None]:
    """What a text log's last line, which lacks its newline, holds: (True, [frame]) a complete frame;
    (False, []) no frame (a closing line: "End TriggerBlock"); (False, None) a frame that may be cut off.

    Complete means python-can reads a frame from it with as many data bytes as its DLC says, and the line
    ends on a whole token: "RTR" or a two-digit data byte (TRC), an even number of data digits or the
    direction flag (candump .log), the data column (CSV). An ASC line never is: an ASC ends with End
    TriggerBlock, so a frame line last means the file was cut."""
    try:
        with can.LogReader(str(path)) as reader:
            every = list(reader)
    except Exception:  # noqa: BLE001 - the line is broken in a way python-can's parser refuses
        return False, None
    if len(every) <= frames_before:
        return False, []
    if suffix.removesuffix(".gz") == ".asc" or len(every) != frames_before + 1:
        return False, None
    m = every[-1]
    want = 0 if m.is_remote_frame else (m.dlc if m.is_fd else min(m.dlc, 8))
    tokens = line.decode("utf-8", "replace").split()
    last = tokens[-1] if tokens else ""
    if len(m.data) != want:
        return False, None
    kind = suffix.removesuffix(".gz")
    if kind == ".trc":
        whole = last.upper() == "RTR" or (len(last) == 2 and all(c in "0123456789abcdefABCDEF" for c in last))
    elif kind == ".log":
        data = last.split("#")[-1][1 if "##" in last else 0:] if "#" in last else None  # after an FD flag digit
        if m.is_remote_frame:
            whole = last in ("R", "T") or (data is not None and data[:1].upper() == "R")
        else:
            whole = last in ("R", "T") or (data is not None and len(data) % 2 == 0)
    else:
        whole = True  # CSV: a cut base64 column fails to parse or leaves fewer bytes than the DLC
    return whole, [m] if whole else None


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


class NothingSelected(LogError):
    """A selection (--start, --stop, --ids, --channel) that keeps none of a log's frames."""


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


def select_frames(path, start_s=None, stop_s=None, ids=None, channel=None) -> tuple[LogRead, list[can.Message]]:
    """A log read whole and the frames the selection keeps (times from the log's first frame)."""
    got = read_log(path)
    frames = got.frames
    if frames:
        sel = Selection(start_s, stop_s, ids, channel)
        t0 = frames[0].timestamp
        frames = [m for m in frames if sel.keep(m, t0)]
        if not frames:
            raise NothingSelected(_nothing_selected(path, got.frames, start_s, stop_s, ids, channel))
    return got, frames


def _nothing_selected(path, frames, start_s, stop_s, ids, channel) -> str:
    """What the log holds against what the selection asked for."""
    span = frames[-1].timestamp - frames[0].timestamp
    channels = sorted({str(m.channel) for m in frames})
    asked = [f"{flag} {value}" for flag, value in (("--start", start_s), ("--stop", stop_s),
                                                   ("--channel", channel)) if value is not None]
    if ids is not None:
        asked.append("--ids " + ",".join(f"{i:X}" for i in sorted(ids)))
    seen = sorted({m.arbitration_id for m in frames})
    shown = ",".join(f"{i:X}" for i in seen[:12]) + (",..." if len(seen) > 12 else "")
    return (f"{path}: {' '.join(asked)} selects none of its {len(frames)} frames (log time 0 to {span:.6f} s, "
            f"channels {', '.join(channels)}, IDs {shown})")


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
         skip_gaps_s: float | None = None, as_fast_as_possible: bool = False, stop=None,
         progress=None) -> PlaybackStats:
    """Put frames on the bus with the log's timing (or as fast as possible); progress(stats) is called
    every 16 frames (it decides itself when to show anything)."""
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
        _play(out, offsets, period, t_start, loops, send, stats, as_fast_as_possible, stop, progress)
    finally:
        sys.setswitchinterval(switch)
    return stats


def _play(out, offsets, period, t_start, loops, send, stats, as_fast_as_possible, stop, progress) -> None:
    for loop in range(loops):
        base = t_start + loop * period
        for k, (msg, off) in enumerate(zip(out, offsets)):
            if progress is not None and k & 15 == 0:
                progress(stats)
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


def to_json(report: dict) -> str:
    return json.dumps(report, indent=2)
