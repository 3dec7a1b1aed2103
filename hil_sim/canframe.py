"""Bit-exact length of a CAN frame on the wire (ISO 11898-1:2015), classic and FD.

`frame_bits(msg)` returns (nominal-rate bits, data-rate bits) for one frame, SOF
through the 3-bit intermission, from the frame's actual bit stream:

- classic (11- or 29-bit ID, data or remote): SOF, arbitration and control
  fields, data, CRC-15 computed over those bits; dynamic stuff bits counted on
  that stream from SOF through the last CRC bit; then CRC delimiter, ACK slot,
  ACK delimiter, 7 EOF and 3 intermission bits. An 8-byte 11-bit frame is
  111 bits unstuffed and at most 135 with stuffing.
- FD (ISO CRC): SOF ... BRS, ESI, DLC, data with dynamic stuffing (no dynamic
  stuff bit after the last data bit: the fixed one takes its place); the CRC
  field with its stuff count (3-bit Gray code + parity) and CRC-17 (<= 16 data
  bytes) or CRC-21, coded with fixed stuff bits (one before the stuff count,
  then one after every 4 bits: 6 for CRC-17, 7 for CRC-21), so the CRC's value
  never changes the length; CRC delimiter, ACK, EOF, intermission.
  With bit-rate switch the data phase runs from ESI through the CRC delimiter
  (the switch happens at the sample points of BRS and of the CRC delimiter;
  we count those two bits whole in the nominal and data phase respectively).

The count is one compiled kernel (`bits_of_frame`) that walks the frame's bit
stream once, bit by bit: the stuffing state (last bit, run length) and the
CRC-15 run together over SOF through the last data bit, then the stuffer
continues over the CRC. Part of the bus timing model's compiled hot path.
"""
from __future__ import annotations

import can
import numpy as np

from arm_description.jit import njit

_CRC15_POLY = 0x4599
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
TAIL_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
IFS_BITS = 3
ERROR_FRAME_BITS = 6 + 8  # error flag (the receivers' flags overlap) + error delimiter


@njit
def crc15_step(bit, crc):
    """One bit (MSB first) into a CRC-15/CAN (poly 0x4599, init 0)."""
    fb = bit ^ ((crc >> 14) & 1)
    crc = (crc << 1) & 0x7FFF
    return crc ^ _CRC15_POLY if fb else crc


@njit
def _feed(bit, last, run, crc, with_crc):
    """One bit through the stuffer (and the CRC-15): (last, run, crc, stuff bits inserted after it).

    Stuffing starts at SOF (run 0 before it); after five equal bits a complementary stuff bit is
    inserted, which starts the next run."""
    if with_crc:
        crc = crc15_step(bit, crc)
    if run > 0 and bit == last:
        run += 1
    else:
        last, run = bit, 1
    if run == 5:
        return 1 - last, 1, crc, 1
    return last, run, crc, 0


def crc15(value: int, nbits: int) -> int:
    """CRC-15/CAN of the nbits-long bit string `value` (any length, MSB first), by the kernel's step."""
    crc = 0
    for i in range(nbits - 1, -1, -1):
        crc = crc15_step((value >> i) & 1, crc)
    return crc


@njit
def fd_code(n_bytes):
    """(padded FD payload length, its DLC code) for n_bytes of data; (-1, -1) beyond 64."""
    for code in range(16):
        if _FD_LENGTHS[code] >= n_bytes:
            return _FD_LENGTHS[code], code
    return -1, -1


