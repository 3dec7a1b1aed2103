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
"""
from __future__ import annotations

import enum

import numpy as np

from arm_description.jit import njit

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


# A bank of receiver monitors is one int64 array, a row per stream, so that the firmware's and the
# joint modules' compiled receive paths judge frames in place; E2eMonitor is a named view of one row.
M_LAST, M_CBAD, M_TRIP, M_LERR, M_LOST, M_LIMIT, M_DELTA, M_COUNTS = range(8)  # M_LAST -1: not synchronised
M_COLS = M_COUNTS + len(E2eResult)
# the results as plain ints for the kernels
R_OK, R_CRC, R_REPEATED, R_SKIPPED, R_LENGTH, R_MISSING, R_OK_SOME_LOST = (int(r) for r in E2eResult)


@njit
def monitor_report(m, row, result):
    """One cycle's outcome of stream `row`; returns it."""
    m[row, M_COUNTS + result] += 1
    if result == R_OK or result == R_OK_SOME_LOST:
        m[row, M_CBAD] = 0
    else:
        m[row, M_CBAD] += 1
        m[row, M_LERR] = result
        if m[row, M_CBAD] >= m[row, M_LIMIT]:
            m[row, M_TRIP] = 1
    return result


@njit
def monitor_accept(m, row, counter):
    """Judge the counter of a frame whose CRC and length already passed; returns the E2eResult."""
    last = m[row, M_LAST]
    m[row, M_LAST] = counter
    delta = (counter - last) % ALIVE_MODULO
    # one call below with a typed result: a literal per branch would compile monitor_report once per value
    result = np.int64(R_OK)
    if last < 0 or delta == 1:
        result = np.int64(R_OK)  # the first frame synchronises
    elif delta == 0:
        result = np.int64(R_REPEATED)
    elif delta <= m[row, M_DELTA]:
        m[row, M_LOST] += delta - 1
        result = np.int64(R_OK_SOME_LOST)
    else:
        result = np.int64(R_SKIPPED)
    return monitor_report(m, row, result)


@njit
def monitor_reset(m, row):
    m[row, M_LAST] = -1
    m[row, M_CBAD] = 0
    m[row, M_TRIP] = 0
    m[row, M_LERR] = 0


def monitor_bank(streams: int, limit: int, max_delta: int = 1) -> tuple[np.ndarray, list["E2eMonitor"]]:
    """The array of `streams` monitors and a view of each row."""
    bank = np.zeros((streams, M_COLS), dtype=np.int64)
    return bank, [E2eMonitor(limit, max_delta, bank, k) for k in range(streams)]


def _column(col: int, kind=int):
    def get(self):
        return kind(self._m[self._row, col])

    def put(self, value):
        self._m[self._row, col] = int(value)
    return property(get, put)


class E2eMonitor:
    """Receiver side of one protected stream (one sender, one frame ID).

    Each cycle the owner reports exactly one outcome: a frame's counter via
    `accept_counter`, or a rejected/missing frame via `report`. After
    `limit` consecutive bad or missing cycles `tripped` becomes True; it stays
    True until `reset()` (the latch: whether its cause is still there is
    `consecutive_bad > 0`, the last outcome was bad). The first frame after
    construction or reset synchronises the counter without judging it.
    `max_delta` (1 to 15) is the largest counter step accepted; `lost` counts
    the frames such steps skipped. The state is a row of a bank (`monitor_bank`),
    or of its own one-row bank.
    """

    __slots__ = ("_m", "_row")

    limit = _column(M_LIMIT)
    consecutive_bad = _column(M_CBAD)
    tripped = _column(M_TRIP, bool)
    last_error = _column(M_LERR, E2eResult)
    lost = _column(M_LOST)

    def __init__(self, limit: int, max_delta: int = 1, bank: np.ndarray | None = None, row: int = 0) -> None:
        if bank is None:
            bank, row = np.zeros((1, M_COLS), dtype=np.int64), 0
        self._m, self._row = bank, row
        self.limit = int(limit)
        self.max_delta = max_delta
        self.reset()

    @property
    def max_delta(self) -> int:
        return int(self._m[self._row, M_DELTA])

    @max_delta.setter
    def max_delta(self, value: int) -> None:
        if not 1 <= int(value) < ALIVE_MODULO:
            raise ValueError(f"max_delta {value}: allowed 1 to {ALIVE_MODULO - 1}")
        self._m[self._row, M_DELTA] = int(value)

    @property
    def last_counter(self) -> int | None:
        v = int(self._m[self._row, M_LAST])
        return None if v < 0 else v

    @property
    def counts(self) -> dict[E2eResult, int]:
        """Outcomes so far by kind (a snapshot)."""
        row = self._m[self._row]
        return {r: int(row[M_COUNTS + r]) for r in E2eResult}

    def reset(self) -> None:
        monitor_reset(self._m, self._row)

    def accept_counter(self, counter: int) -> E2eResult:
        """Judge a frame whose CRC and length already passed."""
        return E2eResult(monitor_accept(self._m, self._row, int(counter)))

    def report(self, result: E2eResult) -> E2eResult:
        return E2eResult(monitor_report(self._m, self._row, int(result)))
