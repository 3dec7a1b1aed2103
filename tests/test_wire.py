"""The compiled packer (joint_firmware/wire.py) speaks exactly the DBC: for every frame without float
signals, random values on each signal's grid pack to the bytes of the generated codec, and unpack to
the codec's values; a flipped bit fails the CRC, a short payload the length."""
from __future__ import annotations

import numpy as np
import pytest

from joint_firmware import protocol, wire

FRAMES = sorted(c.name for c in protocol.CODECS.values() if not any(s.is_float for s in c.signals))


def random_values(codec, rng):
    v = {}
    for s in codec.signals:
        if s.name == "CRC":
            continue
        lo = int(round((s.minimum - s.offset) / s.scale))
        hi = int(round((s.maximum - s.offset) / s.scale))
        raw = int(rng.integers(lo, hi + 1))
        v[s.name] = raw if s.scale == 1 and s.offset == 0 else raw * s.scale + s.offset
    return v


@pytest.mark.parametrize("name", FRAMES)
def test_pack_and_unpack_agree_with_the_generated_codec(name):
    codec = protocol.codec(name)
    lay = wire.Layout.of(name)
    rng = np.random.default_rng(len(name))
    out, phys, got = np.zeros(64, dtype=np.uint8), np.zeros(len(lay.signals)), np.zeros(len(lay.signals))
    for _ in range(200):
        v = random_values(codec, rng)
        ref = codec.encode(v)
        phys[:] = [v[s] for s in lay.signals]
        wire.pack(lay.li, lay.lf, lay.length, lay.protected, lay.crc_state, phys, out)
        assert bytes(out[:lay.length]) == ref, v
        data = np.frombuffer(ref, dtype=np.uint8)
        assert wire.unpack(lay.li, lay.lf, lay.length, lay.protected, lay.crc_state, data, len(data), got) == wire.OK
        dec = codec.decode(ref)
        np.testing.assert_allclose(got, [dec[s] for s in lay.signals], rtol=0, atol=1e-9)


def test_a_flipped_bit_fails_the_crc_and_a_short_frame_the_length():
    codec = protocol.codec("JOINT_SENSORS_3")
    lay = wire.Layout.of("JOINT_SENSORS_3")
    ref = bytearray(codec.encode({"MOTOR_COUNTS": 123456, "LINK_COUNTS": 54321, "ENC_MOTOR_ERR": 0,
                                  "ENC_LINK_ERR": 0, "DRIVER_ENABLED": 1, "BRAKE_ENGAGED": 0,
                                  "DRIVER_FAULT": 0, "ALIVE": 5}))
    got = np.zeros(len(lay.signals))
    for bit in range(8 * len(ref)):
        bad = bytearray(ref)
        bad[bit // 8] ^= 1 << (bit % 8)
        data = np.frombuffer(bytes(bad), dtype=np.uint8)
        assert wire.unpack(lay.li, lay.lf, lay.length, lay.protected, lay.crc_state, data, 8, got) == wire.BAD_CRC
    data = np.frombuffer(bytes(ref), dtype=np.uint8)
    assert wire.unpack(lay.li, lay.lf, lay.length, lay.protected, lay.crc_state, data, 7, got) == wire.BAD_LENGTH


def test_values_outside_a_signal_are_sent_at_its_bound():
    lay = wire.Layout.of("JOINT_AUX_1", ("STRAIN_ADC", "MOTOR_CURRENT", "TEMPERATURE", "ALIVE"))
    out = np.zeros(8, dtype=np.uint8)
    wire.pack(lay.li, lay.lf, lay.length, lay.protected, lay.crc_state, np.array([7.0e4, -99.0, 900.0, 3.0]), out)
    v = protocol.codec("JOINT_AUX_1").decode(bytes(out))
    assert (v["STRAIN_ADC"], v["MOTOR_CURRENT"], v["TEMPERATURE"], v["ALIVE"]) == (65535, -32.768, 215, 3)


def test_the_firmware_sync_frame_is_the_dbc_codec_s_bytes_through_the_tick_counter_s_wrap():
    """SYNC is packed by wire.pack every tick (sync_row) and made a message from the same bytes (sync):
    both are the DBC codec's encoding of SYNC_TICK = tick mod 2^16 and the protocol version."""
    from hil_sim import scenario
    from hil_sim.loop import firmware_config
    from joint_firmware.core import Firmware
    fw = Firmware(firmware_config(scenario.load("hand_impact")))
    c = protocol.codec("SYNC")
    for tick in (0, 1, 255, 256, 65535, 65536, 65537, 1_000_000):
        want = c.encode({"SYNC_TICK": tick % 65536, "PROTOCOL_VERSION": protocol.PROTOCOL_VERSION})
        msg = fw.sync(tick)
        assert bytes(msg.data) == want and fw.sync_row(tick)[:fw.sync_len].tobytes() == want
        assert msg.arbitration_id == c.frame_id and msg.is_fd == fw.fd_bus == msg.bitrate_switch
        assert c.decode(want)["SYNC_TICK"] == tick % 65536
