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
