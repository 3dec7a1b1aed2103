"""The firmware's runtime adapter on a real python-can bus (virtual), against the emulated joint modules."""
from __future__ import annotations

import subprocess
import sys
import threading
import time

import can
import numpy as np
import pinocchio as pin

from arm_description import load_builtin
from hil_sim.electronics import JointElectronics
from host_tools import builders
from joint_firmware import protocol
from joint_firmware.config import FirmwareConfig
from joint_firmware.core import Firmware
from joint_firmware.e2e import E2eResult
from joint_firmware.protocol import State
from joint_firmware.runtime import Runtime


def _runtime_and_module(fw: Firmware, robot, channel: str):
    """The runtime on one end of a virtual channel, a joint module's bus and electronics on the other,
    the joint held at 0.3 rad in static equilibrium."""
    fw_bus = can.Bus(interface="virtual", channel=channel)
    mod_bus = can.Bus(interface="virtual", channel=channel)
    q = np.array([0.3])
    theta = q + pin.computeGeneralizedGravity(robot.model, robot.model.createData(), q) / robot.array("stiffness_Nm_rad")
    return Runtime(fw, fw_bus), fw_bus, mod_bus, JointElectronics(robot, seed=0), q, theta


def test_runtime_runs_the_core_against_joint_modules_on_a_virtual_bus():
    channel = f"rt-{time.monotonic_ns()}"
    robot = load_builtin("sea1")
    # 200 Hz: a 3 ms sensor deadline leaves the module thread time even on a loaded 2-core CI machine
    # (late frames count as missing, and three misses are a fault: right for firmware, flaky for a test
    # whose module emulation shares the GIL with the runtime; 20 cycles = 100 ms of tolerated stall)
    fw = Firmware(FirmwareConfig.from_description(robot, dt_s=0.005, param_values={"sensor_timeout_cycles": 20}))
    rt, fw_bus, modules_bus, elec, q, theta = _runtime_and_module(fw, robot, channel)
    seen = {"sync": 0, "resp": []}
    stop = threading.Event()

    def modules():
        while not stop.is_set():
            m = modules_bus.recv(timeout=0.05)
            if m is None:
                continue
            if m.arbitration_id == protocol.codec("SYNC").frame_id:
                seen["sync"] += 1
                for f in elec.on_sync(0.0, q, theta, np.zeros(1), np.zeros(1)):
                    modules_bus.send(f)
                if seen["sync"] % 50 == 0 and not any(r["STATUS"] == 0 for r in seen["resp"]):
                    modules_bus.send(builders.enable(42))  # like a host: ask again until answered OK
            elif m.arbitration_id == protocol.codec("HOST_RESP").frame_id:
                seen["resp"].append(protocol.codec("HOST_RESP").decode(m.data))
            else:
                elec.on_frame(m)

    th = threading.Thread(target=modules, daemon=True)
    th.start()
    try:
        rt.run(ticks=300)
    finally:
        stop.set()
        th.join(1)
        fw_bus.shutdown()
        modules_bus.shutdown()
    assert seen["sync"] >= 250
    diag = (fw.state, fw.fault_code, fw.fault_joint, fw.counters, seen["resp"])
    assert any(r["SEQ"] == 42 and r["STATUS"] == 0 for r in seen["resp"]), diag
    assert fw.state is State.OPERATIONAL, diag


