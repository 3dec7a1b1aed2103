"""Protocol layer: the DBC is the truth, the generated codecs agree with cantools byte for byte."""
from __future__ import annotations

import math
import struct

import can
import cantools
import pytest
from hypothesis import given, settings, strategies as st

import arm_description
from joint_firmware import e2e, e2e_monitor, protocol
from joint_firmware.protocol import (CrcError, FrameLengthError, SignalRangeError, SignalSetError,
                                     UnknownFrameError)

DB = protocol.DATABASE
FAMILIES = ["SYNC", "JOINT_CMD_FD", "TELEM_STATE", "HOST_REQ", "HOST_RESP", "PARAM_REQ", "PARAM_RESP"] + [
    f"{fam}_{j}" for fam in ("JOINT_SENSORS", "JOINT_AUX", "JOINT_CMD", "TELEM_JOINT") for j in range(1, 8)]


def test_dbc_loads_in_strict_mode_with_every_frame_family():
    db = cantools.database.load_file(str(protocol.DBC_PATH), strict=True)
    names = {m.name for m in db.messages}
    assert set(FAMILIES) <= names
    assert db.get_message_by_name("JOINT_CMD_FD").is_fd
    assert all(not m.is_extended_frame and m.frame_id < 0x800 for m in db.messages)


def test_node_id_sits_in_the_low_bits_of_per_joint_frames():
    for fam, base in (("JOINT_CMD", 0x100), ("JOINT_SENSORS", 0x110), ("JOINT_AUX", 0x120), ("TELEM_JOINT", 0x310)):
        for j in range(1, 8):
            assert protocol.joint_frame(fam, j).frame_id == base | j


def test_every_signal_has_a_range_and_scale_and_protected_frames_end_in_crc():
    for m in DB.messages:
        for s in m.signals:
            assert s.minimum is not None and s.maximum is not None, (m.name, s.name)
        if any(s.name == "CRC" for s in m.signals):
            crc = m.get_signal_by_name("CRC")
            assert crc.start == 8 * (m.length - 1) and crc.length == 8
            assert m.get_signal_by_name("ALIVE").length == 4
    for fam in ("JOINT_SENSORS_1", "JOINT_AUX_1", "JOINT_CMD_1", "JOINT_CMD_FD"):
        assert protocol.codec(fam).protected
    assert protocol.codec("TELEM_JOINT_1").signal("RESIDUAL").unit == "Nm"


def test_crc8_sae_j1850_check_value():
    assert e2e.crc8_sae_j1850(b"123456789") == 0x4B
    assert e2e.crc8_sae_j1850(b"") == 0x00  # init 0xFF xor final 0xFF


def test_crc_covers_the_id_as_two_little_endian_bytes_then_the_payload():
    c = protocol.codec("JOINT_SENSORS_3")
    data = c.encode(dict(MOTOR_COUNTS=0x123456, LINK_COUNTS=0xABCDE, ENC_MOTOR_ERR=0, ENC_LINK_ERR=0,
                         DRIVER_ENABLED=1, BRAKE_ENGAGED=0, DRIVER_FAULT=0, ALIVE=5))
    assert data[-1] == e2e.crc8_sae_j1850(bytes([0x13, 0x01]) + data[:-1])


def test_hand_worked_sensor_frame_bytes():
    # MOTOR_COUNTS 0x123456 in bits 0..22 -> 56 34, then its 7 high bits 0x12 in byte 2; LINK_COUNTS 0xABCDEF in
    # bits 23..46: its bit 0 (1) is byte 2's bit 7 -> 0x92, bits 1..8 -> 0xF7, bits 9..16 -> 0xE6, bits 17..23
    # (0x55) in byte 5 below ENC_MOTOR_ERR (bit 47, 0); DRIVER_ENABLED (bit 49) -> byte 6 bit 1, ALIVE 5 in bits
    # 52..55 -> byte 6 = 0x52.
    data = protocol.codec("JOINT_SENSORS_3").encode(dict(
        MOTOR_COUNTS=0x123456, LINK_COUNTS=0xABCDEF, ENC_MOTOR_ERR=0, ENC_LINK_ERR=0,
        DRIVER_ENABLED=1, BRAKE_ENGAGED=0, DRIVER_FAULT=0, ALIVE=5))
    body = bytes([0x56, 0x34, 0x92, 0xF7, 0xE6, 0x55, 0x52])
    assert data == body + bytes([e2e.crc8_sae_j1850(b"\x13\x01" + body)])


