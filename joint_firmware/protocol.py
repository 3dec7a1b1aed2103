"""Frame codecs generated at import from `protocol.dbc`, the one protocol definition.

The DBC is parsed with cantools (strict), and for every message a pair of
straight-line Python functions is generated and compiled: no layout, scale or
ID is typed here a second time. Generated codecs agree byte for byte with
cantools' `encode(..., strict=True)` / `decode(..., decode_choices=False)`
(tests/test_protocol.py proves it over every signal's range) and run several
times faster (bench/bench_codec.py).

Frames with a `CRC` signal are E2E-protected (see `e2e.py`): `encode` fills the
CRC byte itself and `decode` checks it. The ALIVE counter is the sender's
business (`e2e.AliveCounterTx`), its judgement the receiver's (`e2e_monitor.E2eMonitor`).

Errors are typed, all subclasses of `ProtocolError`, and say what was wrong:
`UnknownFrameError`, `FrameLengthError`, `CrcError`, `SignalRangeError`,
`SignalSetError`.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import can
import cantools

from . import e2e

DBC_PATH = Path(__file__).with_name("protocol.dbc")
MAX_JOINTS = 7


class ProtocolError(ValueError):
    """Base class of every error raised by a codec."""


class UnknownFrameError(ProtocolError):
    pass


class FrameLengthError(ProtocolError):
    pass


class CrcError(ProtocolError):
    pass


class SignalRangeError(ProtocolError):
    pass


class SignalSetError(ProtocolError):
    """Signals missing from, or not part of, the frame being encoded."""


@dataclass(frozen=True)
class SignalInfo:
    name: str
    start: int
    length: int
    is_signed: bool
    is_float: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    choices: Mapping[int, str]


@dataclass(frozen=True)
class FrameCodec:
    """Encoder/decoder of one DBC message."""

    name: str
    frame_id: int
    length: int
    is_fd: bool
    signals: tuple[SignalInfo, ...]
    protected: bool
    encode: Callable[[Mapping[str, float]], bytes]
    decode: Callable[[bytes | bytearray], dict[str, float]]
    comment: str
    cyclic: bool = True  # GenMsgSendType: "Cyclic" (a newer frame replaces an unsent one) or "Event"
    cycle_time_ms: int | None = None  # GenMsgCycleTime at the default 1 kHz

    @property
    def signal_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.signals)

    def signal(self, name: str) -> SignalInfo:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(name)


_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")


def _f32_to_bits(x: float) -> int:
    return _U32.unpack(_F32.pack(x))[0]


def _bits_to_f32(b: int) -> float:
    return _F32.unpack(_U32.pack(b))[0]


def _raw_expr(sig, var: str) -> str:
    """Python expression of the raw integer cantools would encode for `var`."""
    conv = sig.conversion
    cls = type(conv).__name__
    if getattr(conv, "choices", None) is not None and cls == "NamedSignalConversion":
        conv = conv._conversion  # numeric values pass straight through the choice layer
        cls = type(conv).__name__
    if sig.is_float:
        return f"_f32_to_bits({var})"
    if cls == "IdentityConversion":
        return f"round({var})"
    if cls == "LinearIntegerConversion":
        sc, off = int(conv.scale), int(conv.offset)
        # cantools: divmod first to avoid precision loss, then round
        return f"_lin_int({var}, {sc}, {off})"
    if float(conv.offset) == 0.0:
        return f"round({var} / {float(conv.scale)!r})"  # x - 0.0 == x exactly
    return f"round(({var} - {float(conv.offset)!r}) / {float(conv.scale)!r})"


def _lin_int(value, scale: int, offset: int) -> int:
    raw = value - offset
    quotient, remainder = divmod(raw, scale)
    return round(quotient if remainder == 0 else raw / scale)


def _phys_expr(sig, var: str) -> str:
    conv = sig.conversion
    cls = type(conv).__name__
    if cls == "NamedSignalConversion":
        conv = conv._conversion
        cls = type(conv).__name__
    if sig.is_float or cls == "IdentityConversion":
        return var
    if cls == "LinearIntegerConversion":
        return f"({var} * {int(conv.scale)} + {int(conv.offset)})"
    return f"({var} * {float(conv.scale)!r} + {float(conv.offset)!r})"


def _crc_lines(L: int) -> list[str]:
    """Source lines leaving in `c` the final-XORed CRC of data[:L-1].

    The payload before the CRC byte is read as big-endian 16-bit words in one
    struct call; each word is one step of the two-byte table:
    _table2[(c ^ b0) << 8 | b1] == _table2[c << 8 ^ word].
    """
    n_words = (L - 1) // 2
    names = [f"w{k}" for k in range(n_words)]
    lines = []
    if n_words:
        lines.append(f"    {', '.join(names)}, = _crc_words{L}(data)")
    lines.append("    c = _crc_state")
    for w in names:
        lines.append(f"    c = _table2[c << 8 ^ {w}]")
    if (L - 1) % 2:
        lines.append(f"    c = _table[c ^ data[{L - 2}]]")
    lines.append("    c ^= 0xFF")
    return lines


def _generate(msg) -> tuple[Callable, Callable]:
    """Generate encode/decode source for one cantools message and compile it."""
    sigs = list(msg.signals)
    for s in sigs:
        if s.byte_order != "little_endian":
            raise NotImplementedError(f"{msg.name}.{s.name}: only little-endian signals are generated")
        if s.is_float and s.length != 32:
            raise NotImplementedError(f"{msg.name}.{s.name}: only float32 is generated")
    protected = any(s.name == "CRC" for s in sigs)
    if protected:
        crc = msg.get_signal_by_name("CRC")
        if crc.start != 8 * (msg.length - 1) or crc.length != 8:
            raise ValueError(f"{msg.name}: CRC must be the last payload byte")
    data_sigs = [s for s in sigs if s.name != "CRC"]
    names = tuple(s.name for s in data_sigs)
    n = msg.name
    L = msg.length
    fid = msg.frame_id
    # helpers bound as default arguments: local lookups are the cheapest in CPython
    fast = ("_fg=_flag.get, _table=_table, _table2=_table2, _crc_bytes=_crc_bytes, "
            f"_crc_state=_crc_state, _crc_words{L}=_crc_words")
    lines = [f"def encode(v, {fast}):"]
    # Exactly the frame's signals: equal count plus a successful lookup of each name.
    lines.append(f"    if len(v) != {len(names)}:")
    lines.append(f"        _bad_set({n!r}, v, _names)")
    lines.append("    try:")
    for i, s in enumerate(data_sigs):
        lines.append(f"        x{i} = v[{s.name!r}]")
    lines.append("    except KeyError:")
    lines.append(f"        _bad_set({n!r}, v, _names)")
    lines.append("    try:")
    terms = []
    runs = _flag_runs(data_sigs)
    in_run = {i for run in runs for i in run}
    for r, run in enumerate(runs):
        # a run of adjacent 1-bit flags: one lookup of the tuple of their values gives the packed bits
        # (False/True/0.0/1.0 hash like 0/1); anything else misses and takes the checked path per flag
        xs = ", ".join(f"x{i}" for i in run)
        lines.append(f"        g{r} = _runbits{len(run)}.get(({xs},))")
        lines.append(f"        if g{r} is None:")
        lines.append(f"            g{r} = 0")
        for k, i in enumerate(run):
            sig = data_sigs[i]
            lines.append(f"            if not ({sig.minimum - 1e-6!r} <= x{i} <= {sig.maximum + 1e-6!r}):")
            lines.append(f"                _bad_range({n!r}, {sig.name!r}, x{i}, {sig.minimum!r}, {sig.maximum!r})")
            lines.append(f"            g{r} |= round(x{i}) << {k}")
        start = data_sigs[run[0]].start
        terms.append(f"(g{r} << {start})" if start else f"g{r}")
    for i, s in enumerate(data_sigs):
        if i in in_run:
            continue
        if _is_plain_flag(s):
            # 0/1 (also False/True/0.0/1.0, which hash alike) map straight to their raw bit;
            # anything else misses the table and takes the checked path below
            lines.append(f"        b{i} = _fg(x{i})")
            lines.append(f"        if b{i} is None:")
            lines.append(f"            if not ({s.minimum - 1e-6!r} <= x{i} <= {s.maximum + 1e-6!r}):")
            lines.append(f"                _bad_range({n!r}, {s.name!r}, x{i}, {s.minimum!r}, {s.maximum!r})")
            lines.append(f"            b{i} = round(x{i})")
            terms.append(f"(b{i} << {s.start})" if s.start else f"b{i}")
            continue
        tol = abs(s.conversion.scale) * 1e-6
        lines.append(f"        if not ({s.minimum - tol!r} <= x{i} <= {s.maximum + tol!r}):")
        lines.append(f"            _bad_range({n!r}, {s.name!r}, x{i}, {s.minimum!r}, {s.maximum!r})")
        mask = (1 << s.length) - 1
        raw = _raw_expr(s, f"x{i}")
        if raw == f"round(x{i})":
            # round() of an int is the int itself; the class test is cheaper than the call
            raw = f"(x{i} if x{i}.__class__ is int else round(x{i}))"
        # a signed field needs the mask for two's complement; an unsigned in-range one does not
        term = f"({raw} & {mask})" if (s.is_signed or s.is_float) else raw
        terms.append(f"({term} << {s.start})" if s.start else term)
    lines.append("    except TypeError:")
    lines.append(f"        _bad_type({n!r}, v)")
    lines.append("    word = " + " | ".join(terms))
    lines.append(f"    data = word.to_bytes({L}, 'little')")
    if protected:
        lines.extend(_crc_lines(L))
        lines.append(f"    return data[:{L - 1}] + _crc_bytes[c]")
    else:
        lines.append("    return data")

    lines.append(f"def decode(data, _from_bytes=_from_bytes, _unpack=_unpack, {fast}):")
    lines.append(f"    if len(data) != {L}:")
    lines.append(f"        _bad_len({n!r}, {fid}, len(data), {L})")
    lines.append("    word = _from_bytes(data, 'little')")
    if protected:
        lines.extend(_crc_lines(L))
        lines.append(f"    if c != data[{L - 1}]:")
        lines.append(f"        _bad_crc({n!r}, {fid}, data[{L - 1}], c)")
    fmt, aligned = _aligned_struct(sigs, L)
    if aligned:
        lines.append("    a = _unpack(data)")
    out = []
    dec_runs = _flag_runs(sigs)
    dec_in_run = {}
    for r, run in enumerate(dec_runs):
        start = sigs[run[0]].start
        lines.append(f"    f{r} = _bittuples{len(run)}[(word >> {start}) & {(1 << len(run)) - 1}]")
        for k, i in enumerate(run):
            dec_in_run[i] = f"f{r}[{k}]"
    for i, s in enumerate(sigs):
        if i in dec_in_run:
            out.append(f"{s.name!r}: {dec_in_run[i]}")
            continue
        if s.name in aligned:
            # byte-aligned 8/16/32-bit field: struct already did sign and float
            field = f"a[{aligned[s.name]}]"
            checked = s.name != "CRC" and not s.is_float and not _always_in_range(s)
            if not checked:
                out.append(f"{s.name!r}: {_phys_expr(s, field)}")
                continue
            lines.append(f"    p{i} = {_phys_expr(s, field)}")
            tol = abs(s.conversion.scale) * 1e-6
            lines.append(f"    if not ({s.minimum - tol!r} <= p{i} <= {s.maximum + tol!r}):")
            lines.append(f"        _bad_range({n!r}, {s.name!r}, p{i}, {s.minimum!r}, {s.maximum!r})")
            out.append(f"{s.name!r}: p{i}")
            continue
        mask = (1 << s.length) - 1
        shifted = f"(word >> {s.start})" if s.start else "word"
        # the top field has nothing above it to mask off
        field = shifted if s.start + s.length == 8 * L else f"({shifted} & {mask})"
        checked = s.name != "CRC" and not s.is_float and not _always_in_range(s)
        if not (s.is_float or s.is_signed or checked):
            out.append(f"{s.name!r}: {_phys_expr(s, field)}")  # straight into the result
            continue
        lines.append(f"    r{i} = {field}")
        if s.is_float:
            lines.append(f"    r{i} = _bits_to_f32(r{i})")
        elif s.is_signed:
            lines.append(f"    if r{i} & {1 << (s.length - 1)}: r{i} -= {1 << s.length}")
        lines.append(f"    p{i} = {_phys_expr(s, f'r{i}')}")
        if checked:
            tol = abs(s.conversion.scale) * 1e-6
            lines.append(f"    if not ({s.minimum - tol!r} <= p{i} <= {s.maximum + tol!r}):")
            lines.append(f"        _bad_range({n!r}, {s.name!r}, p{i}, {s.minimum!r}, {s.maximum!r})")
        out.append(f"{s.name!r}: p{i}")
    lines.append("    return {" + ", ".join(out) + "}")
    if not any(s.name not in aligned for s in sigs):
        lines.remove("    word = _from_bytes(data, 'little')")
    run_lengths = {len(run) for run in runs} | {len(run) for run in dec_runs}
    fast += "".join(f", _runbits{m}=_runbits{m}" for m in sorted({len(run) for run in runs}))
    dfast = "".join(f", _bittuples{m}=_bittuples{m}" for m in sorted({len(run) for run in dec_runs}))
    lines[0] = f"def encode(v, {fast}):"
    lines = [ln.replace("def decode(data, _from_bytes=_from_bytes, _unpack=_unpack, ",
                        f"def decode(data, _from_bytes=_from_bytes, _unpack=_unpack{dfast}, ")
             for ln in lines]
    src = "\n".join(lines)
    ns = {
        "_names": frozenset(names),
        "_bad_set": _bad_set, "_bad_type": _bad_type, "_bad_range": _bad_range, "_bad_len": _bad_len, "_bad_crc": _bad_crc,
        "_f32_to_bits": _f32_to_bits, "_bits_to_f32": _bits_to_f32, "_lin_int": _lin_int,
        "_table": e2e.CRC8_TABLE, "_table2": _CRC8_TABLE2, "_flag": {0: 0, 1: 1},
        "_from_bytes": int.from_bytes, "_unpack": struct.Struct(fmt).unpack,
        **{f"_runbits{m}": _RUNBITS[m] for m in run_lengths},
        **{f"_bittuples{m}": _BITTUPLES[m] for m in run_lengths},
        "_crc_words": struct.Struct(f">{(L - 1) // 2}H{'x' * (L - 1 - 2 * ((L - 1) // 2))}x").unpack,
        "_crc_state": e2e.crc8_update(e2e.CRC8_INIT, e2e.id_prefix(fid)),
        "_crc_bytes": tuple(bytes((c,)) for c in range(256)),
    }
    exec(compile(src, f"<codec {n}>", "exec"), ns)
    return ns["encode"], ns["decode"]


_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i"}


def _aligned_struct(sigs, length: int) -> tuple[str, dict[str, int]]:
    """struct format reading every byte-aligned 8/16/32-bit field of a frame at once,
    and each such signal's index in the unpacked tuple."""
    at = {}
    for s in sigs:
        if s.start % 8 == 0 and s.length in (8, 16, 32):
            at[s.start // 8] = s
    fmt, index, byte = "<", {}, 0
    while byte < length:
        s = at.get(byte)
        if s is None:
            fmt += "x"
            byte += 1
            continue
        fmt += "f" if s.is_float else _STRUCT_CODES[(s.length, s.is_signed)]
        index[s.name] = len(index)
        byte += s.length // 8
    return fmt, index


FLAG_RUN_MIN = 3
_RUNBITS = {m: {tuple((v >> k) & 1 for k in range(m)): v for v in range(1 << m)} for m in range(FLAG_RUN_MIN, 9)}
_BITTUPLES = {m: tuple(tuple((v >> k) & 1 for k in range(m)) for v in range(1 << m)) for m in range(FLAG_RUN_MIN, 9)}


def _flag_runs(sigs) -> list[list[int]]:
    """Indices of runs (3 to 8 long) of plain flags on adjacent bits, in bit order."""
    flags = sorted((s.start, i) for i, s in enumerate(sigs) if _is_plain_flag(s))
    runs, cur = [], []
    for start, i in flags:
        if cur and start == sigs[cur[-1]].start + 1 and len(cur) < 8:
            cur.append(i)
        else:
            if len(cur) >= FLAG_RUN_MIN:
                runs.append(cur)
            cur = [i]
    if len(cur) >= FLAG_RUN_MIN:
        runs.append(cur)
    return runs


def _is_plain_flag(sig) -> bool:
    """A 1-bit unsigned integer field with range [0, 1] and no scaling."""
    return (sig.length == 1 and not sig.is_signed and not sig.is_float and sig.minimum == 0
            and sig.maximum == 1 and sig.conversion.scale == 1 and sig.conversion.offset == 0)


def _always_in_range(sig) -> bool:
    """True when every raw value of the field decodes inside [minimum, maximum]."""
    if sig.is_signed:
        raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << sig.length) - 1
    a = raw_lo * sig.conversion.scale + sig.conversion.offset
    b = raw_hi * sig.conversion.scale + sig.conversion.offset
    tol = abs(sig.conversion.scale) * 1e-6
    return sig.minimum - tol <= min(a, b) and max(a, b) <= sig.maximum + tol