@njit
def bits_of_frame(fid, extended, remote, fd, brs, esi, dlc, data, n):
    """(bits at the nominal rate, bits at the data rate) of one frame, SOF through intermission.

    data[:n] are the payload bytes (an FD payload is padded with 0x00 to its FD length; the padding
    value is the sender's choice); dlc is the classic frame's DLC as sent (9..15 mean 8 bytes)."""
    # typed, not literals: a literal argument compiles the callee (_feed) once more for its literal type
    last, run, crc, stuffed = np.int64(1), np.int64(0), np.int64(0), np.int64(0)
    if not fd:
        rtr = 1 if remote else 0
        if remote:
            n = 0
        if extended:
            # SOF, base ID (11), SRR=1, IDE=1, ID extension (18), RTR, r1, r0, DLC
            head = (((fid >> 18) & 0x7FF) << 27) | (3 << 25) | ((fid & 0x3FFFF) << 7) | (rtr << 6) | dlc
            head_bits = 1 + 11 + 2 + 18 + 1 + 2 + 4
        else:
            # SOF, ID (11), RTR, IDE=0, r0, DLC
            head = ((fid & 0x7FF) << 7) | (rtr << 6) | dlc
            head_bits = 1 + 11 + 1 + 1 + 1 + 4
        for i in range(head_bits - 1, -1, -1):
            last, run, crc, k = _feed((head >> i) & 1, last, run, crc, np.bool_(True))
            stuffed += k
        for b in range(n):
            byte = data[b]
            for i in range(7, -1, -1):
                last, run, crc, k = _feed((byte >> i) & 1, last, run, crc, np.bool_(True))
                stuffed += k
        value = crc
        for i in range(14, -1, -1):  # the CRC's own bits are stuffed too
            last, run, crc, k = _feed((value >> i) & 1, last, run, crc, np.bool_(False))
            stuffed += k
        return head_bits + 8 * n + 15 + stuffed + TAIL_BITS, 0
    length, code = fd_code(n)
    if extended:
        # SOF, base ID, SRR=1, IDE=1, ID extension, RRS=0, FDF=1, res=0 (then BRS)
        arb = (((fid >> 18) & 0x7FF) << 23) | (3 << 21) | ((fid & 0x3FFFF) << 3) | 2
        arb_bits = 1 + 11 + 2 + 18 + 3
    else:
        # SOF, ID, RRS=0, IDE=0, FDF=1, res=0 (then BRS)
        arb = ((fid & 0x7FF) << 4) | 2
        arb_bits = 1 + 11 + 4
    for i in range(arb_bits - 1, -1, -1):
        last, run, crc, k = _feed((arb >> i) & 1, last, run, crc, np.bool_(False))
        stuffed += k
    s_arb = stuffed
    # BRS, ESI, DLC, data: dynamically stuffed, but no stuff bit after the very last bit (the fixed
    # stuff bit before the CRC field takes its place): every bit but the last is counted
    head = ((1 if brs else 0) << 5) | ((1 if esi else 0) << 4) | code
    rest_bits = 6 + 8 * length
    s_rest = 0
    for p in range(rest_bits - 1):
        if p < 6:
            bit = (head >> (5 - p)) & 1
        else:
            q = p - 6
            byte = data[q >> 3] if (q >> 3) < n else 0
            bit = (byte >> (7 - (q & 7))) & 1
        last, run, crc, k = _feed(bit, last, run, crc, np.bool_(False))
        s_rest += k
    crc_field = (4 + 17 + 6) if length <= 16 else (4 + 21 + 7)  # stuff count + CRC + fixed stuff bits
    if brs:
        # nominal: SOF..BRS (+ stuff bits before BRS) and ACK..intermission; data: ESI..CRC delimiter
        # (a stuff bit right after BRS is sent at the data rate; s_rest counts it with the data phase)
        return arb_bits + s_arb + 1 + (TAIL_BITS - 1), (rest_bits - 1) + s_rest + crc_field + 1
    return arb_bits + s_arb + rest_bits + s_rest + crc_field + TAIL_BITS, 0


def fd_length(n_bytes: int) -> int:
    """The FD payload length a frame of n_bytes occupies (padded up to a valid FD length)."""
    if 0 <= n_bytes <= 64:
        return fd_code(n_bytes)[0]
    raise ValueError(f"{n_bytes} data bytes: CAN FD carries at most 64")


def wire_dlc(msg: can.Message, n: int) -> int:
    """The DLC a frame of n data bytes carries on the wire: an FD frame's is its length's (bits_of_frame
    codes it); a remote frame's is its own (4 bits); a classic DLC of 9 to 15 still means 8 data bytes
    and goes as sent; else the length."""
    if msg.is_remote_frame:
        return msg.dlc & 0xF
    if n == 8 and 8 < msg.dlc <= 15 and not msg.is_fd:
        return msg.dlc
    return n


def frame_bits(msg: can.Message, esi: bool = False) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one frame, SOF through intermission."""
    data = msg.data
    if type(data) is not bytearray:
        data = bytearray(data or b"")
    n = len(data)
    if msg.is_fd:
        if n > 64:
            fd_length(n)  # refuses it with a message
        nominal, fast = bits_of_frame(msg.arbitration_id, msg.is_extended_id, False, True, bool(msg.bitrate_switch),
                                      bool(esi or msg.error_state_indicator), 0, data, n)
    else:
        nominal, fast = bits_of_frame(msg.arbitration_id, msg.is_extended_id, bool(msg.is_remote_frame), False,
                                      False, False, wire_dlc(msg, n), data, n)
    return int(nominal), int(fast)  # Python ints also with NUMBA_DISABLE_JIT=1 (the kernel counts in np.int64)


def frame_time_s(msg: can.Message, bitrate: float, data_bitrate: float | None = None, esi: bool = False) -> float:
    nominal, data = frame_bits(msg, esi)
    return nominal / bitrate + (data / (data_bitrate or bitrate) if data else 0.0)