def test_the_encoder_bounds_of_the_robot_description_are_the_sensor_frame_signal_widths():
    c = protocol.codec("JOINT_SENSORS_1")
    assert c.signal("LINK_COUNTS").length == arm_description.LINK_COUNTS_BITS
    assert c.signal("MOTOR_COUNTS").length == arm_description.MOTOR_COUNTS_BITS


def test_hand_worked_command_frame_bytes():
    # TAU_CMD -12.34 Nm / 0.01 = -1234 = 0xFB2E; ENABLE bit 16; ALIVE 3 in bits 20..23 -> byte 2 = 0x31.
    data = protocol.codec("JOINT_CMD_2").encode(dict(TAU_CMD=-12.34, ENABLE=1, BRAKE=0, FAULT_RESET=0, ALIVE=3))
    body = bytes([0x2E, 0xFB, 0x31])
    assert data == body + bytes([e2e.crc8_sae_j1850(b"\x02\x01" + body)])
    assert protocol.codec("JOINT_CMD_2").decode(data)["TAU_CMD"] == pytest.approx(-12.34)


def test_hand_worked_host_request_and_sync_bytes():
    # CMD_ID 4 in bits 0..3, ALIVE 9 in 4..7 -> byte 0 = 0x94; SEQ; ARG_U8 3; float32 1.25 in bytes 3..6;
    # CRC-8/SAE-J1850 over the ID (0x601, little endian) and the seven bytes before it
    req = protocol.codec("HOST_REQ").encode(dict(CMD_ID=4, ALIVE=9, SEQ=9, ARG_U8=3, ARG_F32=1.25))
    body = bytes([0x94, 9, 3]) + struct.pack("<f", 1.25)
    assert req == body + bytes([e2e.crc8_sae_j1850(b"\x01\x06" + body)])
    assert protocol.codec("SYNC").encode(dict(SYNC_TICK=0x0102, PROTOCOL_VERSION=1)) == bytes([2, 1, 1])


def _signal_strategy(sig):
    if sig.is_float:
        return st.floats(allow_nan=False, allow_infinity=False, width=32).filter(
            lambda x: sig.minimum <= x <= sig.maximum)
    lo, hi = sig.minimum, sig.maximum
    scale = sig.conversion.scale
    raw_lo = math.ceil(round((lo - sig.conversion.offset) / scale, 6))
    raw_hi = math.floor(round((hi - sig.conversion.offset) / scale, 6))
    if scale == 1 and sig.conversion.offset == 0:
        return st.integers(raw_lo, raw_hi)
    # physical values anywhere in the range, not only on the grid: rounding must agree too
    return st.one_of(st.integers(raw_lo, raw_hi).map(lambda r: r * scale + sig.conversion.offset),
                     st.floats(min_value=lo, max_value=hi, allow_nan=False))


def _values_strategy(msg):
    return st.fixed_dictionaries({s.name: _signal_strategy(s) for s in msg.signals if s.name != "CRC"})


@pytest.mark.parametrize("name", sorted(protocol.CODECS))
def test_codec_is_byte_identical_to_cantools_over_the_full_range(name):
    msg = DB.get_message_by_name(name)
    ours = protocol.codec(name)

    @settings(max_examples=150, deadline=None)
    @given(_values_strategy(msg))
    def check(values):
        data = ours.encode(values)
        full = dict(values, CRC=data[-1]) if ours.protected else values
        assert data == msg.encode(full, strict=True)
        if ours.protected:
            assert data[-1] == e2e.frame_crc(msg.frame_id, data[:-1])
        assert ours.decode(data) == msg.decode(data, decode_choices=False)

    check()


