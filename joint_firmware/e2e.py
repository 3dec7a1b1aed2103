"""End-to-end protection of safety-relevant frames (sensor, aux, command).

Rules (protocol version 1):
- ALIVE is a 4-bit counter, +1 per frame sent, modulo 16. The receiver accepts
  a counter that advanced by 1 to `max_delta` (AUTOSAR E2E's MaxDeltaCounter:
  "OK, some lost"): the frame's data is used and the frames in between are
  counted as lost. A repeated counter, or one beyond `max_delta`, is rejected
  (the next frame is judged against it: the receiver resynchronises).
- CRC is the last payload byte: CRC-8/SAE-J1850 (poly 0x1D, init 0xFF,
  xorout 0xFF, not reflected; check value 0x4B over b"123456789"), computed
  over the 11-bit CAN ID as two bytes little-endian followed by every payload
  byte before the CRC byte.

The receiver's judgement (the compiled monitors, E2eMonitor) is in e2e_monitor.py: this module has no
compiled code, so that the host tools, which only build and check frames, start without numba.
"""
from __future__ import annotations

import enum

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
ALIVE_MODULO = 16


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _make_table(CRC8_POLY)


def crc8_update(state: int, data: bytes | bytearray | memoryview) -> int:
    """Feed bytes into a running (not yet final-XORed) CRC-8/SAE-J1850 state."""
    table = CRC8_TABLE
    for b in data:
        state = table[state ^ b]
    return state


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of `data` (check value 0x4B for b"123456789")."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOROUT


def id_prefix(arbitration_id: int) -> bytes:
    """The two bytes the CRC covers before the payload: 11-bit ID, little-endian."""
    return bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0x07))


def frame_crc(arbitration_id: int, payload_without_crc: bytes | bytearray | memoryview) -> int:
    """CRC byte of a protected frame: over id_prefix(ID) + payload before the CRC byte."""
    state = crc8_update(CRC8_INIT, id_prefix(arbitration_id))
    return crc8_update(state, payload_without_crc) ^ CRC8_XOROUT


class E2eResult(enum.IntEnum):
    OK = 0
    CRC = 1
    COUNTER_REPEATED = 2
    COUNTER_SKIPPED = 3  # the counter jumped by more than max_delta
    LENGTH = 4
    MISSING = 5  # no frame when one was due (reported by the owner, e.g. a JOINT_AUX period without one)
    OK_SOME_LOST = 6  # accepted: the counter advanced by 2..max_delta, the frames in between were lost

    @property
    def accepted(self) -> bool:
        return self is E2eResult.OK or self is E2eResult.OK_SOME_LOST




class AliveCounterTx:
    """Sender side: the next ALIVE value, 0..15, +1 per frame sent."""

    __slots__ = ("value",)

    def __init__(self) -> None:
        self.value = 0

    def next(self) -> int:
        v = self.value
        self.value = (v + 1) % ALIVE_MODULO
        return v
