"""The timed bus's row path (frames between the bus's arrays and the participants' without python-can
messages) is the message path in other clothes: same deliveries, same firmware output, same loop."""
from __future__ import annotations

import random

import can
import numpy as np
import pytest

from hil_sim import canbus, scenario
from hil_sim.canbus import TimedBus
from hil_sim.loop import Loop, make_bus
from joint_firmware import wire

CYCLIC = frozenset({0x101, 0x102})


def _frames(rng: random.Random, n: int) -> list[tuple[str, can.Message, float]]:
    out = []
    for _ in range(n):
        fd = rng.random() < 0.5
        length = rng.choice([0, 1, 8, 12, 20, 64] if fd else [0, 1, 5, 8])
        fid = rng.choice([0x080, 0x101, 0x102, 0x200, 0x300, 0x7FF])
        out.append((rng.choice("ab"), can.Message(arbitration_id=fid, is_extended_id=False, is_fd=fd, bitrate_switch=fd,
                                                  data=bytes(rng.randrange(256) for _ in range(length))),
                    rng.uniform(0.0, 0.03)))
    return sorted(out, key=lambda x: x[2])


def _bus(rows: bool) -> TimedBus:
    bus = TimedBus(1_000_000, 2_000_000, 1e-3, CYCLIC)
    bus.add_node("a", canbus.NodeConfig(tx_queue_frames=1000))
    bus.add_node("b", canbus.NodeConfig(tx_queue_frames=1000))
    bus.add_node("all", rows=rows)
    bus.add_node("some", accept=frozenset({0x080, 0x102, 0x7FF}), rows=rows)
    return bus


def _key(m: can.Message) -> tuple:
    return (m.timestamp, m.arbitration_id, m.is_fd, m.bitrate_switch, bytes(m.data), m.dlc)


def test_a_row_node_receives_what_a_python_node_with_the_same_filter_receives():
    """Random traffic, queues and cyclic replacement on a slow bus: the row nodes' inboxes (read as
    messages and as rows) equal the Python nodes' of a second bus, frame by frame, at every window."""
    frames = _frames(random.Random(3), 300)
    py, rw = _bus(False), _bus(True)
    rows_seen, py_seen = [], []
    i = 0
    for w in range(1, 81):
        t_end = w * 0.0005
        while i < len(frames) and frames[i][2] < t_end:
            sender, m, t = frames[i]
            for bus in (py, rw):
                bus.send(sender, can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, is_fd=m.is_fd,
                                             bitrate_switch=m.bitrate_switch, data=m.data), t)
            i += 1
        py.run_until(t_end)
        rw.run_until(t_end)
        py_seen += [(n, _key(m)) for n in ("all", "some") for m in py.receive(n)]
        got = [("all", _key(m)) for m in rw.receive("all")]
        count, rbi, rbt, rbd = rw.take_rows("some")
        got += [("some", (float(rbt[k]), int(rbi[k, canbus.RB_FID]), bool(rbi[k, canbus.RB_FD]),
                          bool(rbi[k, canbus.RB_BRS]), bytes(rbd[k, :rbi[k, canbus.RB_N]]), int(rbi[k, canbus.RB_DLC])))
                for k in range(count)]
        rows_seen += got
    assert len(py_seen) > 100 and rows_seen == py_seen
    assert py.overwritten_by_id == rw.overwritten_by_id and sum(py.overwritten_by_id.values()) > 0
    for n in ("all", "some"):
        assert py.nodes[n].rx_frames == rw.nodes[n].rx_frames
    assert py.stats(0.04) == rw.stats(0.04)


