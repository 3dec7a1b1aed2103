"""Compiled frame packing and unpacking with the E2E CRC, from layouts read out of the DBC.

`Layout.of(frame, signals)` takes a frame's signals, in the order a caller keeps their values, from
protocol.py's codecs (which cantools builds from the DBC): start bit, length, signedness, scale,
offset, range. `pack` turns an array of physical values into the payload bytes (raw = round((x -
offset) / scale), clipped into the signal's range, two's complement for signed fields, little-endian
bit order) and writes the CRC-8/SAE-J1850 byte of a protected frame; `unpack` checks length and CRC
and returns the physical values. Both give the same bytes and values as the generated codecs (tests/
test_protocol.py checks every frame of the DBC), so a kernel that packs a tick's frames in one call
(the joint modules' sensor frames) stays on the wire format of the DBC.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arm_description.jit import njit

from . import e2e, protocol

CRC8_TABLE = np.array(e2e.CRC8_TABLE, dtype=np.int64)

# columns of Layout.li / Layout.lf
START, LENGTH, SIGNED = range(3)
SCALE, OFFSET, MIN, MAX = range(4)
# unpack results
OK, BAD_LENGTH, BAD_CRC = range(3)
# a frame as an array row (the lockstep loop's bus hands frames over this way, no python-can message in
# between): int64 columns ID (-1: not a data frame, e.g. an error frame), extended, FD, bit-rate switch,
# error-state indicator, remote, DLC, data length, the bus's sequence number; the payload in a uint8 row
ROW_FID, ROW_EXT, ROW_FD, ROW_BRS, ROW_ESI, ROW_REMOTE, ROW_DLC, ROW_N, ROW_SEQ = range(9)
ROW_COLS = 9


@dataclass(frozen=True)
class Layout:
    """The signals of one frame, in a chosen order, as two flat arrays for the kernels."""

    name: str
    frame_id: int
    length: int
    protected: bool
    crc_state: int  # the CRC-8 state after the two ID bytes
    signals: tuple[str, ...]
    li: np.ndarray  # (k, 3) int64: start bit, length, signed
    lf: np.ndarray  # (k, 4) float64: scale, offset, minimum, maximum

    @staticmethod
    def of(frame: str, signals: tuple[str, ...] | list[str] | None = None) -> "Layout":
        c = protocol.codec(frame)
        infos = [s for s in c.signals if s.name != "CRC"]
        names = tuple(s.name for s in infos) if signals is None else tuple(signals)
        by = {s.name: s for s in infos}
        li = np.zeros((len(names), 3), dtype=np.int64)
        lf = np.zeros((len(names), 4))
        for k, name in enumerate(names):
            s = by.get(name)
            if s is None:
                raise KeyError(f"{frame} has no signal {name!r} (signals: {', '.join(by)})")
            if s.is_float:
                raise ValueError(f"{frame}.{name}: float signals are not packed by the kernels")
            li[k] = (s.start, s.length, int(s.is_signed))
            lf[k] = (s.scale, s.offset, s.minimum, s.maximum)
        state = e2e.crc8_update(e2e.CRC8_INIT, e2e.id_prefix(c.frame_id))
        return Layout(frame, c.frame_id, c.length, c.protected, state, names, li, lf)


@njit
def crc8(state, data, n):
    """The final CRC-8/SAE-J1850 of data[:n], continuing a running state."""
    for i in range(n):
        state = CRC8_TABLE[state ^ data[i]]
    return state ^ 0xFF


@njit
def pack(li, lf, length, protected, crc_state, phys, out):
    """Payload bytes of one frame into out[:length] (the rest of out is left alone). A value outside its
    signal's range goes at the bound, NaN as 0: returns the mask of the signals so clipped (bit k for
    the k-th), for the caller to count, never to raise."""
    for i in range(length):
        out[i] = 0
    clipped = 0
    for k in range(li.shape[0]):
        x = phys[k]
        if x != x:
            x = 0.0
            clipped |= 1 << k
        if x < lf[k, MIN]:
            x = lf[k, MIN]
            clipped |= 1 << k
        elif x > lf[k, MAX]:
            x = lf[k, MAX]
            clipped |= 1 << k
        off = lf[k, OFFSET]
        raw = round((x - off) / lf[k, SCALE]) if off != 0.0 else round(x / lf[k, SCALE])
        nbits = li[k, LENGTH]
        if li[k, SIGNED] != 0 and raw < 0:
            raw += 1 << nbits
        bit = li[k, START]
        for b in range(nbits):
            if (raw >> b) & 1:
                out[(bit + b) >> 3] |= 1 << ((bit + b) & 7)
    if protected:
        out[length - 1] = crc8(crc_state, out, length - 1)
    return clipped


@njit
def unpack(li, lf, length, protected, crc_state, data, n, phys):
    """Physical values of one frame's signals into phys; OK, BAD_LENGTH or BAD_CRC."""
    if n != length:
        return BAD_LENGTH
    if protected and crc8(crc_state, data, length - 1) != data[length - 1]:
        return BAD_CRC
    for k in range(li.shape[0]):
        nbits = li[k, LENGTH]
        bit = li[k, START]
        raw = 0
        for b in range(nbits):
            if (data[(bit + b) >> 3] >> ((bit + b) & 7)) & 1:
                raw |= 1 << b
        if li[k, SIGNED] != 0 and raw >= (1 << (nbits - 1)):
            raw -= 1 << nbits
        phys[k] = raw * lf[k, SCALE] + lf[k, OFFSET]
    return OK


@njit
def put_rows(ids_out, len_out, fd_out, data_out, start, ids, rows, fd):
    """Append packed frames (one payload row each, IDs ids) to a tick's frame rows from row start on;
    returns the new count."""
    k = rows.shape[0]
    w = rows.shape[1]
    for r in range(k):
        ids_out[start + r] = ids[r]
        len_out[start + r] = w
        fd_out[start + r] = fd
        for b in range(w):
            data_out[start + r, b] = rows[r, b]
    return start + k
