"""MCAP recording of a run (Foxglove opens it): raw frames plus decoded JSON-schema topics.

Topics:
- /can: every raw frame (timestamp, arbitration_id, is_extended_id, is_fd, dlc, data as base64, channel);
- /joint_states: name, position, velocity, effort per joint (Foxglove's JointStates shape), decoded
  from the firmware's TELEM_JOINT_j frames;
- /firmware/residuals: per-joint residual r and the active contact/collision thresholds (from the
  parameter values, tracked through acknowledged PARAM_REQ writes, and TELEM_STATE's phase bit);
- /firmware/state: reflex state, fault code and joint, collision joint, isolated link, strategy (TELEM_STATE);
- /firmware/events: TELEM_EVENT frames as they happen;
- /firmware/contact: each identification (TELEM_CONTACT with its TELEM_CONTACT_FORCE): the most likely
  link, the candidates, the contact point in that link's frame, the force (base frame) and the fit;
- /sim/truth: the plant's ground truth each tick: true external joint torque, true link angles, each
  contact's force vector, magnitude and link (a body region's with its ISO/TS 15066 limits);
- /bus/stats: every stats period, the bus load over that window (mean and peak cycle), frames,
  late and error frames so far, and each node's error counters and state (timed bus);
- /sim/faults: each injected fault as it starts and ends (kind, target).

Everything is decoded from the bus with the DBC codecs: the recorder knows the
firmware only through its frames. The MCAP is written by foxglove-sdk's writer
(compiled: 1.1 us a message against 4.9 us for the pure-Python mcap writer,
which made it the recorder's largest cost), in small zstd chunks (32 KiB) that
reach the file as they complete (through an 8 KiB buffer), so a recorder killed
with SIGKILL leaves a file from which every chunk on disk reads back with a
non-seeking reader.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import can
from joint_firmware import params as P
from joint_firmware import protocol

from .mcap_io import CAN_SCHEMA, fields_json_bytes

CHUNK_BYTES = 32 * 1024

SCHEMAS = {
    "/can": CAN_SCHEMA,
    "/joint_states": {"type": "object", "title": "JointStates", "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "name": {"type": "array", "items": {"type": "string"}},
        "position": {"type": "array", "items": {"type": "number"}, "description": "rad"},
        "velocity": {"type": "array", "items": {"type": "number"}, "description": "rad/s"},
        "effort": {"type": "array", "items": {"type": "number"}, "description": "Nm (tau_J)"}}},
    "/firmware/residuals": {"type": "object", "title": "Residuals", "properties": {
        "t_s": {"type": "number"}, "r_Nm": {"type": "array", "items": {"type": "number"}},
        "contact_threshold_Nm": {"type": "array", "items": {"type": "number"}},
        "collision_threshold_Nm": {"type": "array", "items": {"type": "number"}},
        "phase": {"type": "string", "enum": ["accelerating", "nominal"]}}},
    "/firmware/state": {"type": "object", "title": "FirmwareState", "properties": {
        "t_s": {"type": "number"}, "state": {"type": "string"}, "fault_code": {"type": "string"},
        "fault_joint": {"type": "integer"}, "collision_joint": {"type": "integer"},
        "contact_mask": {"type": "integer"}, "collision_mask": {"type": "integer"},
        "isolated_link": {"type": "integer"}, "strategy": {"type": "string"}}},
    "/firmware/events": {"type": "object", "title": "FirmwareEvent", "properties": {
        "t_s": {"type": "number"}, "tick": {"type": "integer"}, "event": {"type": "string"},
        "state": {"type": "string"}, "code": {"type": "string"}, "joint": {"type": "integer"},
        "isolated_link": {"type": "integer"}}},
    "/firmware/contact": {"type": "object", "title": "FirmwareContact", "properties": {
        "t_s": {"type": "number"}, "link": {"type": "integer"},
        "candidate_links": {"type": "array", "items": {"type": "integer"}},
        "point_m": {"type": "array", "items": {"type": "number"}, "description": "in the link's joint frame"},
        "force_N": {"type": "array", "items": {"type": "number"}, "description": "base frame"},
        "force_norm_N": {"type": "number"}, "misfit_Nm": {"type": "number"},
        "age_ticks": {"type": "integer", "description": "ticks since the instant the force describes"}}},
    "/sim/truth": {"type": "object", "title": "SimTruth", "properties": {
        "t_s": {"type": "number"}, "tau_ext_Nm": {"type": "array", "items": {"type": "number"}},
        "contacts": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "link": {"type": "integer"},
            "force_N": {"type": "array", "items": {"type": "number"}}, "force_mag_N": {"type": "number"},
            "in_contact": {"type": "boolean"},
            "limit_transient_N": {"type": "number", "description": "ISO/TS 15066, a body region's only"},
            "limit_quasi_static_N": {"type": "number"}}}},
        "q_rad": {"type": "array", "items": {"type": "number"}, "description": "true link angles"}}},
    "/bus/stats": {"type": "object", "title": "BusStats", "properties": {
        "t_s": {"type": "number"}, "model": {"type": "string"}, "load": {"type": "number"},
        "load_peak": {"type": "number"}, "frames": {"type": "integer"}, "late_frames": {"type": "integer"},
        "error_frames": {"type": "integer"},
        "nodes": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "state": {"type": "string"}, "tec": {"type": "integer"},
            "rec": {"type": "integer"}}}}}},
    "/sim/faults": {"type": "object", "title": "InjectedFault", "properties": {
        "t_s": {"type": "number"}, "kind": {"type": "string"}, "target": {"type": "string"},
        "event": {"type": "string", "enum": ["start", "end"]}}},
}

def _floats(values, digits: int) -> bytes:
    """Numbers to `digits` decimals, comma-separated, for a JSON list: each the decimal round(x, digits)
    gives, written with its trailing zeros (one C-level format of the whole list: round() and repr() of
    each number took most of a /sim/truth message's time); NaN and Infinity as json writes them."""
    values = tuple(values)
    fmt = _FORMATS.get((digits, len(values)))
    if fmt is None:
        fmt = _FORMATS[digits, len(values)] = b",".join([b"%%.%df" % digits] * len(values))
    out = fmt % values
    if b"n" in out:  # nan or inf (a digit, ".", "-" has no n): as json writes them
        out = json.dumps([round(float(x), digits) for x in values], separators=(",", ":"))[1:-1].encode()
    return out


_FORMATS: dict[tuple[int, int], bytes] = {}


_STATE = protocol.choices("TELEM_STATE", "STATE")
_FAULT = protocol.choices("TELEM_STATE", "FAULT_CODE")
_STRATEGY = protocol.choices("TELEM_STATE", "STRATEGY")
_EVENT = protocol.choices("TELEM_EVENT", "EVENT")


class _WriteThrough:
    """A file object that hands every write straight to the OS. mcap's Writer wraps a raw file in its
    own BufferedWriter (whose tail a SIGKILL would lose); an object that is not a RawIOBase it uses as is."""

    def __init__(self, path: Path):
        self._f = open(path, "wb", buffering=0)

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = self._f.write(view)
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def close(self) -> None:
        self._f.close()


class _Checked(_WriteThrough):
    """The file as foxglove-sdk's writer sees it: the first OSError (a full disk) is kept, so the recorder
    raises it with its cause and path (the writer itself would log a line per message and raise a bare
    'attempted another write after a write method failed' at close)."""

    def __init__(self, path: Path):
        super().__init__(path)
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return super().write(data)
        except OSError as e:
            self.error = self.error or e
            raise


def _logger(channel):
    """log(payload bytes, log_time ns) on a foxglove-sdk channel: its compiled base channel's where the
    SDK has one (0.30), else the public method."""
    base = getattr(channel, "base", None)
    if base is not None and callable(getattr(base, "log", None)):
        return base.log  # (data, log_time[, sink_id])
    return lambda data, t: channel.log(data, log_time=t)


class McapRecorder:
    """Frames (python-can messages) in, an MCAP with /can and the decoded topics out."""

    def __init__(self, path: str | Path | None, n_joints: int, param_values: dict[str, float] | None = None,
                 chunk_size: int = CHUNK_BYTES, metadata: dict[str, str] | None = None):
        self.path = Path(path) if path is not None else None
        self.n = n_joints
        self.names = [f"joint{j}" for j in range(1, n_joints + 1)]
        self.pv = P.defaults(n_joints)
        self.pv.update(param_values or {})
        import foxglove  # here, not at import: a process that only forks a recorder never loads it
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        # a failed write is raised here with its cause (_Checked); the SDK would also log each message it
        # then drops, with a Python traceback in the line
        logging.getLogger("foxglove.log_sink_set").setLevel(logging.ERROR)
        # a context of its own: no other sink sees these channels, none of its sees ours (a live view has
        # a context of its own too: hil_sim.recorder); zstd on this thread only (the loop has the other core)
        self._ctx = foxglove.Context()
        self._file = None
        self.w = None
        if path is not None:  # None: no file, the channels only (a live view)
            self._file = _Checked(self.path)  # opened here: a bad path is an OSError that names it
            self.w = foxglove.open_mcap(self._file, context=self._ctx, writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd, chunk_size=chunk_size, compression_threads=0, profile=""))
            if metadata:
                # how to rebuild this run (jointctl replay --offline reads it): before any chunk
                self.w.write_metadata("hil_sim.run", {k: str(v) for k, v in metadata.items()})
        self.ch = {}
        self._log = {}
        for topic, schema in SCHEMAS.items():
            self.add_channel(topic, "json", foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                                            data=json.dumps(schema, sort_keys=True).encode()))
        self.contact_limits: dict[str, tuple[float, float]] = {}  # name: (transient, quasi-static) N
        self._truth_heads: dict[str, tuple[bytes, bytes]] = {}  # a contact's fixed text in /sim/truth, by name
        self.closed = False
        self._telem: dict[int, dict] = {}
        self._phase_accel = False
        self._pending_writes: dict[int, tuple[str, float]] = {}
        self._contact: dict | None = None  # a TELEM_CONTACT waiting for its TELEM_CONTACT_FORCE
        self.ids = {name: protocol.codec(name).frame_id for name in ("TELEM_STATE", "TELEM_EVENT", "TELEM_CONTACT",
                                                                     "TELEM_CONTACT_FORCE", "PARAM_REQ",
                                                                     "PARAM_RESP")}
        self.telem_joint = {protocol.joint_frame("TELEM_JOINT", j).frame_id: j - 1 for j in range(1, n_joints + 1)}
        self._decoded = frozenset(self.telem_joint) | frozenset(self.ids.values())  # IDs with decoded topics
        self.messages = 0

    def add_channel(self, topic: str, message_encoding: str, schema) -> None:
        import foxglove
        self.ch[topic] = foxglove.Channel(topic, message_encoding=message_encoding, context=self._ctx, schema=schema)
        self._log[topic] = _logger(self.ch[topic])

    def wants(self, topic: str, t_s: float) -> bool:
        """Whether a message on topic at t_s goes anywhere (what goes nowhere is not even formatted): here,
        into the file, or to another sink of the context; a subclass with a live view adds its own."""
        return self.w is not None or self.ch[topic].has_sinks()

    def _put(self, topic: str, t_s: float, payload: str) -> None:
        self._put_bytes(topic, t_s, payload.encode())

    def _put_bytes(self, topic: str, t_s: float, payload: bytes) -> None:
        # sequence: per channel, from 1; publish time = log time. The channel's compiled `base.log` takes
        # bytes as they are (Channel.log only checks the type first: 1 us of each of 12k messages a second)
        self._log[topic](payload, int(round(t_s * 1e9)))
        if self._file is not None and self._file.error is not None:
            raise self._file.error
        self.messages += 1

    # ---- the bus tap
    def frame(self, msg: can.Message, channel: str = "hil") -> None:
        self.record_frames(((msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_fd,
                             bool(msg.bitrate_switch), msg.is_remote_frame, msg.is_error_frame, msg.dlc,
                             bytes(msg.data)),), channel)

    def record_frames(self, frames, channel: str = "hil") -> None:
        """Frames given as their fields, (t_s, id, ext, fd, brs, remote, error, dlc, data) each, in order:
        each into /can and its decoded topics, as `frame` records a python-can message. Whether /can goes
        anywhere is asked once for the batch (a bus's run: under a millisecond of frames), and where only
        the file takes it, each goes straight to the channel's writer (_direct)."""
        if not frames:
            return
        can_wanted, decoded = self.wants("/can", frames[0][0]), self._decoded
        log = self._direct("/can") if can_wanted else None
        logged = 0
        for t, fid, ext, fd, brs, remote, error, dlc, data in frames:
            if can_wanted:
                payload = fields_json_bytes(float(t), fid, ext, fd, brs, remote, error, dlc, data, channel)
                if log is not None:
                    log(payload, int(round(t * 1e9)))
                    logged += 1
                else:
                    self._put_bytes("/can", t, payload)
            if fid in decoded and not (ext or error or remote):
                self._decode(t, fid, data)
        if logged:
            self._logged(logged)

    def _direct(self, topic: str):
        """log(payload, log time ns) of topic's channel, for a batch that goes where _put_bytes would put
        each of its messages; None: through _put_bytes one by one (a subclass with a sink of its own)."""
        return self._log[topic]

    def _logged(self, count: int) -> None:
        """After count messages went straight to a channel (_direct): as _put_bytes after each."""
        self.messages += count
        if self._file is not None and self._file.error is not None:
            raise self._file.error

    def _decode(self, t: float, fid: int, data: bytes) -> None:
        """The decoded topics of a standard data frame with one of the telemetry's or the parameter
        service's IDs (self._decoded)."""
        try:
            if fid in self.telem_joint:
                self._on_telem_joint(t, self.telem_joint[fid], protocol.codec_for_id(fid).decode(data))
            elif fid == self.ids["TELEM_STATE"]:
                self._on_telem_state(t, protocol.codec_for_id(fid).decode(data))
            elif fid == self.ids["TELEM_EVENT"]:
                self._on_event(t, protocol.codec_for_id(fid).decode(data))
            elif fid == self.ids["TELEM_CONTACT"]:
                v = protocol.codec_for_id(fid).decode(data)
                self._contact = v
            elif fid == self.ids["TELEM_CONTACT_FORCE"] and self._contact is not None:
                c, v = self._contact, protocol.codec_for_id(fid).decode(data)
                self._contact = None
                force = [v["FORCE_X"], v["FORCE_Y"], v["FORCE_Z"]]
                self.on_contact(t, c, force)
                if c["REPEAT"]:
                    return  # a repeat for late listeners: already recorded
                self._put("/firmware/contact", t, json.dumps({
                    "t_s": t, "link": c["LINK"], "candidate_links": [k + 1 for k in range(7) if c["CANDIDATES"] >> k & 1],
                    "point_m": [c["POINT_X"], c["POINT_Y"], c["POINT_Z"]], "force_N": force,
                    "force_norm_N": sum(x * x for x in force) ** 0.5, "misfit_Nm": v["MISFIT"], "age_ticks": c["AGE"]}))
            elif fid == self.ids["PARAM_REQ"]:
                v = protocol.codec_for_id(fid).decode(data)
                if v["OP"] == protocol.ParamOp.WRITE and v["INDEX"] in P.BY_INDEX:
                    self._pending_writes[v["SEQ"]] = (P.BY_INDEX[v["INDEX"]].name, v["VALUE"])
            elif fid == self.ids["PARAM_RESP"]:
                v = protocol.codec_for_id(fid).decode(data)
                w = self._pending_writes.pop(v["SEQ"], None)  # only writes are pending
                if w and v["STATUS"] == protocol.Status.OK and P.BY_NAME[w[0]].index == v["INDEX"]:
                    self.pv[w[0]] = w[1]
        except protocol.ProtocolError:
            pass  # a bad frame is still in /can, raw; it just has no decoded view

    def _on_telem_state(self, t: float, v: dict) -> None:
        self._phase_accel = bool(v["PHASE_ACCEL"])
        self._put("/firmware/state", t, json.dumps({
            "t_s": t, "state": _STATE.get(v["STATE"], str(v["STATE"])),
            "fault_code": _FAULT.get(v["FAULT_CODE"], str(v["FAULT_CODE"])), "fault_joint": v["FAULT_JOINT"],
            "collision_joint": v["COLLISION_JOINT"], "contact_mask": v["CONTACT_MASK"],
            "collision_mask": v["COLLISION_MASK"], "isolated_link": v["ISOLATED_LINK"],
            "strategy": _STRATEGY.get(v["STRATEGY"], str(v["STRATEGY"]))}))

    def _on_event(self, t: float, v: dict) -> None:
        self._put("/firmware/events", t, json.dumps({
            "t_s": t, "tick": v["TICK"], "event": _EVENT.get(v["EVENT"], str(v["EVENT"])),
            "state": _STATE.get(v["STATE"], str(v["STATE"])), "code": _FAULT.get(v["CODE"], str(v["CODE"])),
            "joint": v["JOINT"], "isolated_link": v["ISOLATED_LINK"]}))

    def _on_telem_joint(self, t: float, j: int, v: dict) -> None:
        self._telem[j] = v
        if len(self._telem) < self.n:
            return
        rows = [self._telem[k] for k in range(self.n)]
        self._telem = {}
        sec = int(t)
        self._put("/joint_states", t, json.dumps({
            "timestamp": {"sec": sec, "nsec": int(round((t - sec) * 1e9))}, "name": self.names,
            "position": [r["Q"] for r in rows], "velocity": [r["DQ"] for r in rows],
            "effort": [r["TAU_J"] for r in rows]}))
        phase = "accel" if self._phase_accel else "nominal"
        self._put("/firmware/residuals", t, json.dumps({
            "t_s": t, "r_Nm": [r["RESIDUAL"] for r in rows],
            "contact_threshold_Nm": P.per_joint(self.pv, f"contact_{phase}_Nm", self.n),
            "collision_threshold_Nm": P.per_joint(self.pv, f"collision_{phase}_Nm", self.n),
            "phase": "accelerating" if self._phase_accel else "nominal"}))

    def on_contact(self, t_s: float, contact: dict, force_N: list[float]) -> None:
        """Each identification the firmware sends (TELEM_CONTACT, REPEAT or not, with its force): for a
        subclass that draws it."""

    # ---- ground truth from the plant
    def truth(self, t_s: float, tau_ext_Nm, contacts, q_rad=None) -> None:
        """The tick's /sim/truth: forces and torques to the micro-unit (N, Nm), angles to the nano-radian.
        Formatted by hand (it runs every tick): the JSON json.dumps would write, without its spaces."""
        if not self.wants("/sim/truth", t_s):
            return
        parts = [b'{"t_s":%a,"tau_ext_Nm":[%s],"contacts":[' % (float(t_s), _floats(tau_ext_Nm, 6))]
        for i, c in enumerate(contacts):
            head = self._truth_heads.get(c.name)
            if head is None:
                head = self._truth_heads[c.name] = (
                    b'{"name":%s,"link":%d,"force_N":[' % (json.dumps(c.name).encode(), c.link),
                    b'' if c.name not in self.contact_limits else b',"limit_transient_N":%s,"limit_quasi_static_N":%s'
                    % tuple(json.dumps(float(x)).encode() for x in self.contact_limits[c.name]))
            parts.append(b'%s%s%s],"force_mag_N":%s,"in_contact":%s%s}' % (
                b',' if i else b'', head[0], _floats(c.force_N, 6), _floats((c.force_mag_N,), 6),
                b'true' if c.in_contact else b'false', head[1]))
        parts.append(b']}' if q_rad is None else b'],"q_rad":[%s]}' % _floats(q_rad, 9))
        self._put_bytes("/sim/truth", t_s, b''.join(parts))

    def bus_stats(self, t_s: float, stats: dict) -> None:
        self._put("/bus/stats", t_s, json.dumps(dict(t_s=t_s, **stats)))

    def injected_fault(self, entry: dict) -> None:
        self._put("/sim/faults", entry["t_s"], json.dumps(entry))

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.w is None:
                return
            try:
                self.w.close()
            except RuntimeError:
                if self._file.error is None:
                    raise
            finally:
                self._file.close()
            if self._file.error is not None:
                raise self._file.error



def read_messages(path: str | Path):
    """Every complete message of a recording, also of one whose writer was killed (no footer)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader
    out = []
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                out.append((channel.topic, message.log_time, message.data))
        except (McapError, EOFError):  # a truncated tail (no footer, a partial chunk) ends the iteration
            pass
    return out