# CRC-8 two bytes per step: _CRC8_TABLE2[(state ^ b0) << 8 | b1] = T[T[state ^ b0] ^ b1]
_CRC8_TABLE2 = tuple(e2e.CRC8_TABLE[e2e.CRC8_TABLE[i >> 8] ^ (i & 0xFF)] for i in range(65536))
# (the table is indexed by c << 8 ^ word: c < 256, so the index stays below 65536)


def _bad_set(frame: str, values, names) -> None:
    missing = sorted(set(names) - set(values))
    extra = sorted(set(values) - set(names))
    parts = []
    if missing:
        parts.append(f"missing {', '.join(missing)}")
    if extra:
        parts.append(f"not in the frame: {', '.join(map(str, extra))}")
    raise SignalSetError(f"{frame}: {'; '.join(parts)} (signals: {', '.join(sorted(names))})")


def _bad_type(frame: str, values) -> None:
    bad = [f"{k}={v!r}" for k, v in values.items() if not isinstance(v, (int, float))]
    raise SignalRangeError(f"{frame}: not a number: {', '.join(bad) or values!r}")


def _bad_range(frame: str, signal: str, value, lo, hi) -> None:
    # NaN lands here too: no comparison holds for it, so it never reaches the wire
    raise SignalRangeError(f"{frame}.{signal}: {value!r} outside the allowed range [{lo}, {hi}]")


