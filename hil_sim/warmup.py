"""Compile (or load from the cache) every kernel of the simulator and the firmware before a run:
`hil-sim run` and `serve` call `ensure()`, which says so on stderr when it is a compile (on a complete cache
`run` and re-runs load each kernel at its first call instead: `ensure(preload=False)`)."""
from __future__ import annotations

import numpy as np

from arm_description import jit


def warm_plant() -> None:
    """One tick of a plant with every kind of contact and load, each kernel entry called once."""
    from arm_description import load_builtin
    from .contacts import BodyRegionContact, ForceProfile, LinkPoint, SphereContact, WallContact
    from .iso15066 import REGIONS
    from .plant import FlexibleJointPlant

    robot = load_builtin("sea1")
    pt = LinkPoint(link=1, offset_m=np.array([0.3, 0.0, 0.0]))
    region = next(iter(REGIONS.values()))
    contacts = [WallContact("w", pt, surface_m=np.array([0.0, 0.0, 5.0]), normal=np.array([0.0, 0.0, -1.0])),
                SphereContact("s", pt, center_m=np.array([5.0, 0.0, 0.0]), radius_m=0.1),
                BodyRegionContact("b", pt, region, surface_m=np.array([0.0, 5.0, 0.0]),
                                  normal=np.array([0.0, -1.0, 0.0]))]
    forces = [ForceProfile("j", "step", 0.0, 1.0, joint=1),
              ForceProfile("p", "ramp", 0.0, 1.0, duration_s=0.1, point=pt)]
    plant = FlexibleJointPlant(robot, contacts=contacts, forces=forces)
    plant.set_state(np.zeros(1))
    plant.step(0.001, np.zeros(1), np.zeros(1), 0.0003)
    plant.effective_delay_s(0.001, 0.0003)  # from Python on the loop's Python path (fault rules on the bus)
    plant.step(0.001)
    plant.update_truth()
    plant.derivative(0.0, plant.x)
    plant.stability_margins(np.zeros(1), 0.001)
    plant.joint_torques_of_force(1, np.zeros(3), np.ones(3))


def warm_electronics() -> None:
    """The joint modules: sampling with and without the aux frame, a classic and an FD command, a cycle."""
    from arm_description import load_builtin
    from joint_firmware import protocol
    from .electronics import JointElectronics

    elec = JointElectronics(load_builtin("sea1"), seed=0)
    z = np.zeros(1)
    elec.on_sync(0.0, z, z, z, z)
    elec.on_sync(0.001, z, z, z, z)
    for name in ("JOINT_CMD_1", "JOINT_CMD_FD"):
        c = protocol.codec(name)
        elec.on_frame(protocol.message(c.frame_id, bytes(c.length), 0.0, c.is_fd))
        elec.on_command_row(c.frame_id, np.zeros(64, dtype=np.uint8), c.length)
    elec.end_cycle(0.001, 0.0005)


def warm_bus() -> None:
    """The timed bus through every kernel entry: classic, FD, extended and remote frames, a watched ID,
    a fault rule's decision, a babbler, the load of both bus models."""
    import random

    import can

    from .canbus import Babbler, CycleLoad, FrameRule, TimedBus, late_flags
    from .canframe import frame_bits

    bus = TimedBus(1_000_000, 5_000_000, 1e-3, frozenset({0x100}))
    for name in ("a", "b"):
        bus.add_node(name)
    bus.watch(0x080, lambda msg, t: None)
    bus.rules.append(FrameRule("corrupt", frozenset({0x7FF}), 0.0, 1.0, 1.0, random.Random(0)))
    bus.babblers.append(Babbler("c", can.Message(arbitration_id=0x7F0, is_extended_id=False, data=bytes(8)),
                                0.0005, 0.0006))
    frames = [can.Message(arbitration_id=0x080, is_extended_id=False, data=bytes(2)),
              can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(20), is_fd=True, bitrate_switch=True),
              can.Message(arbitration_id=0x1234567, is_extended_id=True, data=bytes(8)),
              can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=2)]
    for m in frames:
        frame_bits(m)
        bus.send("a", m, 0.0)
    bus.run_until(0.001)
    bus.receive("b")
    # the row path: frames queued from rows, received into a row node's arrays
    rows = bus.add_node("r", accept=frozenset({0x100, 0x080}), rows=True)
    one = np.ones(1, dtype=np.int64)
    bus.send_rows(1, one * bus.nodes["a"].index, one * 0x100, np.ones(1, dtype=np.uint8), np.ones(1, dtype=np.uint8),
                  one * 8, np.zeros((1, 8), dtype=np.uint8), np.full(1, 0.0011))
    bus.run_until(0.002)
    bus.take_inboxes(np.array([rows.index], dtype=np.int64), np.zeros(1), 0.001, 0x080, 0x100,
                     np.zeros((4, 2), dtype=np.int64))
    bus.receive("r")
    count, rbi, rbt, _ = bus.take_rows("r")
    late_flags(count, rbi, rbt, np.zeros(2048, dtype=np.uint8), 0.0, np.zeros(4, dtype=np.uint8))
    CycleLoad(1e-3).add_demand(0.0, 1e-4)


