"""The fault table: for every fault code, what raises it, what keeps its cause present, and how it clears.

A fault latches FAULT (drives disabled, brakes engaged) with its code and joint.
RESET_FAULT is accepted exactly when no cause of any fault is present any more
(`Firmware.causes`, evaluated every tick, in FAULT too); the answer to a refused
RESET names, in VALUE, the code of a cause that remains. Latched module faults
(DRIVER_FAULT) are the one kind the firmware cannot see go: on a RESET whose
only remaining causes are such faults the firmware sends FAULT_RESET in its
command frames (a CiA 402 style edge) and answers when the modules' next frames
say whether they cleared.

`kernels.front` (with `core.Firmware._check_faults` for the heartbeat) implements the checks; tests/test_faults.py walks
this table code by code (raise, refused while the cause lasts, reset once it is
gone). docs/FAULTS.md is generated from it: `python -m joint_firmware.faults --markdown`.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from .protocol import FaultCode

SG_PLAUSIBILITY_SAMPLES = 3  # consecutive aux samples of disagreement before the fault (one glitch is noise)
# An encoder jump is an event, not a state: its cause counts as present until the joint's readings have
# agreed with the estimator's prediction for this many ticks (20 ms at 1 kHz, several times the estimator's
# settling after a step; the link-encoder glitch of docs/BUS.md is gone after one).
ENCODER_QUIET_TICKS = 20


@dataclass(frozen=True)
class FaultRule:
    code: FaultCode
    raised_when: str
    cause_present_while: str
    module_side: str


TABLE: tuple[FaultRule, ...] = (
    FaultRule(FaultCode.SENSOR_TIMEOUT,
              "sensor_timeout_cycles consecutive cycles without a valid JOINT_SENSORS frame of the joint "
              "(once any module has been heard)",
              "the joint's latest cycle brought no valid sensor frame",
              "nothing to clear: the module's frames coming back remove the cause"),
    FaultRule(FaultCode.E2E_CRC,
              "e2e_error_limit consecutive sensor or aux frames of the joint rejected, the last for its CRC",
              "the stream's latest frame was rejected (any E2E error)",
              "nothing to clear: good frames remove the cause"),
    FaultRule(FaultCode.E2E_COUNTER,
              "e2e_error_limit consecutive frames rejected, the last for its alive counter (repeated, or a "
              "step beyond e2e_max_delta_counter)",
              "the stream's latest frame was rejected",
              "nothing to clear: good frames remove the cause"),
    FaultRule(FaultCode.E2E_LENGTH,
              "e2e_error_limit consecutive frames rejected, the last for its length",
              "the stream's latest frame was rejected",
              "nothing to clear: good frames remove the cause"),
    FaultRule(FaultCode.ENCODER_JUMP,
              "a fresh motor or link angle differs from the estimator's one-tick prediction by more than "
              "encoder_jump_rad",
              f"a jump was seen in the last {ENCODER_QUIET_TICKS} ticks",
              "nothing to clear"),
    FaultRule(FaultCode.DEFLECTION_LIMIT,
              "|theta - q| beyond deflection_limit_rad on the joint",
              "the measured deflection is beyond the limit",
              "nothing to clear"),
    FaultRule(FaultCode.TORQUE_PLAUSIBILITY,
              "the strain-gauge ADC at a rail while the double-encoder torque of the same sample is more than "
              "torque_plausibility_Nm inside the gauge's full scale (a broken wire; a rail the encoders' torque "
              f"reaches is saturation, not a fault), or {SG_PLAUSIBILITY_SAMPLES} consecutive aux samples whose "
              "strain-gauge torque differs from the same sample's double-encoder torque by more than "
              "torque_plausibility_Nm (strain_gauge_check = 1)",
              "the latest aux sample is at a rail not explained by the load, or disagrees",
              "nothing to clear"),
    FaultRule(FaultCode.HEARTBEAT_TIMEOUT,
              "enabled, the host supervised (from its first HEARTBEAT until its goodbye or a fault; with "
              "heartbeat_supervision FROM_ENABLE from ENABLE on) and no HEARTBEAT (or ENABLE) from it for "
              "heartbeat_timeout_ms (default 500; 0: no supervision)",
              "only while enabled, so gone in FAULT: the RESET request is itself the host talking",
              "nothing to clear"),
    FaultRule(FaultCode.DRIVER_FAULT,
              "the module reports a latched driver fault: DRIVER_FAULT in JOINT_SENSORS, or FLT_OVERCURRENT, "
              "FLT_OVERTEMP, FLT_CMD_TIMEOUT or FLT_GATE_DRIVER in JOINT_AUX",
              "the module still reports it",
              "the module clears its latch on a FAULT_RESET rising edge in its command frame if the fault's "
              "cause is gone (gate driver healthy, temperature 10 K below the trip point, commands arriving); "
              "the firmware sends that edge on RESET_FAULT and answers once the modules' next sensor and aux "
              "frames show the result (OK), or NOT_ALLOWED with DRIVER_FAULT in VALUE"),
    FaultRule(FaultCode.ENCODER_ERROR,
              "the module flags ENC_MOTOR_ERR or ENC_LINK_ERR (e.g. a broken encoder wire)",
              "the module's latest sensor frame still flags it",
              "nothing to clear: the module reports the encoder's state each frame"),
    FaultRule(FaultCode.AUX_TIMEOUT,
              "e2e_error_limit consecutive aux periods (aux_period_ticks, plus 2 ticks of slack) without a "
              "JOINT_AUX frame of the joint: strain-gauge, current and temperature supervision would have "
              "stopped",
              "the stream's latest period passed without a frame",
              "nothing to clear: the stream coming back removes the cause"),
)
BY_CODE: dict[FaultCode, FaultRule] = {r.code: r for r in TABLE}
assert set(BY_CODE) == set(FaultCode) - {FaultCode.NONE}, "every fault code needs its row"


def markdown() -> str:
    out = ["# Faults", "",
           "Generated from `joint_firmware/faults.py` by `python -m joint_firmware.faults --markdown`; a test",
           "keeps this file in step with the table, and tests/test_faults.py walks it code by code.", "",
           "A fault latches FAULT: every drive disabled, every brake engaged, the code and joint in TELEM_STATE",
           "and a TELEM_EVENT. `RESET_FAULT` is accepted exactly when no cause of any fault remains; a refused",
           "RESET answers NOT_ALLOWED with the state in DETAIL and the code of a remaining cause in VALUE.", "",
           "| code | raised when | cause present while (RESET refused) | module side |",
           "|---|---|---|---|"]
    for r in TABLE:
        out.append(f"| {int(r.code)} `{r.code.name}` | {r.raised_when} | {r.cause_present_while} | {r.module_side} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m joint_firmware.faults", description="Print the fault table.")
    ap.add_argument("--markdown", action="store_true", help="as the Markdown of docs/FAULTS.md")
    args = ap.parse_args(argv)
    if args.markdown:
        sys.stdout.write(markdown())
    else:
        for r in TABLE:
            print(f"{int(r.code):2d} {r.code.name:<20} raised: {r.raised_when}\n{'':23} reset refused while: "
                  f"{r.cause_present_while}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