def _bad_len(frame: str, fid: int, got: int, want: int) -> None:
    raise FrameLengthError(f"{frame} (0x{fid:03X}): {got} data bytes, expected {want}")


def _bad_crc(frame: str, fid: int, got: int, want: int) -> None:
    raise CrcError(f"{frame} (0x{fid:03X}): CRC byte 0x{got:02X}, computed 0x{want:02X}")


def load_database(path: Path = DBC_PATH) -> cantools.database.can.Database:
    """The DBC as cantools sees it, strict mode (overlapping signals are errors)."""
    return cantools.database.load_file(str(path), strict=True)


def _build(db) -> tuple[dict[str, FrameCodec], dict[int, FrameCodec]]:
    by_name: dict[str, FrameCodec] = {}
    by_id: dict[int, FrameCodec] = {}
    for msg in db.messages:
        enc, dec = _generate(msg)
        infos = tuple(
            SignalInfo(
                name=s.name, start=s.start, length=s.length, is_signed=s.is_signed,
                is_float=s.is_float, scale=float(s.conversion.scale), offset=float(s.conversion.offset),
                minimum=s.minimum, maximum=s.maximum, unit=s.unit or "",
                choices={int(k): str(v) for k, v in (s.choices or {}).items()},
            )
            for s in msg.signals
        )
        codec = FrameCodec(
            name=msg.name, frame_id=msg.frame_id, length=msg.length, is_fd=msg.is_fd,
            signals=infos, protected=any(s.name == "CRC" for s in infos), encode=enc, decode=dec,
            comment=msg.comment or "", cyclic=msg.send_type != "Event", cycle_time_ms=msg.cycle_time,
        )
        by_name[msg.name] = codec
        by_id[msg.frame_id] = codec
    return by_name, by_id


