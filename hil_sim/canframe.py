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

Stuff bits are counted with a table over chunks of up to 8 bits (a 10-state
machine: last bit value, run length), so a frame costs a few table lookups.
The header (SOF through DLC, or through FD's res bit) depends on the ID and DLC
only: its CRC, stuff count and stuffing state are computed once per header and
continued over the data bytes as they are (no big integer per frame).
"""
from __future__ import annotations

import can

_CRC15_POLY = 0x4599
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
TAIL_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission
IFS_BITS = 3
ERROR_FRAME_BITS = 6 + 8  # error flag (the receivers' flags overlap) + error delimiter


def crc15_bits(value: int, nbits: int, crc: int = 0) -> int:
    """CRC-15/CAN of the nbits-long bit string `value` (MSB first), bit by bit (the reference)."""
    for i in range(nbits - 1, -1, -1):
        fb = ((value >> i) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if fb:
            crc ^= _CRC15_POLY
    return crc


_CRC15_TABLE = [crc15_bits(b, 8) for b in range(256)]


def crc15(value: int, nbits: int) -> int:
    """CRC-15/CAN (poly 0x4599, init 0) of a bit string: leading bits one at a time, then bytes by table."""
    head = nbits % 8
    crc = crc15_bits(value >> (nbits - head), head) if head else 0
    table = _CRC15_TABLE
    for shift in range(nbits - head - 8, -1, -8):
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ (value >> shift)) & 0xFF]
    return crc


# --- stuffing as a state machine over (last bit, run length 0..4); run 0 only before SOF
def _step(state: int, bit: int) -> tuple[int, int]:
    last, run = divmod(state, 5)
    if run and bit == last:
        run += 1
    else:
        last, run = bit, 1
    if run == 5:  # five equal bits: a complementary stuff bit, which starts the next run
        return (1 - last) * 5 + 1, 1
    return last * 5 + run, 0


def _chunk_table(length: int) -> list[list[tuple[int, int]]]:
    table = []
    for state in range(10):
        row = []
        for v in range(1 << length):
            s, n = state, 0
            for i in range(length - 1, -1, -1):
                s, k = _step(s, (v >> i) & 1)
                n += k
            row.append((s, n))
        table.append(row)
    return table


_TABLES = [None] + [_chunk_table(L) for L in range(1, 9)]
IDLE_STATE = 1 * 5 + 0  # before SOF: recessive, no run counted (stuffing starts at SOF)


def stuff_count(value: int, nbits: int, state: int = IDLE_STATE) -> tuple[int, int]:
    """Dynamic stuff bits inserted into an nbits-long stream (MSB first), and the state after it."""
    n = 0
    head = nbits % 8
    if head:
        state, n = _TABLES[head][state][value >> (nbits - head)]
    t8 = _TABLES[8]
    for shift in range(nbits - head - 8, -1, -8):
        state, k = t8[state][(value >> shift) & 0xFF]
        n += k
    return n, state


def fd_length(n_bytes: int) -> int:
    """The FD payload length a frame of n_bytes occupies (padded up to a valid FD length)."""
    if 0 <= n_bytes <= 64:
        return _FD_PADDED[n_bytes]
    raise ValueError(f"{n_bytes} data bytes: CAN FD carries at most 64")


_FD_PADDED = tuple(next(length for length in _FD_LENGTHS if length >= n) for n in range(65))
_FD_DLC = {length: code for code, length in enumerate(_FD_LENGTHS)}


def _crc15_bytes(crc: int, data: bytes) -> int:
    """Continue a CRC-15 over whole bytes (the per-frame hot path: no big integer is built)."""
    table = _CRC15_TABLE
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ b) & 0xFF]
    return crc


def _stuff_bytes(state: int, data: bytes) -> tuple[int, int]:
    """Dynamic stuff bits over whole bytes from `state`: (count, state after)."""
    t8 = _TABLES[8]
    n = 0
    for b in data:
        state, k = t8[state][b]
        n += k
    return n, state


def frame_bits(msg: can.Message, esi: bool = False) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one frame, SOF through intermission."""
    fid = msg.arbitration_id
    if msg.is_fd:
        return _fd_bits(fid, msg.is_extended_id, bytes(msg.data), bool(msg.bitrate_switch),
                        esi or bool(msg.error_state_indicator))
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    n = len(data)
    if msg.is_remote_frame:
        dlc = msg.dlc & 0xF
    elif n == 8 and 8 < msg.dlc <= 15:
        dlc = msg.dlc  # a classic DLC of 9 to 15 still means 8 data bytes: the wire carries the DLC sent
    else:
        dlc = n
    key = (fid, msg.is_extended_id, msg.is_remote_frame, dlc)
    head = _CLASSIC_HEADS.get(key) or _classic_head(*key)
    head_bits, crc, s_head, state = head
    # the header's CRC and stuffing depend on ID and DLC only; the data bytes continue both
    crc = _crc15_bytes(crc, data)
    s_data, state = _stuff_bytes(state, data)
    s_crc, _ = stuff_count(crc, 15, state)
    return head_bits + 8 * n + 15 + s_head + s_data + s_crc + TAIL_BITS, 0


_HEADS_KEPT = 4096  # frame headers remembered per kind (a protocol has tens of IDs)
_CLASSIC_HEADS: dict[tuple[int, bool, bool, int], tuple[int, int, int, int]] = {}


def _classic_head(fid: int, extended: bool, remote: bool, dlc: int) -> tuple[int, int, int, int]:
    """(bits, CRC-15 after them, stuff bits, stuffing state after) of a classic frame's SOF..DLC."""
    rtr = 1 if remote else 0
    if extended:
        # SOF, base ID (11), SRR=1, IDE=1, ID extension (18), RTR, r1, r0, DLC
        head = (((fid >> 18) & 0x7FF) << 27) | (0b11 << 25) | ((fid & 0x3FFFF) << 7) | (rtr << 6) | dlc
        head_bits = 1 + 11 + 2 + 18 + 1 + 2 + 4
    else:
        # SOF, ID (11), RTR, IDE=0, r0, DLC
        head = ((fid & 0x7FF) << 7) | (rtr << 6) | dlc
        head_bits = 1 + 11 + 1 + 1 + 1 + 4
    s_head, state = stuff_count(head, head_bits)
    if len(_CLASSIC_HEADS) >= _HEADS_KEPT:  # outside traffic may bring any number of IDs
        _CLASSIC_HEADS.clear()
    out = _CLASSIC_HEADS[(fid, extended, remote, dlc)] = (head_bits, crc15(head, head_bits), s_head, state)
    return out


_FD_ARBITRATION: dict[tuple[int, bool], tuple[int, int, int]] = {}


def _fd_arbitration(fid: int, extended: bool) -> tuple[int, int, int]:
    """(bits, stuff bits, stuffing state after) of an FD frame's SOF..res, which depend on the ID only."""
    if extended:
        # SOF, base ID, SRR=1, IDE=1, ID extension, RRS=0, FDF=1, res=0 (then BRS)
        arb = (((fid >> 18) & 0x7FF) << 23) | (0b11 << 21) | ((fid & 0x3FFFF) << 3) | 0b010
        arb_bits = 1 + 11 + 2 + 18 + 3
    else:
        # SOF, ID, RRS=0, IDE=0, FDF=1, res=0 (then BRS)
        arb = ((fid & 0x7FF) << 4) | 0b0010
        arb_bits = 1 + 11 + 4
    s_arb, state = stuff_count(arb, arb_bits)
    if len(_FD_ARBITRATION) >= _HEADS_KEPT:
        _FD_ARBITRATION.clear()
    out = _FD_ARBITRATION[(fid, extended)] = (arb_bits, s_arb, state)
    return out


def _fd_bits(fid: int, extended: bool, data: bytes, brs: bool, esi: bool) -> tuple[int, int]:
    n = fd_length(len(data))
    if n > len(data):
        data = data + bytes(n - len(data))  # padding bytes (0x00; the padding value is the sender's choice)
    arb = _FD_ARBITRATION.get((fid, extended)) or _fd_arbitration(fid, extended)
    arb_bits, s_arb, state = arb
    # BRS, ESI, DLC, data: dynamically stuffed, but no stuff bit after the very last bit, so the
    # stream counted is all of it but that bit: the 6 header bits, all bytes but the last, its top 7 bits
    head = (int(brs) << 5) | (int(esi) << 4) | _FD_DLC[n]
    rest_bits = 6 + 8 * n
    if n:
        state, s_rest = _TABLES[6][state][head]
        k, state = _stuff_bytes(state, data[:-1])
        state, last = _TABLES[7][state][data[-1] >> 1]
        s_rest += k + last
    else:
        state, s_rest = _TABLES[5][state][head >> 1]
    crc_field = (4 + 17 + 6) if n <= 16 else (4 + 21 + 7)  # stuff count + CRC + fixed stuff bits
    if brs:
        # nominal: SOF..BRS (+ stuff bits before BRS) and ACK..intermission; data: ESI..CRC delimiter
        # a stuff bit right after BRS is sent at the data rate; s_rest counts it with the data phase
        return arb_bits + s_arb + 1 + (TAIL_BITS - 1), (rest_bits - 1) + s_rest + crc_field + 1
    return arb_bits + s_arb + rest_bits + s_rest + crc_field + TAIL_BITS, 0


def frame_time_s(msg: can.Message, bitrate: float, data_bitrate: float | None = None, esi: bool = False) -> float:
    nominal, data = frame_bits(msg, esi)
    return nominal / bitrate + (data / (data_bitrate or bitrate) if data else 0.0)