def _timed_loop():
    from . import scenario
    from .loop import Loop

    return Loop(scenario.parse('robot = "sea1"\nduration_s = 0.002\n[bus]\nmodel = "timed"\n'))


def warm_sampling() -> None:
    """The kernel that joins the bus and the modules' SYNC sampling (kernels.bus_run_sampling), called as
    the loop calls it (constructing a loop compiles no firmware kernel but the E2E monitors' reset)."""
    _timed_loop()._run_sampling(0.0005)


def warm_cycle_end() -> None:
    """The kernel of the cycle's end (kernels.cycle_end: bus, modules, plant), called as the loop calls it."""
    _timed_loop()._cycle_end(0.001, 0.0)


def warm_lockstep() -> None:
    """The quiet tick in one call (lockstep.lockstep_tick) and its bag's constructor, called with a real
    loop's arguments (it stops at once on this loop's unready firmware: the call only compiles it)."""
    from . import lockstep
    lp = _timed_loop()
    fw = lp.fw
    enc, sg, aux = lp.elec.sample_inputs()
    for hold in (False, True):
        _, varying, out = fw.quiet_varying(hold)
        lockstep.lockstep_tick(0, 0.0, 0.0005, 0.0006, 0.001, False, fw.rx_cap, enc, sg, *varying, lp.plant.t_s, out,
                               True, lp._lockstep_bag(aux))


def warm_ideal() -> None:
    """The ideal bus's row path as the loop takes it: its frame log (canbus.log_rows), meter
    (canbus.log_demand) and the run summary's collector (canbus.log_pick) over two ticks, and the quiet
    tick in one call (lockstep.ideal_tick) with a real loop's arguments (rx_cap -1 stops it after the
    sampling: the call only compiles it)."""
    from . import lockstep, scenario
    from .loop import Loop
    from .run import IdealBusMeter, RunCollector, RunResult

    lp = Loop(scenario.parse('robot = "sea1"\nduration_s = 0.002\n'))
    meter = IdealBusMeter(1_000_000, 5_000_000, lp.dt)
    lp.bus.add_row_tap(meter.frame_rows)
    lp.bus.add_row_tap(RunCollector(lp.sc, RunResult(lp.sc.name, lp.sc.seed, lp.sc.duration_s)).frame_rows)
    lp.run()
    fw = lp.fw
    enc, sg, aux = lp.elec.sample_inputs()
    _, varying, out = fw.quiet_varying(False)
    lockstep.ideal_tick(0, 0.0, 0.0005, False, -1, enc, sg, *varying, lp.plant.t_s, out, True, lp._lockstep_bag(aux))


def warm_loop() -> None:
    """Two cycles of a 1-DoF loop on the timed bus: everything the loop joins, with a real run's types."""
    _timed_loop().run()


def warm_all() -> None:
    from joint_firmware.warmup import warm_firmware
    warm_firmware()
    warm_plant()
    warm_electronics()
    warm_bus()
    warm_loop()  # last: what it joins is compiled (or loaded) by then
    warm_lockstep()
    warm_ideal()


def _warm_here() -> None:
    """The half of a cold compile this process does (the other: _CHILD, in a second process). Balanced by
    measurement (2026-12-16, serial: firmware with its quiet tick 19.4 s, bus 10.6 s, plant and modules
    9.2 s, the two joined kernels about 4 s each, each of those recompiling what it joins): the firmware
    and then the cycle's end here, by when the child has put the bus, plant and modules into the cache."""
    from joint_firmware.warmup import warm_firmware
    warm_firmware()
    warm_cycle_end()
    warm_lockstep()


# the ideal bus's one call last: by then this process has the firmware's kernels from the cache
_CHILD = ("from hil_sim.warmup import warm_bus, warm_plant, warm_electronics, warm_sampling, warm_ideal; "
          "warm_bus(); warm_plant(); warm_electronics(); warm_sampling(); warm_ideal()")


def ensure(preload: bool = True) -> float | None:
    """preload False: on a complete cache, load each kernel at its first call (jit.ensure_compiled)."""
    return jit.ensure_compiled(warm_all, split=(_warm_here, _CHILD), preload=preload)