def test_frames_sent_as_rows_go_out_as_the_same_frames_as_messages():
    """send_rows and send give the same bus: same order, times, statistics, and taps see equal messages."""
    frames = _frames(random.Random(5), 300)
    by_msg, by_row = _bus(True), _bus(True)
    seen = {id(by_msg): [], id(by_row): []}
    for bus in (by_msg, by_row):
        bus.add_tap(lambda m, s, out=seen[id(bus)]: out.append((s, _key(m), m.is_rx, m.is_extended_id)))
    for sender, m, t in frames:
        by_msg.send(sender, m, t)
        one = np.ones(1, dtype=np.int64)
        data = np.zeros((1, 64), dtype=np.uint8)
        data[0, :len(m.data)] = np.frombuffer(bytes(m.data), dtype=np.uint8)
        fd = np.array([m.is_fd], dtype=np.uint8)
        by_row.send_rows(1, one * by_row.nodes[sender].index, one * m.arbitration_id, fd, fd, one * len(m.data), data,
                         np.full(1, t))
    for bus in (by_msg, by_row):
        bus.run_until(0.05)
    assert len(seen[id(by_msg)]) > 200 and seen[id(by_msg)] == seen[id(by_row)]
    assert by_msg.stats(0.05) == by_row.stats(0.05)


def test_a_full_receive_fifo_loses_frames_and_counts_them():
    bus = TimedBus(1_000_000, None, 1e-3, frozenset())
    bus.add_node("a", canbus.NodeConfig(tx_queue_frames=1000))
    bus.add_node("r", rows=True)
    for k in range(canbus.RB_CAP + 10):
        bus.send("a", can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes([k & 0xFF])), 0.0)
    bus.run_until(1.0)
    count, rbi, _, rbd = bus.take_rows("r")
    assert count == canbus.RB_CAP and bus.nodes["r"].rx_overflow == 10 and bus.nodes["r"].rx_frames == canbus.RB_CAP
    assert [int(rbd[k, 0]) for k in range(3)] == [0, 1, 2]  # the oldest are kept, in order
    assert bus.stats(1.0)["nodes"][1]["rx_overflow"] == 10


def test_the_firmware_steps_the_same_on_rows_as_on_messages():
    """Two cores on one closed loop's controller frames, one through step, one through step_rows:
    identical frames out, tick by tick, through enable, a move and an impact."""
    from joint_firmware.core import Firmware
    from hil_sim.loop import firmware_config
    sc = scenario.load("hand_impact", {"duration_s": "0.8"})
    loop = Loop(sc)
    loop.one_call = False  # the tick in one call does not go through step_rows (test_hil_loop.py has it)
    twin = Firmware(firmware_config(sc))
    compared = 0
    orig = loop.fw.step_rows

    def both(count, rows, data, late, tick):
        msgs = [can.Message(arbitration_id=int(rows[i, wire.ROW_FID]), is_extended_id=False,
                            is_fd=bool(rows[i, wire.ROW_FD]), bitrate_switch=bool(rows[i, wire.ROW_BRS]),
                            data=bytes(data[i, :rows[i, wire.ROW_N]])) for i in range(count)]
        late_msgs = [m for m, x in zip(msgs, late[:count]) if x]
        on_time = [m for m, x in zip(msgs, late[:count]) if not x]
        out = [(m.arbitration_id, bytes(m.data), m.is_fd) for m in twin.step(on_time, tick, late_msgs)]
        orig(count, rows, data, late, tick)
        mine = [(m.arbitration_id, bytes(m.data), m.is_fd) for m in loop.fw.tx_messages()]
        assert mine == out, tick
        nonlocal compared
        compared += len(out)

    loop.fw.step_rows = both
    loop.run()
    assert compared > 1000 and twin.state == loop.fw.state and twin.counters == loop.fw.counters
    assert any(e[1].startswith("collision") for e in twin.events)