DATABASE = load_database()
CODECS, CODECS_BY_ID = _build(DATABASE)
PROTOCOL_VERSION = 4  # the DBC's PROTOCOL_VERSION comment says which change each version made
HEARTBEAT_GOODBYE = 1  # HOST_REQ HEARTBEAT's ARG_U8: the host ends its supervision (0: it is here)


def sensor_ids() -> frozenset[int]:
    """IDs of the JOINT_SENSORS_j frames: the ones a receive window can find late."""
    return frozenset(joint_frame("JOINT_SENSORS", j).frame_id for j in range(1, MAX_JOINTS + 1))


def cyclic_ids() -> frozenset[int]:
    """IDs of the frames sent cyclically (GenMsgSendType "Cyclic" in the DBC)."""
    return frozenset(c.frame_id for c in CODECS.values() if c.cyclic)


def codec(name: str) -> FrameCodec:
    try:
        return CODECS[name]
    except KeyError:
        raise UnknownFrameError(f"no frame named {name!r} in {DBC_PATH.name}") from None


def codec_for_id(arbitration_id: int) -> FrameCodec:
    try:
        return CODECS_BY_ID[arbitration_id]
    except KeyError:
        raise UnknownFrameError(f"ID 0x{arbitration_id:03X} is not defined in {DBC_PATH.name}") from None


