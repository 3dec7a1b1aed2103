"""Encode+decode time per frame: generated codecs vs cantools on the same frames.

Run: .venv/bin/python bench/bench_codec.py
Prints microseconds per encode+decode round trip (best of several repeats,
so background load inflates neither side) and the speed-up ratio.
Target (issue 2): ratio >= 5 for the sensor and command frames.
"""
from __future__ import annotations

import platform
import timeit

from joint_firmware import protocol

FRAMES = {
    "JOINT_SENSORS_3": dict(MOTOR_COUNTS=123456, LINK_COUNTS=99999, ENC_MOTOR_ERR=0, ENC_LINK_ERR=0,
                            DRIVER_ENABLED=1, BRAKE_ENGAGED=0, DRIVER_FAULT=0, ALIVE=7),
    "JOINT_CMD_3": dict(TAU_CMD=-12.34, ENABLE=1, BRAKE=0, FAULT_RESET=0, ALIVE=3),
    "JOINT_CMD_FD": {**{f"TAU_CMD_{j}": 1.5 * j for j in range(1, 8)},
                     **{f"ENABLE_{j}": 1 for j in range(1, 8)},
                     **{f"BRAKE_{j}": 0 for j in range(1, 8)},
                     **{f"FAULT_RESET_{j}": 0 for j in range(1, 8)}, "ALIVE": 9},
    "JOINT_AUX_3": dict(STRAIN_ADC=33000, MOTOR_CURRENT=1.234, TEMPERATURE=41.5, FLT_OVERCURRENT=0,
                        FLT_OVERTEMP=0, FLT_UNDERVOLTAGE=0, FLT_CMD_TIMEOUT=0, FLT_GATE_DRIVER=0, ALIVE=1),
    "TELEM_JOINT_3": dict(RESIDUAL=3.21, TAU_J=-15.5, Q=0.7854, DQ=-1.25, STALE=0),
    "HOST_REQ": dict(CMD_ID=4, ALIVE=1, SEQ=17, ARG_U8=3, ARG_F32=0.5),
}


def interleaved_best_us(fns, numbers, repeat: int = 15) -> list[float]:
    """Best-of-`repeat` microseconds per call for each fn, rounds interleaved so that
    a burst of background load on this shared VM hits both sides alike."""
    best = [float("inf")] * len(fns)
    for _ in range(repeat):
        for k, (fn, number) in enumerate(zip(fns, numbers)):
            best[k] = min(best[k], timeit.timeit(fn, number=number) / number * 1e6)
    return best


def main() -> None:
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}")
    print(f"{'frame':<16} {'ours_us':>8} {'cantools_us':>12} {'ratio':>6}")
    for name, values in FRAMES.items():
        ours = protocol.codec(name)
        theirs = protocol.DATABASE.get_message_by_name(name)
        data = ours.encode(values)
        full = dict(values, CRC=data[-1]) if ours.protected else values
        assert theirs.encode(full, strict=True) == data
        enc, dec = ours.encode, ours.decode
        t_ours, t_theirs = interleaved_best_us(
            [lambda: dec(enc(values)),
             lambda: theirs.decode(theirs.encode(full, strict=True), decode_choices=False)],
            [5000, 1000])
        print(f"{name:<16} {t_ours:8.2f} {t_theirs:12.2f} {t_theirs / t_ours:6.1f}")


if __name__ == "__main__":
    main()