@pytest.mark.parametrize("strategy", ["REFLEX", "STOP"])  # STOP holds on the brakes
def test_the_firmware_quiet_path_sends_what_its_step_by_step_path_sends_through_impact_reaction_and_hold(
        strategy, tmp_path):
    """Two cores on one closed loop's controller frames, one with the compiled quiet tick (kernels.quiet_tick),
    one without (each step from Python): identical frames and residuals tick by tick through enable, a move,
    the impact, the reaction and the HOLD after it; the quiet path taken while moving and while holding.
    Then the same loop with its quiet ticks in one call (lockstep.lockstep_tick, which does not go through
    step_rows): every frame on the bus and the plant's state the same, most quiet ticks in that call."""
    from joint_firmware.core import QUIET_HOLD, QUIET_MOVE, TEL_KERNEL, TEL_PYTHON, Firmware
    from joint_firmware.protocol import Strategy
    from hil_sim.loop import firmware_config
    from hil_sim.recorder import McapRecorder
    sc = scenario.load("hand_impact", {"duration_s": "1.6", "reflex_strategy": str(int(Strategy[strategy]))})
    loop = Loop(sc)
    loop.one_call = False
    rec = McapRecorder(tmp_path / "joined.mcap", sc.robot.n, sc.firmware_params)
    loop.bus.add_row_tap(rec.frame_rows)
    twin = Firmware(firmware_config(sc))
    twin.quiet_path = False
    taken = {QUIET_MOVE: 0, QUIET_HOLD: 0}
    orig = loop.fw.step_rows
    packed = {TEL_KERNEL: 0, TEL_PYTHON: 0}
    telemetry = loop.fw.quiet_telemetry

    def count_telemetry():
        how = telemetry()
        packed[how] = packed.get(how, 0) + 1
        return how
    loop.fw.quiet_telemetry = count_telemetry

    def both(count, rows, data, late, tick):
        twin.step_rows(count, rows, data, late, tick)
        quiet = loop.fw._quiet()
        orig(count, rows, data, late, tick)
        if quiet:
            taken[quiet] += 1
        a, b = loop.fw, twin
        assert a.tx_count == b.tx_count, tick
        c = a.tx_count
        assert (a.tx_ids[:c].tolist(), a.tx_len[:c].tolist(), a.tx_data[:c].tolist()) == \
            (b.tx_ids[:c].tolist(), b.tx_len[:c].tolist(), b.tx_data[:c].tolist()), tick
        assert a.r.tolist() == b.r.tolist() and a.state is b.state, tick

    loop.fw.step_rows = both
    loop.run()
    rec.close()
    states = [s.name for _, s in twin.sm.history]
    assert "REACTION" in states and states[-1] == "HOLD" and twin.counters == loop.fw.counters
    assert taken[QUIET_MOVE] > 300 and taken[QUIET_HOLD] > 400, taken
    # the telemetry packed inside the quiet tick while moving and holding, by the Python side in HOLD while the
    # identified contact's frames repeat with it
    assert packed[TEL_KERNEL] > 30 and packed[TEL_PYTHON] > 30, packed
    assert twin.brake_in_hold is (strategy == "STOP")
    one = Loop(sc)
    rec = McapRecorder(tmp_path / "one.mcap", sc.robot.n, sc.firmware_params)
    one.bus.add_row_tap(rec.frame_rows)
    one.run()
    rec.close()
    assert (tmp_path / "one.mcap").read_bytes() == (tmp_path / "joined.mcap").read_bytes()
    assert one.plant.x.tolist() == loop.plant.x.tolist() and one.fw.counters == loop.fw.counters
    assert one.one_call_ticks > 0.8 * (taken[QUIET_MOVE] + taken[QUIET_HOLD]), (one.one_call_ticks, taken)


def test_the_loop_runs_the_same_on_row_nodes_as_on_python_nodes():
    """hand_impact for 0.5 s on the default bus (row nodes: the row path) and on a bus whose nodes are
    Python nodes (the message path): the same frames, at the same times, and the same plant."""
    sc = scenario.load("hand_impact", {"duration_s": "0.5"})
    rows = Loop(sc)
    real = make_bus(sc, sc.robot.n)
    plain = TimedBus(real.bitrate, real.data_bitrate, real.cycle_s, real.cyclic_ids)
    for name, node in real.nodes.items():
        plain.add_node(name, node.cfg, node.accept)
    msgs = Loop(sc, bus=plain)
    assert rows._rows and not msgs._rows
    seen = {}
    for lp in (rows, msgs):
        out = seen[id(lp)] = []
        lp.bus.add_tap(lambda m, s, out=out: out.append((s, _key(m))))
        lp.run()
    assert len(seen[id(rows)]) > 5000 and seen[id(rows)] == seen[id(msgs)]
    assert np.array_equal(rows.plant.x, msgs.plant.x)
    assert rows.bus.stats(0.5) == msgs.bus.stats(0.5)


