"""Send, wait for the answer with the same sequence number, retry: the one layer over the pure builders.

Also collects telemetry (TELEM_STATE, TELEM_JOINT_j) for status and monitor views.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import can

from joint_firmware import protocol

from . import builders
from joint_firmware.protocol import Status

HOST_RESP = protocol.codec("HOST_RESP")
PARAM_RESP = protocol.codec("PARAM_RESP")
TELEM_STATE = protocol.codec("TELEM_STATE")
TELEM_EVENT = protocol.codec("TELEM_EVENT")
TELEM_CONTACT, TELEM_CONTACT_FORCE = protocol.codec("TELEM_CONTACT"), protocol.codec("TELEM_CONTACT_FORCE")
TELEM_JOINT_IDS = {protocol.joint_frame("TELEM_JOINT", j).frame_id: j for j in range(1, protocol.MAX_JOINTS + 1)}


class NoAnswer(Exception):
    """No response with our sequence number within timeout x (retries + 1)."""


@dataclass
class Telemetry:
    state: dict | None = None
    joints: dict[int, dict] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)
    frames: int = 0
    contact: dict | None = None  # the last identification heard (TELEM_CONTACT, then its TELEM_CONTACT_FORCE)

    def take(self, msg: can.Message) -> None:
        self.frames += 1
        fid = msg.arbitration_id
        try:
            if fid == TELEM_STATE.frame_id:
                self.state = TELEM_STATE.decode(msg.data)
            elif fid in TELEM_JOINT_IDS:
                self.joints[TELEM_JOINT_IDS[fid]] = protocol.codec_for_id(fid).decode(msg.data)
            elif fid == TELEM_EVENT.frame_id:
                self.events.append(TELEM_EVENT.decode(msg.data))
            elif fid == TELEM_CONTACT.frame_id:
                self.contact = dict(TELEM_CONTACT.decode(msg.data))
            elif fid == TELEM_CONTACT_FORCE.frame_id and self.contact is not None:
                self.contact.update(TELEM_CONTACT_FORCE.decode(msg.data))
        except protocol.ProtocolError:
            pass  # a damaged telemetry frame is not an answer; the next one will be


class HostClient:
    def __init__(self, bus: can.BusABC, timeout_s: float = 0.5, retries: int = 2):
        self.bus = bus
        self.timeout = timeout_s
        self.retries = retries
        self.seq = int(time.monotonic() * 1000) & 0xFF  # fresh per invocation, so stale answers do not match
        self.alive = (self.seq * 7) & 0x0F  # the E2E counter of this client's requests
        self.telemetry = Telemetry()
        self.on_frame = None  # called with every frame heard while awaiting an answer (a monitor's accounting)

    def next_seq(self) -> int:
        s = self.seq
        self.seq = (self.seq + 1) & 0xFF
        return s

    def _await(self, codec, seq: int, key: str, value: int, deadline: float) -> dict | None:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            msg = self.bus.recv(timeout=left)
            if msg is None:
                return None
            if self.on_frame is not None:
                self.on_frame(msg)
            if msg.arbitration_id == codec.frame_id and not msg.is_extended_id:
                try:
                    v = codec.decode(msg.data)  # checks the CRC: a damaged answer is no answer
                except protocol.ProtocolError:
                    continue
                if v["SEQ"] == seq and v[key] == value:
                    return v
            else:
                self.telemetry.take(msg)

    def request(self, build, is_param: bool = False) -> dict:
        """build(seq) -> can.Message; returns the decoded response (HOST_RESP or PARAM_RESP), matched by
        sequence number and command (a parameter's by sequence number and index). Each send, a retry too,
        carries the next value of this client's ALIVE counter."""
        seq = self.next_seq()
        msg = build(seq)
        req = protocol.codec_for_id(msg.arbitration_id).decode(msg.data)
        codec, key = (PARAM_RESP, "INDEX") if is_param else (HOST_RESP, "CMD_ID")
        value = req[key]
        for _ in range(self.retries + 1):
            self.bus.send(builders.restamp(msg, self.alive))
            self.alive = (self.alive + 1) & 0x0F
            v = self._await(codec, req["SEQ"], key, value, time.monotonic() + self.timeout)
            if v is not None:
                return v
        raise NoAnswer(seq)

    def gather_telemetry(self, seconds: float = 1.0) -> Telemetry:
        """One full telemetry set: from a TELEM_STATE to the next one (all TELEM_JOINT_j come in between),
        or what arrived before `seconds` ran out."""
        deadline = time.monotonic() + seconds
        tel = self.telemetry
        tel.state, tel.joints, tel.contact = None, {}, None
        first = None
        while time.monotonic() < deadline:
            msg = self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            if msg is None:
                break
            if msg.arbitration_id == TELEM_STATE.frame_id and first is not None and tel.joints:
                tel.take(msg)
                break
            tel.take(msg)
            if tel.state is not None and first is None:
                first = tel.state
        return tel


def status_text(status: int) -> str:
    return protocol.choices("HOST_RESP", "STATUS").get(status, str(status))


def is_ok(resp: dict) -> bool:
    return resp["STATUS"] == Status.OK