def test_the_runtime_cli_refuses_a_bad_bus_with_a_clear_message():
    p = subprocess.run([sys.executable, "-m", "joint_firmware", "-i", "no_such_interface", "-c", "x",
                        "--duration", "0.1"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 3
    assert "cannot open the bus" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "joint_firmware", "--robot", "no_such_arm.toml"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "no_such_arm.toml" in p.stderr and "Traceback" not in p.stderr
    # a 1-joint arm on CAN FD: its command in the FD frame's first slot (any joint count since issue 21)
    p = subprocess.run([sys.executable, "-m", "joint_firmware", "--robot", "sea1", "--fd", "-i", "virtual", "-c",
                        f"rt-fd-{time.monotonic_ns()}", "--duration", "0.05"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "1 joints at 1000 Hz" in p.stderr, p.stderr


def test_a_sensor_frame_after_its_deadline_is_late_in_the_next_cycle_and_a_host_request_is_not():
    # GIVEN the runtime on a virtual bus and a joint module answering each SYNC in the window
    channel = f"rt-late-{time.monotonic_ns()}"
    robot = load_builtin("sea1")
    fw = Firmware(FirmwareConfig.from_description(robot, dt_s=0.005))
    rt, fw_bus, mod_bus, elec, q, theta = _runtime_and_module(fw, robot, channel)
    sync_id = protocol.codec("SYNC").frame_id

    def answer_sync():
        m = mod_bus.recv(timeout=1.0)
        while m is not None and m.arbitration_id != sync_id:
            m = mod_bus.recv(timeout=1.0)
        assert m is not None
        return elec.on_sync(0.0, q, theta, np.zeros(1), np.zeros(1))

    try:
        for k in range(3):  # the frames are on the bus before the window closes (cycle() reads them)
            t_k = time.monotonic()
            th = threading.Thread(target=lambda: [mod_bus.send(f) for f in answer_sync()])
            th.start()
            rt.cycle(k, t_k + 0.02)  # a 25 ms window: room for the thread even on a loaded machine
            th.join()
        assert fw.missing == [0] and fw.counters["frames_late"] == 0
        # WHEN cycle 3's sensor frame comes after its deadline, together with a host request
        rt.cycle(3, time.monotonic() - 0.01)  # the window is already over: nothing arrives in it
        assert fw.missing == [1]
        for f in answer_sync():
            mod_bus.send(f)
        mod_bus.send(builders.enable(7))
        time.sleep(0.01)
        t_k = time.monotonic()
        th = threading.Thread(target=lambda: [mod_bus.send(f) for f in answer_sync()])
        th.start()
        rt.cycle(4, t_k + 0.02)
        th.join()
        # THEN in cycle 4 the stale frame is late (E2E-checked: no counter error from the fresh one after it),
        # the fresh one is used, and the host request is answered
        assert fw.counters["frames_late"] == 1 and rt.late_frames == 1
        counts = fw.sens_mon[0].counts
        assert fw.missing == [0] and counts[E2eResult.OK] == 5
        assert counts[E2eResult.COUNTER_SKIPPED] == counts[E2eResult.COUNTER_REPEATED] == 0
        resp = [protocol.codec("HOST_RESP").decode(m.data) for m in iter(lambda: mod_bus.recv(timeout=0.2), None)
                if m.arbitration_id == protocol.codec("HOST_RESP").frame_id]
        assert [r["SEQ"] for r in resp] == [7]
    finally:
        fw_bus.shutdown()
        mod_bus.shutdown()


def test_a_35_ms_stall_at_100_hz_skips_to_the_current_cycle_instead_of_faulting():
    channel = f"rt-stall-{time.monotonic_ns()}"
    robot = load_builtin("sea1")
    fw = Firmware(FirmwareConfig.from_description(robot, dt_s=0.01, param_values={"sensor_deadline_us": 6000}))
    rt, fw_bus, modules_bus, elec, q, theta = _runtime_and_module(fw, robot, channel)
    stop = threading.Event()

    def modules():
        while not stop.is_set():
            m = modules_bus.recv(timeout=0.05)
            if m is not None and m.arbitration_id == protocol.codec("SYNC").frame_id:
                for f in elec.on_sync(0.0, q, theta, np.zeros(1), np.zeros(1)):
                    modules_bus.send(f)
            elif m is not None:
                elec.on_frame(m)

    step = fw.step

    def stalling_step(rx, k, late=()):
        if k == 20:
            time.sleep(0.035)  # the process is descheduled for 3.5 cycles
        return step(rx, k, late)

    fw.step = stalling_step
    th = threading.Thread(target=modules, daemon=True)
    th.start()
    try:
        rt.run(60)
    finally:
        stop.set()
        th.join(2)
        fw_bus.shutdown()
        modules_bus.shutdown()
    assert rt.missed_cycles >= 3 and rt.cycles_run + rt.missed_cycles == 60
    assert fw.fault_code.name == "NONE" and fw.state is State.DISABLED


def test_a_core_that_raises_still_leaves_the_joints_disabled_and_braked():
    channel = f"rt-raise-{time.monotonic_ns()}"
    robot = load_builtin("sea1")
    fw = Firmware(FirmwareConfig.from_description(robot, dt_s=0.01))
    rt, fw_bus, listener, _, _, _ = _runtime_and_module(fw, robot, channel)
    step = fw.step

    def broken(rx, k, late=()):
        if k == 3:
            raise RuntimeError("a bug in the core")
        return step(rx, k, late)

    fw.step = broken
    try:
        try:
            rt.run(10)
        except RuntimeError:
            pass
        else:
            raise AssertionError("the core's exception must reach the caller")
        got = []
        while (m := listener.recv(timeout=0.2)) is not None:
            got.append(m)
    finally:
        fw_bus.shutdown()
        listener.shutdown()
    cmd = protocol.joint_frame("JOINT_CMD", 1)
    last = [cmd.decode(m.data) for m in got if m.arbitration_id == cmd.frame_id][-1]
    assert last["ENABLE"] == 0 and last["BRAKE"] == 1 and last["TAU_CMD"] == 0.0