def decode_frame(arbitration_id: int, data: bytes | bytearray) -> tuple[FrameCodec, dict[str, float]]:
    """Decode any protocol frame; raises a ProtocolError subclass on bad input."""
    c = codec_for_id(arbitration_id)
    return c, c.decode(data)


_MESSAGE_NEW = can.Message.__new__


def message(arbitration_id: int, data: bytes | bytearray, timestamp: float = 0.0, fd: bool = False) -> can.Message:
    """A received-style standard-ID data frame; with fd, CAN FD with bit-rate switch.

    Equal in every slot to `can.Message(timestamp=..., arbitration_id=..., is_extended_id=False,
    data=..., is_fd=fd, bitrate_switch=fd)` (tests/test_protocol.py checks each slot, so a python-can
    that adds one fails there), at 0.6 us against 1.4 us: the loop makes about ten per tick.
    """
    m = _MESSAGE_NEW(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = False
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.is_fd = fd
    m.is_rx = True
    m.bitrate_switch = fd
    m.error_state_indicator = False
    m.data = bytearray(data)
    m.dlc = len(m.data)
    return m


def joint_frame(family: str, joint: int) -> FrameCodec:
    """Per-joint frame of a family, e.g. joint_frame("JOINT_SENSORS", 3)."""
    if not 1 <= joint <= MAX_JOINTS:
        raise ValueError(f"joint {joint} outside 1..{MAX_JOINTS}")
    return codec(f"{family}_{joint}")


def choices(frame: str, signal: str) -> dict[int, str]:
    return dict(codec(frame).signal(signal).choices)


def choice_value(frame: str, signal: str, label: str) -> int:
    for k, v in codec(frame).signal(signal).choices.items():
        if v == label:
            return k
    raise KeyError(f"{frame}.{signal} has no value named {label!r}")


def _enum(name: str, frame: str, signal: str) -> type:
    import enum
    return enum.IntEnum(name, {label: value for value, label in sorted(choices(frame, signal).items())})


# Wire enumerations, taken from the DBC's value tables (never numbered twice).
State = _enum("State", "TELEM_STATE", "STATE")
FaultCode = _enum("FaultCode", "TELEM_STATE", "FAULT_CODE")
Strategy = _enum("Strategy", "TELEM_STATE", "STRATEGY")
Command = _enum("Command", "HOST_REQ", "CMD_ID")
Status = _enum("Status", "HOST_RESP", "STATUS")
ParamOp = _enum("ParamOp", "PARAM_REQ", "OP")


# Widths and ranges the code needs, read from the DBC (never typed a second time).
MOTOR_COUNTS_MODULO = 1 << codec("JOINT_SENSORS_1").signal("MOTOR_COUNTS").length  # the rotor counter wraps here


def signal_range(frame: str, signal: str) -> tuple[float, float]:
    """(minimum, maximum) of a signal's physical value, as the DBC declares it."""
    s = codec(frame).signal(signal)
    return float(s.minimum), float(s.maximum)


def saturate(values, lo: float, hi: float) -> tuple[list[float], bool]:
    """Values clipped into [lo, hi] (NaN becomes 0.0), and whether any had to be changed.

    For outgoing data the firmware computed: a value the wire cannot carry is sent at its bound and
    flagged, never raised (an encoder that raises would stop the controller's tick)."""
    out, clipped = [], False
    for x in values:
        if x != x:
            x, clipped = 0.0, True
        elif x > hi:
            x, clipped = hi, True
        elif x < lo:
            x, clipped = lo, True
        out.append(x)
    return out, clipped


def markdown() -> str:
    """docs/PROTOCOL.md, generated from the DBC (per-joint frames shown once per family)."""
    out = ["# Wire protocol", "",
           f"Generated from `joint_firmware/protocol.dbc` (protocol version {PROTOCOL_VERSION}) by",
           "`python -m joint_firmware.protocol --markdown`; a test keeps this file in step with the DBC.",
           "All signals are little-endian (Intel). Per-joint frames carry the joint number (1..7) in the",
           "low bits of their ID and are shown once per family.", "",
           "E2E on protected frames (a CRC signal): ALIVE is a 4-bit counter, +1 per frame sent, modulo 16;",
           "CRC is the last payload byte, CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF; check 0x4B for",
           "\"123456789\") over the 11-bit ID as two bytes little-endian followed by every payload byte before",
           "the CRC. A receiver rejects a bad length, a bad CRC, a repeated or skipped counter.", "",
           "Send type and cycle (DBC attributes GenMsgSendType, GenMsgCycleTime at the default 1 kHz): a",
           "cyclic frame not yet sent when its next instance is queued is replaced by it (the bus model does",
           "this; so do joint modules with a stale sample); event frames queue.", "",
           "| ID | frame | bytes | FD | E2E | send | description |", "|---|---|---|---|---|---|---|"]
    families: dict[str, list[FrameCodec]] = {}
    for c in sorted(CODECS.values(), key=lambda c: c.frame_id):
        fam = c.name.rsplit("_", 1)[0] if c.name[-1].isdigit() else c.name
        families.setdefault(fam, []).append(c)
    for fam, codecs in families.items():
        c = codecs[0]
        ident = f"0x{c.frame_id:03X}" if len(codecs) == 1 else f"0x{c.frame_id & ~0xF:03X} + j"
        name = fam if len(codecs) == 1 else f"{fam}_j"
        comment = c.comment.split(". ", 1)[-1] if ". " in c.comment else c.comment
        send = f"cyclic {c.cycle_time_ms} ms" if c.cyclic and c.cycle_time_ms else ("cyclic" if c.cyclic else "event")
        out.append(f"| {ident} | {name} | {c.length} | {'yes' if c.is_fd else ''} | {'yes' if c.protected else ''} "
                   f"| {send} | {comment} |")
    for fam, codecs in families.items():
        c = codecs[0]
        out += ["", f"## {fam if len(codecs) == 1 else fam + '_j'}", "",
                "| signal | start bit | bits | signed | scale | offset | min | max | unit | values |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        for s in c.signals:
            kind = "float32" if s.is_float else ("yes" if s.is_signed else "")
            values = ", ".join(f"{k}={v}" for k, v in sorted(s.choices.items()))
            out.append(f"| {s.name} | {s.start} | {s.length} | {kind} | {s.scale:g} | {s.offset:g} | "
                       f"{s.minimum:g} | {s.maximum:g} | {s.unit} | {values} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    import sys as _sys
    if "--markdown" in _sys.argv:
        _sys.stdout.write(markdown())
    else:
        for _c in sorted(CODECS.values(), key=lambda c: c.frame_id):
            print(f"0x{_c.frame_id:03X} {_c.name:<16} {_c.length:>2} bytes{' FD' if _c.is_fd else ''}")
