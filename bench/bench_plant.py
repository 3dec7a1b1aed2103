"""Cost of one 1 ms plant tick: dynamics with substeps + joint electronics, frames in and out.

Run: .venv/bin/python bench/bench_plant.py
Per tick: the modules receive and check one command frame per joint (E2E),
supervise and update their drivers, the plant integrates 1 ms with RK4
substeps, and at SYNC the modules sample and emit their sensor frames (aux
frames every 10th tick). Command frames are built before timing starts: they
are the firmware's cost, not the plant's. The plant alone against its target
(issue 15: <= 20 us for 7 DoF without contact) is in bench_kernels.py.
"""
from __future__ import annotations

import platform
import statistics
import time

import can
import numpy as np

from hil_sim.electronics import JointElectronics
from hil_sim.plant import FlexibleJointPlant
from arm_description import load_builtin
from joint_firmware import protocol
from joint_firmware.e2e import AliveCounterTx


def command_frames(n: int, ticks: int, tau: np.ndarray, fd: bool = False) -> list[list[can.Message]]:
    alive = [AliveCounterTx() for _ in range(n)]
    out = []
    fd_codec = protocol.codec("JOINT_CMD_FD")
    for _ in range(ticks):
        if fd:
            v = {f"TAU_CMD_{j + 1}": round(float(tau[j]), 2) for j in range(n)}
            v.update({f"ENABLE_{j + 1}": 1 for j in range(n)})
            v.update({f"BRAKE_{j + 1}": 0 for j in range(n)})
            v.update({f"FAULT_RESET_{j + 1}": 0 for j in range(n)})
            v["ALIVE"] = alive[0].next()
            out.append([can.Message(arbitration_id=fd_codec.frame_id, is_extended_id=False, is_fd=True,
                                    bitrate_switch=True, data=fd_codec.encode(v))])
            continue
        frames = []
        for j in range(n):
            c = protocol.joint_frame("JOINT_CMD", j + 1)
            frames.append(can.Message(arbitration_id=c.frame_id, is_extended_id=False, data=c.encode(
                {"TAU_CMD": round(float(tau[j]), 2), "ENABLE": 1, "BRAKE": 0, "FAULT_RESET": 0,
                 "ALIVE": alive[j].next()})))
        out.append(frames)
    return out


def bench(robot_name: str, q0: np.ndarray, ticks: int = 3000, rounds: int = 3, fd: bool = False,
          substeps: int = 2) -> tuple[float, float, int]:
    best_median, best_p99 = float("inf"), float("inf")
    for _ in range(rounds):
        robot = load_builtin(robot_name)
        plant = FlexibleJointPlant(robot, substeps=substeps)
        plant.set_state(q0)
        elec = JointElectronics(robot, seed=1)
        frames = command_frames(robot.n, ticks, plant.gravity_Nm(q0), fd)
        samples = []
        t_s = 0.0
        for k in range(ticks):
            t0 = time.perf_counter()
            for m in frames[k]:
                elec.on_frame(m)
            tau_m, brake = elec.end_cycle(0.001)
            plant.step(0.001, tau_m, brake)
            t_s += 0.001
            elec.on_sync(t_s, plant.q, plant.theta, plant.dq, plant.dtheta)
            samples.append(time.perf_counter() - t0)
        samples.sort()
        best_median = min(best_median, statistics.median(samples) * 1e6)
        best_p99 = min(best_p99, samples[int(0.99 * len(samples))] * 1e6)
    return best_median, best_p99, plant.substeps


def numpy_op_us() -> float:
    """Calibration: one small-array numpy op here (this shared VM's speed varies up to 2x over minutes)."""
    import timeit
    x = np.ones(28)
    return min(timeit.repeat(lambda: x + x, number=20000, repeat=5)) / 20000 * 1e6


def main() -> None:
    print(f"machine: {platform.machine()} python {platform.python_version()}, {len(__import__('os').sched_getaffinity(0))} cores")
    print(f"calibration: one numpy op on a 28-vector = {numpy_op_us():.2f} us")
    print(f"{'robot':<8} {'commands':<10} {'substeps':>8} {'median_us':>10} {'p99_us':>8}")
    q7 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
    for name, q0, fd, sub in (("sea1", np.array([0.2]), False, 2), ("lwr7", q7, False, 2), ("lwr7", q7, True, 2)):
        med, p99, sub = bench(name, q0, fd=fd, substeps=sub)
        print(f"{name:<8} {'FD 1x20B' if fd else 'classic':<10} {sub:>8} {med:10.1f} {p99:8.1f}")
    # 2 substeps are the default (docs/PLANT.md); fewer is not an option for this arm, the plant says why
    try:
        FlexibleJointPlant(load_builtin("lwr7"), substeps=1).check_integrable(q7, 0.001)
        print("lwr7 at 1 substep: integrable")
    except ValueError as e:
        print(f"lwr7 at 1 substep: refused by check_integrable ({e})")
    print(f"calibration after: {numpy_op_us():.2f} us")


if __name__ == "__main__":
    main()