def test_encode_refuses_an_out_of_range_value_like_cantools_strict():
    c = protocol.codec("JOINT_CMD_1")
    with pytest.raises(SignalRangeError, match=r"TAU_CMD: 400.0 outside the allowed range \[-327.68, 327.67\]"):
        c.encode(dict(TAU_CMD=400.0, ENABLE=1, BRAKE=0, FAULT_RESET=0, ALIVE=0))
    with pytest.raises(cantools.database.EncodeError):
        DB.get_message_by_name("JOINT_CMD_1").encode(dict(TAU_CMD=400.0, ENABLE=1, BRAKE=0, FAULT_RESET=0, ALIVE=0, CRC=0))
    with pytest.raises(SignalRangeError, match="ENABLE"):
        c.encode(dict(TAU_CMD=0.0, ENABLE=2, BRAKE=0, FAULT_RESET=0, ALIVE=0))
    with pytest.raises(SignalRangeError, match="not a number"):
        c.encode(dict(TAU_CMD="1", ENABLE=1, BRAKE=0, FAULT_RESET=0, ALIVE=0))
    with pytest.raises(SignalRangeError):
        protocol.codec("HOST_REQ").encode(dict(CMD_ID=1, ALIVE=0, SEQ=0, ARG_U8=0, ARG_F32=float("nan")))


def test_encode_names_missing_and_unknown_signals():
    c = protocol.codec("JOINT_CMD_1")
    with pytest.raises(SignalSetError, match="missing ALIVE"):
        c.encode(dict(TAU_CMD=0.0, ENABLE=1, BRAKE=0))
    with pytest.raises(SignalSetError, match="not in the frame: TORQUE"):
        c.encode(dict(TORQUE=0.0, ENABLE=1, BRAKE=0, ALIVE=0))


def test_decode_rejects_bad_input_with_typed_errors():
    c = protocol.codec("JOINT_SENSORS_1")
    good = c.encode(dict(MOTOR_COUNTS=1, LINK_COUNTS=2, ENC_MOTOR_ERR=0, ENC_LINK_ERR=0,
                         DRIVER_ENABLED=0, BRAKE_ENGAGED=1, DRIVER_FAULT=0, ALIVE=0))
    with pytest.raises(FrameLengthError, match="7 data bytes, expected 8"):
        c.decode(good[:7])
    bad = bytearray(good)
    bad[0] ^= 0x01
    with pytest.raises(CrcError, match=r"JOINT_SENSORS_1 \(0x111\): CRC byte"):
        c.decode(bytes(bad))
    with pytest.raises(UnknownFrameError, match="0x7FF is not defined"):
        protocol.decode_frame(0x7FF, b"")
    # STATE 7 fits its 8 bits but is outside the DBC range 0..6
    with pytest.raises(SignalRangeError, match="STATE: 7 outside"):
        protocol.codec("TELEM_STATE").decode(bytes([7, 0, 0, 0, 0, 0, 0, 0]))
    assert all(issubclass(e, protocol.ProtocolError)
               for e in (CrcError, FrameLengthError, SignalRangeError, SignalSetError, UnknownFrameError))


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(protocol.CODECS_BY_ID)), st.binary(min_size=0, max_size=64))
def test_decoding_arbitrary_bytes_never_raises_anything_but_a_protocol_error(frame_id, data):
    try:
        protocol.decode_frame(frame_id, data)
    except protocol.ProtocolError:
        pass


def test_wire_enums_come_from_the_dbc_value_tables():
    assert protocol.State.OPERATIONAL == 2 and protocol.State.FAULT == 6
    assert protocol.Status.BAD_ARGUMENT == 2
    assert protocol.Strategy.REFLEX == 3
    assert protocol.choices("TELEM_STATE", "STATE")[protocol.State.HOLD] == "HOLD"


