"""The floor of the earlier design (Python around Pinocchio and the generated codecs): the peer the
compiled path (bench_kernels.py) replaced.

Run: .venv/bin/python bench/bench_floor.py
Every tick of the loop has to make some calls whatever the Python around them does:
- the plant: one Pinocchio ABA per RK4 stage (4 stages per substep, at the fewest substeps
  `check_integrable` accepts: 2 for the 7-DoF arm, 1 for the 1-DoF joint) and at least two vector
  operations per stage to form the stage's state (x + c k);
- the firmware: crba, Coriolis matrix and gravity for the observer, gravity again for the PD, and the
  steady-state Kalman update;
- the frames: per joint a sensor frame encoded (electronics) and decoded (firmware) through the DBC
  codecs with their CRC, the command frames both ways (one CAN FD frame for the 7-DoF arm as its
  scenarios send, one classic frame for the 1-DoF joint), the SYNC frame, each a can.Message.
This script times each of those calls alone (best of 5 repeats) and adds them up per tick. It does not
time the loop: bench_plant.py, bench_firmware.py and bench_loop.py do. The sum is a lower bound: the
real tick adds its bookkeeping, state machine, fault checks, telemetry, bus model and recording.
Budgets (issues 3, 4, 5): plant tick 100 us (7-DoF); firmware tick 60 us (7 joints); the whole lockstep
tick 100 us for 10x real time (7-DoF) and 20 us for 50x (1-DoF).
"""
from __future__ import annotations

import os
import platform
import timeit

import numpy as np
import pinocchio as pin

from arm_description import load_builtin
from hil_sim.plant import FlexibleJointPlant
from joint_firmware import protocol


def best_us(f, number: int = 20000) -> float:
    return min(timeit.repeat(f, number=number, repeat=5)) / number * 1e6


def frame_costs() -> dict[str, float]:
    """Encode + decode (with CRC) + can.Message of one sensor frame, of each command frame, of SYNC."""
    sens = protocol.joint_frame("JOINT_SENSORS", 1)
    v = {"MOTOR_COUNTS": 123456, "LINK_COUNTS": 654321, "ENC_MOTOR_ERR": 0, "ENC_LINK_ERR": 0,
         "DRIVER_ENABLED": 1, "BRAKE_ENGAGED": 0, "DRIVER_FAULT": 0, "ALIVE": 3}
    fd = protocol.codec("JOINT_CMD_FD")
    cv = {f"{s}_{j + 1}": 0 for j in range(7) for s in ("TAU_CMD", "ENABLE", "BRAKE", "FAULT_RESET")}
    cv["ALIVE"] = 1
    cmd = protocol.joint_frame("JOINT_CMD", 1)
    c1 = {"TAU_CMD": 1.5, "ENABLE": 1, "BRAKE": 0, "FAULT_RESET": 0, "ALIVE": 1}
    sync = protocol.codec("SYNC")
    return {
        "sensor frame": best_us(lambda: sens.decode(protocol.message(sens.frame_id, sens.encode(v)).data)),
        "FD command frame": best_us(lambda: fd.decode(protocol.message(fd.frame_id, fd.encode(cv), fd=True).data)),
        "classic command frame": best_us(lambda: cmd.decode(protocol.message(cmd.frame_id, cmd.encode(c1)).data)),
        "SYNC frame": best_us(lambda: sync.decode(protocol.message(sync.frame_id, sync.encode(
            {"SYNC_TICK": 1, "PROTOCOL_VERSION": protocol.PROTOCOL_VERSION})).data)),
    }


def fewest_substeps(robot, q: np.ndarray) -> int:
    for substeps in range(1, 9):
        try:
            FlexibleJointPlant(robot, substeps=substeps).check_integrable(q, 0.001)
            return substeps
        except ValueError:
            continue
    raise SystemExit(f"{robot.name}: not integrable at 8 substeps")


def floor(robot_name: str) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    robot = load_builtin(robot_name)
    model = robot.model
    data = model.createData()
    n = model.nv
    q, v, tau = np.full(n, 0.3), np.full(n, 0.1), np.zeros(n)
    x, k, xs = np.ones(4 * n), np.ones(4 * n), np.empty(4 * n)
    aba = best_us(lambda: pin.aba(model, data, q, v, tau))
    crba = best_us(lambda: pin.crba(model, data, q))
    cor = best_us(lambda: pin.computeCoriolisMatrix(model, data, q, v))
    grav = best_us(lambda: pin.computeGeneralizedGravity(model, data, q))
    # the stage state exactly as the plant forms it: two in-place operations, no allocation
    stage_state = best_us(lambda: (np.multiply(k, 0.5, out=xs), np.add(xs, x, out=xs)))
    vec = best_us(lambda: x + x)  # one small-array numpy operation: the other benches' calibration
    stages = 4 * fewest_substeps(robot, q)
    frames = frame_costs()
    command = ("1 FD command frame", frames["FD command frame"]) if n == 7 else \
        (f"{n} classic command frame", n * frames["classic command frame"])
    plant = {"ABA x %d stages" % stages: stages * aba, "stage state, 2 vector ops x %d" % stages: stages * stage_state}
    F, K3, X3 = np.eye(3), np.ones((3, 2 * n)), np.ones((3, 2 * n))
    z = np.ones(2 * n)

    def kalman():  # the steady-state update as the estimator runs it
        x3 = F @ X3
        x3 += K3 * (z - x3[0])
    firmware = {"crba + Coriolis + 2 gravity": crba + cor + 2 * grav, "Kalman update": best_us(kalman)}
    bus = {f"{n} sensor frame{'s' if n > 1 else ''}": n * frames["sensor frame"], command[0]: command[1],
           "SYNC": frames["SYNC frame"]}
    return {"plant": plant, "firmware": firmware, "frames": bus}, {"numpy op": vec, "aba": aba}


def main() -> None:
    print(f"machine: {platform.machine()} python {platform.python_version()}, "
          f"{len(os.sched_getaffinity(0))} cores, pin {pin.__version__}")
    budgets = {"lwr7": {"plant": 100.0, "firmware": 60.0, "tick": 100.0},
               "sea1": {"tick": 20.0}}
    for name in ("lwr7", "sea1"):
        parts, cal = floor(name)
        print(f"\n{name}: numpy op {cal['numpy op']:.2f} us, one ABA {cal['aba']:.2f} us")
        total = 0.0
        for group, items in parts.items():
            s = sum(items.values())
            total += s
            detail = ", ".join(f"{k} {val:.1f}" for k, val in items.items())
            b = budgets[name].get(group)
            share = f"  = {100 * s / b:.0f} % of the {b:g} us {group} budget" if b else ""
            print(f"  {group:<9} {s:6.1f} us  ({detail}){share}")
        b = budgets[name]["tick"]
        print(f"  {'tick':<9} {total:6.1f} us  floor of one lockstep tick = {100 * total / b:.0f} % of the "
              f"{b:g} us budget ({1000.0 / b:g}x real time)")


if __name__ == "__main__":
    main()
