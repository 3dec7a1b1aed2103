"""The receiver side of the E2E rules in e2e.py: monitors of protected streams, compiled so that the
firmware's and the joint modules' receive kernels judge frames in place."""
from __future__ import annotations

import numpy as np

from arm_description.jit import njit

from .e2e import ALIVE_MODULO, E2eResult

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