def test_e2e_monitor_rejects_repeated_and_skipped_counters_and_trips_after_the_limit():
    mon = e2e_monitor.E2eMonitor(limit=3)
    assert mon.accept_counter(14) is e2e.E2eResult.OK  # first frame synchronises
    assert mon.accept_counter(15) is e2e.E2eResult.OK
    assert mon.accept_counter(0) is e2e.E2eResult.OK  # wraps modulo 16
    assert mon.accept_counter(0) is e2e.E2eResult.COUNTER_REPEATED
    assert mon.accept_counter(2) is e2e.E2eResult.COUNTER_SKIPPED
    assert not mon.tripped and mon.consecutive_bad == 2
    mon.report(e2e.E2eResult.CRC)
    assert mon.tripped
    assert mon.counts[e2e.E2eResult.COUNTER_REPEATED] == 1 and mon.counts[e2e.E2eResult.CRC] == 1
    mon.reset()
    assert not mon.tripped


def test_alive_counter_increments_modulo_16():
    tx = e2e.AliveCounterTx()
    assert [tx.next() for _ in range(18)] == list(range(16)) + [0, 1]


def test_flags_given_as_bools_or_floats_encode_like_cantools():
    # the packed-flag fast path must agree with cantools' rounding for any accepted value
    c = protocol.codec("JOINT_CMD_FD")
    m = DB.get_message_by_name("JOINT_CMD_FD")
    v = {**{f"TAU_CMD_{j}": 0.0 for j in range(1, 8)}, **{f"ENABLE_{j}": [True, 0.7, 1.0, 0, 0.2, False, 1][j - 1]
                                                         for j in range(1, 8)},
         **{f"BRAKE_{j}": 1 for j in range(1, 8)}, **{f"FAULT_RESET_{j}": j % 2 for j in range(1, 8)}, "ALIVE": 2}
    data = c.encode(v)
    assert data == m.encode(dict(v, CRC=data[-1]), strict=True)
    assert [c.decode(data)[f"ENABLE_{j}"] for j in range(1, 8)] == [1, 1, 1, 0, 0, 0, 1]
    with pytest.raises(SignalRangeError, match="ENABLE_3: 1.5 outside"):
        c.encode(dict(v, ENABLE_3=1.5))


def test_generated_protocol_doc_is_in_step_with_the_dbc():
    from pathlib import Path
    doc = Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md"
    assert doc.read_text() == protocol.markdown(), \
        "regenerate: python -m joint_firmware.protocol --markdown > docs/PROTOCOL.md"


@pytest.mark.parametrize("fd", [False, True])
def test_fast_message_equals_python_cans_constructor_in_every_slot(fd):
    data = bytes(range(8))
    fast = protocol.message(0x123, data, timestamp=1.25, fd=fd)
    ref = can.Message(timestamp=1.25, arbitration_id=0x123, is_extended_id=False, data=data, is_fd=fd,
                      bitrate_switch=fd)
    for slot in can.Message.__slots__:
        if slot != "__weakref__":
            assert getattr(fast, slot) == getattr(ref, slot), slot  # a slot python-can adds fails here
    assert isinstance(fast.data, bytearray) and fast.equals(ref, timestamp_delta=0.0)


def test_cantools_decodes_telem_event_state_and_code_to_the_names_telem_state_uses():
    from pathlib import Path
    db = cantools.database.load_file(str(Path(protocol.__file__).with_name("protocol.dbc")))
    ev, st = db.get_message_by_name("TELEM_EVENT"), db.get_message_by_name("TELEM_STATE")
    assert ev.get_signal_by_name("STATE").choices == st.get_signal_by_name("STATE").choices
    assert ev.get_signal_by_name("CODE").choices == st.get_signal_by_name("FAULT_CODE").choices
    d = ev.decode(ev.encode({"EVENT": 5, "STATE": 6, "CODE": 2, "JOINT": 3, "ISOLATED_LINK": 0, "TICK": 7}))
    assert (str(d["EVENT"]), str(d["STATE"]), str(d["CODE"])) == ("FAULT", "FAULT", "E2E_CRC")