def test_extended_and_remote_frames_reach_the_row_controller_as_foreign_never_as_sensor_frames():
    """An outside node sends extended frames (one with a sensor frame's number as its ID) and a remote
    frame during a run: the controller takes them as foreign, none counts as a late sensor frame, and
    the run goes on as without them."""
    from joint_firmware import protocol
    sc = scenario.load("hand_impact", {"duration_s": "0.05"})
    lp, ref = Loop(sc), Loop(sc)
    sensor = protocol.joint_frame("JOINT_SENSORS", 1).frame_id
    for k in range(10):
        t = 0.0007 + k * 0.004  # after the sensor deadline, at the lowest priorities: they delay nothing that counts
        alias = (0x7FF << 18) | sensor  # its low 11 bits are JOINT_SENSORS_1's ID
        lp.bus.send("outside", can.Message(arbitration_id=alias, is_extended_id=True, data=bytes(8)), t)
        lp.bus.send("outside", can.Message(arbitration_id=0x1FFFFF0 + k, is_extended_id=True, data=bytes(4)), t)
        lp.bus.send("outside", can.Message(arbitration_id=0x7F0, is_extended_id=False, is_remote_frame=True, dlc=2), t)
    lp.run()
    ref.run()
    assert lp.fw.counters["frames_foreign"] - ref.fw.counters["frames_foreign"] == 30
    assert lp.fw.counters["frames_late"] == ref.fw.counters["frames_late"] and lp.late_frames == ref.late_frames
    assert lp.fw.state == ref.fw.state and lp.fw.counters["frames_bad"] == ref.fw.counters["frames_bad"]


@pytest.mark.parametrize("name", ["hand_impact", "bus_off_joint"])
def test_the_run_summary_reads_the_same_from_the_bus_frame_log_as_from_its_messages(name):
    """`hil-sim run` reads its summary (detections with the identified contact, reflex states, faults, the
    residual and state series) from the telemetry on the bus. On the timed bus it takes the frames from the
    bus's frame log (a row tap: no message, no event per frame, so the tick stays one compiled call):
    the same reading, field for field, as from the frames as python-can messages, on one run."""
    from hil_sim.faults import FaultInjector
    from hil_sim.run import RunCollector, RunResult
    sc = scenario.load(name, {"duration_s": "1.5"})
    loop = Loop(sc)
    by_rows, by_msgs = RunResult(sc.name, sc.seed, sc.duration_s), RunResult(sc.name, sc.seed, sc.duration_s)
    rows_c, msgs_c = RunCollector(sc, by_rows), RunCollector(sc, by_msgs)
    loop.bus.add_row_tap(rows_c.frame_rows)
    loop.bus.add_tap(msgs_c, msgs_c.ids)
    injector = FaultInjector(loop, sc.faults)
    for k in range(int(round(sc.duration_s / sc.dt_s))):
        injector.before_tick(k * sc.dt_s)
        loop.tick()
    got = [(r.detections, r.reflex, r.faults, r.series) for r in (by_rows, by_msgs)]
    assert got[0] == got[1]
    assert len(by_rows.series["t_r"]) > 100 and len(by_rows.series["state"]) > 50
    if name == "hand_impact":
        assert by_rows.detections and "identified_link" in by_rows.detections[0] and len(by_rows.reflex) >= 2
    else:
        assert by_rows.faults


def _ideal_run(name: str, path, monkeypatch, rows: bool, one_call: bool):
    """run_scenario of a scenario on the ideal bus with the loop's row path and one call on or off; the
    recording's bytes, the summary, the loop (its bus's send() calls counted)."""
    from hil_sim import run as run_mod

    made = []

    class Chosen(Loop):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.ideal_rows = self.ideal_rows and rows
            self.one_call = one_call
            self.sends = 0
            send = self.bus.send

            def counted(*args, **kw):
                self.sends += 1
                return send(*args, **kw)
            self.bus.send = counted
            made.append(self)

    monkeypatch.setattr(run_mod, "Loop", Chosen)
    res = run_mod.run_scenario(scenario.load(name), path)
    monkeypatch.undo()
    return path.read_bytes(), res.to_json(), made[0]


@pytest.mark.parametrize("name", ["sea_impact", "chest_impact"])
def test_the_ideal_bus_runs_the_same_as_rows_in_one_call_as_rows_and_as_messages(name, tmp_path, monkeypatch):
    """GIVEN a shipped scenario on the ideal bus (sea_impact: 1-DoF, classic command frames, aux frames, a
    reflex, HOLD and the acknowledge; chest_impact: 7-DoF, one FD command frame for all modules) WHEN it
    runs recorded with its frames as python-can messages, as rows, and as rows with the quiet tick in one
    compiled call (lockstep.ideal_tick) THEN the three record the same MCAP bytes and the same summary
    (detections, reflex, contacts, forces, the ideal bus's load priced from the rows as from the messages),
    and the two row paths send no frame as a message but the scripted host's."""
    runs = {}
    for key in ((False, False), (True, False), (True, True)):
        runs[key] = _ideal_run(name, tmp_path / f"{key[0]}{key[1]}.mcap", monkeypatch, *key)
    (mcap, summary, msgs), (_, _, rows), (_, _, one) = runs[False, False], runs[True, False], runs[True, True]
    for key in ((True, False), (True, True)):
        assert runs[key][0] == mcap, key
        assert runs[key][1] == summary, key
    assert summary["detections"] and summary["bus"]["load_mean"] > 0.01 and summary["bus"]["frames"] > 10_000
    ticks = summary["ticks"]
    assert msgs.sends > 3 * ticks and rows.sends == one.sends == 0  # the host's frames go to the log, not send()
    assert msgs.one_call_ticks == rows.one_call_ticks == 0 and one.one_call_ticks > 0.6 * ticks, one.one_call_ticks
    assert np.array_equal(one.plant.x, msgs.plant.x) and one.fw.counters == msgs.fw.counters


def test_the_ideal_bus_hands_its_row_taps_every_frame_its_message_taps_get():
    """GIVEN an ideal-bus loop with a row tap and a message tap (a python-can log writer, say) WHEN it runs
    THEN the message tap puts the loop on its message path and the row tap still gets every frame, in the
    same order, with the same fields; and without the message tap (the row path) the row tap gets the same."""
    sc = scenario.load("sea_impact", {"duration_s": "0.4"})

    def rows_of(lp):
        out = []

        def tap(count, lgi, lgt, lgd):
            out.extend((float(lgt[k]), *lgi[k].tolist(), bytes(lgd[k, :lgi[k, canbus.LG_N]])) for k in range(count))
        lp.bus.add_row_tap(tap)
        return out

    both, alone = Loop(sc), Loop(sc)
    got_both, got_alone, msgs = rows_of(both), rows_of(alone), []
    both.bus.add_tap(lambda m, s: msgs.append((m.timestamp, m.arbitration_id, m.is_fd, bytes(m.data), s)))
    both.run()
    alone.run()
    assert alone.one_call_ticks > 200 and both.one_call_ticks == 0
    assert len(msgs) > 1000 and got_both == got_alone  # 1,328: SYNC, sensor, aux, command and telemetry frames
    senders = alone.bus.senders
    as_msgs = [(t, fid, bool(flags & canbus.EF_FD), data, senders[sender])
               for t, fid, flags, dlc, n, sender, data in got_both]
    assert as_msgs == msgs
    assert {s for *_, s in msgs} == {"controller", "joints", "host"}
