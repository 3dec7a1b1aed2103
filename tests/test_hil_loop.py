"""The HIL loop through the real CLI: hil-sim run and hil-sim serve, MCAP, logs, real python-can clients."""
from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time

import can
import cantools
import numpy as np
import pytest
from netutil import free_port, wait_for_port

from hil_sim import scenario
from hil_sim.recorder import read_messages
from hil_sim.scene3d import DESCRIPTION_SCHEMA
from host_tools.recorder import SCHEMAS
from joint_firmware import protocol

HIL = [sys.executable, "-m", "hil_sim.cli"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def hil(*args, timeout=300, cwd=None, env=None):
    return subprocess.run(HIL + list(args), capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=dict(ENV, **(env or {})))


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    p = hil("run", "--duration", "1.2", "--json", "--out", str(d / "a.mcap"), "--log", str(d / "a.asc"),
            "--plot", str(d / "a.png"), cwd=d)
    assert p.returncode == 0, p.stderr
    return d, json.loads(p.stdout)


def test_run_json_times_carry_no_float_noise(default_run):
    """Every time in the summary is whole microseconds (0.721, not 0.7210000000000005), forces whole mN."""
    _, doc = default_run
    times = [c[k] for c in doc["contacts"] for k in ("onset_s", "release_s") if c[k] is not None]
    times += [d["t_s"] for d in doc["detections"]] + [t for t, _ in doc["reflex"]] + [f["t_s"] for f in doc["faults"]]
    assert len(times) >= 5 and all(t == round(t, 6) and len(repr(t)) <= 10 for t in times), times
    forces = [c[k] for c in doc["contacts"] for k in ("peak_force_N", "quasi_static_force_N")]
    assert all(f == round(f, 3) for f in forces)


def test_run_json_summary_has_the_stable_keys_and_the_facts_of_the_default_scenario(default_run):
    _, doc = default_run
    for key in ("scenario", "seed", "duration_s", "ticks", "frames", "contacts", "detections", "detection_delay_ms",
                "reflex", "faults"):
        assert key in doc
    assert doc["scenario"] == "hand_impact" and doc["ticks"] == 1200 and doc["duration_s"] == 1.2
    (c,) = doc["contacts"]
    assert set(c) >= {"link", "region", "onset_s", "release_s", "peak_force_N", "quasi_static_force_N",
                      "limit_transient_N", "limit_quasi_static_N"}
    assert c["link"] == 7 and c["region"] == "hand" and c["limit_transient_N"] == 280 and c["limit_quasi_static_N"] == 140
    assert 0.5 < c["onset_s"] < 1.0 and c["peak_force_N"] > 20
    kinds = [d["kind"] for d in doc["detections"]]
    base = {"t_s", "kind", "joint", "isolated_link"}
    ident = {"identified_link", "candidate_links", "contact_point_m", "identified_at_s", "force_N", "force_norm_N",
             "misfit_Nm"}  # on the episode's first detection, once its identification is done
    assert "collision" in kinds and all(set(d) in (base, base | ident) for d in doc["detections"])
    assert set(doc["detections"][0]) == base | ident and sum(set(d) == base | ident for d in doc["detections"]) == 1
    assert 0 < doc["detection_delay_ms"] < 20
    assert [s for _, s in doc["reflex"]][:4] == ["DISABLED", "OPERATIONAL", "CONTACT", "REACTION"]
    assert doc["faults"] == []


@pytest.mark.parametrize("seconds", [1.03, 1.2])
def test_a_contact_reports_its_release_only_when_it_no_longer_touches_at_the_end(tmp_path, seconds):
    # GIVEN the default run ended between the hand's last release (1.024 s) and its return against the
    # stopped arm (1.038 s, then resting there), or after that return
    from hil_sim.run import run_scenario
    res = run_scenario(scenario.load("hand_impact", {"duration_s": str(seconds)}), tmp_path / "r.mcap")
    (c,) = res.to_json()["contacts"]
    # THEN the summary agrees with the recorded ground truth tick by tick
    truth = [json.loads(data) for topic, _, data in read_messages(tmp_path / "r.mcap") if topic == "/sim/truth"]
    touching = [(m["t_s"], m["contacts"][0]["in_contact"]) for m in truth]
    releases = [t for (_, a), (t, b) in zip(touching, touching[1:]) if a and not b]
    assert releases and c["in_contact_at_end"] is touching[-1][1]
    if touching[-1][1]:
        assert c["release_s"] is None  # still touching: not released, whatever bounces came before
    else:
        assert abs(c["release_s"] - releases[-1]) < 1e-9
    assert c["in_contact_at_end"] is (seconds == 1.2)


def test_run_writes_a_foxglove_readable_mcap_with_raw_and_decoded_topics(default_run):
    d, doc = default_run
    msgs = read_messages(d / "a.mcap")
    topics = {t for t, _, _ in msgs}
    assert {"/can", "/joint_states", "/firmware/residuals", "/firmware/state", "/firmware/events", "/sim/truth"} <= topics
    can_msgs = [json.loads(data) for t, _, data in msgs if t == "/can"]
    assert len(can_msgs) == doc["frames"]
    sync = next(m for m in can_msgs if m["arbitration_id"] == 0x080)
    v = protocol.codec("SYNC").decode(base64.b64decode(sync["data"]))
    assert v["PROTOCOL_VERSION"] == protocol.PROTOCOL_VERSION
    js = json.loads(next(data for t, _, data in msgs if t == "/joint_states"))
    assert len(js["name"]) == 7 and len(js["position"]) == 7 and "sec" in js["timestamp"]
    truth = [json.loads(data) for t, _, data in msgs if t == "/sim/truth"]
    assert len(truth) == doc["ticks"] and max(c["force_mag_N"] for tr in truth for c in tr["contacts"]) > 20
    res = json.loads(next(data for t, _, data in msgs if t == "/firmware/residuals"))
    assert len(res["r_Nm"]) == 7 and res["collision_threshold_Nm"][0] in (10.0, 20.0)


def test_run_log_and_plot_files_are_written_and_the_log_decodes_with_the_dbc(default_run):
    d, doc = default_run
    assert (d / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    db = cantools.database.load_file(str(protocol.DBC_PATH))
    frames = list(can.LogReader(str(d / "a.asc")))
    assert len(frames) == doc["frames"]
    sensors = [f for f in frames if f.arbitration_id == 0x113]
    assert sensors and "MOTOR_COUNTS" in db.decode_message(0x113, sensors[0].data)


def test_same_scenario_and_seed_give_byte_identical_recordings_and_frames(tmp_path):
    """The MCAP is in run time; the raw log is stamped from the wall clock as captures are, so two runs'
    logs are byte-identical with that clock pinned (SOURCE_DATE_EPOCH), and their first frame is then at it."""
    for name in ("a", "b"):
        p = hil("run", "sea_impact", "--duration", "0.6", "--json", "--out", str(tmp_path / f"{name}.mcap"),
                "--log", str(tmp_path / f"{name}.log"), cwd=tmp_path, env={"SOURCE_DATE_EPOCH": "1797363343"})
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["log_epoch_s"] == 1797363343
    assert (tmp_path / "a.log").read_text().startswith("(1797363343.000000) ")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    assert (tmp_path / "a.log").read_text() == (tmp_path / "b.log").read_text()
    p = hil("run", "sea_impact", "--duration", "0.6", "--seed", "99", "--out", str(tmp_path / "c.mcap"), cwd=tmp_path)
    assert p.returncode == 0
    assert (tmp_path / "c.mcap").read_bytes() != (tmp_path / "a.mcap").read_bytes()  # the seed reaches the noise


def _processes_with(arg: str) -> list[int]:
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    if arg.encode() in f.read():
                        pids.append(int(d))
            except OSError:
                pass
    return pids


def _recording_run_then(sig: int, out) -> None:
    """Start a long recorded run, let its recording pass 200 kB, send it `sig`, wait until no process
    (the loop's or its recorder's) has the file open any more."""
    proc = subprocess.Popen(HIL + ["run", "hand_impact", "--duration", "60", "--out", str(out)], cwd=out.parent,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and (not out.exists() or out.stat().st_size < 200_000):
            time.sleep(0.2)
        assert out.exists() and out.stat().st_size >= 200_000
    finally:
        proc.send_signal(sig)
        proc.wait(10)
    deadline = time.time() + 30  # the recorder's process finishes what it was handed, then exits
    while time.time() < deadline and _processes_with(str(out)):
        time.sleep(0.2)
    assert not _processes_with(str(out))


FULL_DISK = """
import errno, sys
from pathlib import Path
import can
from hil_sim.recorder import McapRecorder, RecorderProcess
frame = can.Message(timestamp=0.001, arbitration_id=0x111, data=bytes(range(8)))
seen = []
rec = McapRecorder(Path("/dev/full"), 7)
try:
    for _ in range(5000):
        rec.frame(frame)
except OSError as e:
    seen.append(e.errno)
try:
    rec.close()
except OSError as e:
    seen.append(e.errno)
child = RecorderProcess(Path("/dev/full"), 7)
for _ in range(5000):
    child.frame(frame)  # the parent only hands frames over; the child meets the full disk
try:
    child.close()
except OSError as e:
    seen.append(e.errno)
print(seen == [errno.ENOSPC] * 3)
"""


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (every write: no space left)")
def test_a_full_disk_is_raised_with_its_cause_in_process_and_from_the_recording_process():
    """GIVEN a recording to /dev/full WHEN frames are recorded THEN the in-process recorder raises ENOSPC at
    once and again at close, the recording process hands the same error to its parent at close, and
    nothing else (no log line per dropped message, no traceback) reaches stderr."""
    p = subprocess.run([sys.executable, "-c", FULL_DISK], capture_output=True, text=True, timeout=120, env=ENV)
    assert p.returncode == 0 and p.stdout.strip() == "True", p.stderr
    assert p.stderr == ""


def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(tmp_path):
    out = tmp_path / "killed.mcap"
    _recording_run_then(signal.SIGKILL, out)
    msgs = read_messages(out)
    assert len(msgs) > 1000
    # every recovered message is complete: a JSON object with its topic's fields
    fields = {"/can": "arbitration_id", "/sim/truth": "tau_ext_Nm", "/joint_states": "position",
              "/firmware/residuals": "r_Nm", "/firmware/state": "state", "/firmware/events": "event",
              "/bus/stats": "load", "/sim/faults": "kind", "/firmware/contact": "force_N"}
    assert set(fields) == set(SCHEMAS)  # a new topic gets its field here
    fields["/robot_description"] = "data"
    for topic, _, data in msgs:
        if topic in ("/tf", "/scene"):  # protobuf (tests/test_scene3d.py decodes them)
            continue
        m = json.loads(data)
        assert fields[topic] in m and set(m) <= set(SCHEMAS.get(topic, DESCRIPTION_SCHEMA)["properties"]), (topic, m)
    times = [t for topic, t, _ in msgs if topic == "/sim/truth"]
    assert times == sorted(times) and len(times) > 100


def test_the_recorder_process_writes_the_same_bytes_as_the_in_process_recorder(tmp_path):
    # GIVEN one faulted, contact-rich run: every call the loop makes on its recorder, logged
    from hil_sim import run as run_mod
    from hil_sim.recorder import McapRecorder, RecorderProcess
    calls = []

    class Spy(RecorderProcess):
        def frame_rows(self, count, lgi, lgt, lgd):
            calls.append(("frame_rows", count, lgi[:count].copy(), lgt[:count].copy(), lgd[:count].copy()))
            super().frame_rows(count, lgi, lgt, lgd)

        def frame(self, msg, channel="hil"):
            calls.append(("frame", can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                                               is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                                               bitrate_switch=msg.bitrate_switch, is_error_frame=msg.is_error_frame,
                                               dlc=msg.dlc, data=bytes(msg.data)), channel))
            super().frame(msg, channel)

        def truth(self, t_s, tau_ext_Nm, contacts, q_rad=None):
            calls.append(("truth", t_s, list(tau_ext_Nm), [dict(name=c.name, link=c.link, force_N=list(c.force_N),
                                                                force_mag_N=c.force_mag_N, in_contact=c.in_contact)
                                                           for c in contacts], list(q_rad)))
            super().truth(t_s, tau_ext_Nm, contacts, q_rad)

        def bus_stats(self, t_s, stats):
            calls.append(("bus_stats", t_s, json.loads(json.dumps(stats))))
            super().bus_stats(t_s, stats)

        def injected_fault(self, entry):
            calls.append(("injected_fault", dict(entry)))
            super().injected_fault(entry)

    sc = scenario.load("bus_off_joint", {"duration_s": "0.4"})
    orig = run_mod.RecorderProcess
    run_mod.RecorderProcess = Spy
    try:
        run_mod.run_scenario(sc, tmp_path / "child.mcap")
    finally:
        run_mod.RecorderProcess = orig
    kinds = {c[0] for c in calls}
    assert len(calls) > 1000 and kinds == {"frame_rows", "truth", "bus_stats", "injected_fault"}  # a timed bus
    # WHEN the same calls go to the recorder in this process
    from types import SimpleNamespace
    rec = McapRecorder(tmp_path / "inproc.mcap", sc.robot.n, sc.firmware_params, metadata=run_mod.run_metadata(sc),
                       scene=run_mod.Scene3D(sc.robot, sc.obstacles, sc.forces))
    for c in calls:
        if c[0] == "truth":
            rec.truth(c[1], c[2], [SimpleNamespace(**d) for d in c[3]], c[4])
        else:
            getattr(rec, c[0])(*c[1:])
    rec.close()
    # THEN the two files are the same bytes
    assert (tmp_path / "child.mcap").read_bytes() == (tmp_path / "inproc.mcap").read_bytes()


def test_the_row_tap_records_the_same_bytes_as_a_tap_of_messages(tmp_path):
    """A faulted run (CRC errors: error frames in the log) recorded through the timed bus's row tap and,
    in the same run, through a tap of python-can messages, and through the row tap of a recorder with a
    live view (no viewer connected), whose frames go message by message (its own sink beside the file's),
    where the others write straight from the rows or the frames to the file's channel: the three MCAP
    files are the same bytes."""
    from hil_sim.loop import Loop
    from hil_sim.recorder import McapRecorder
    from hil_sim.faults import FaultInjector
    sc = scenario.load("bus_off_joint", {"duration_s": "0.4"})
    loop = Loop(sc)
    injector = FaultInjector(loop, sc.faults)
    by_rows = McapRecorder(tmp_path / "rows.mcap", sc.robot.n, sc.firmware_params)
    by_msgs = McapRecorder(tmp_path / "msgs.mcap", sc.robot.n, sc.firmware_params)
    with_live = McapRecorder(tmp_path / "live.mcap", sc.robot.n, sc.firmware_params, live=("127.0.0.1", 0))
    assert by_rows._direct("/can") is not None and with_live._direct("/can") is None
    loop.bus.add_row_tap(by_rows.frame_rows)
    loop.bus.add_row_tap(with_live.frame_rows)
    loop.bus.add_tap(lambda m, s: by_msgs.frame(m))
    try:
        for k in range(int(round(sc.duration_s / sc.dt_s))):
            injector.before_tick(k * sc.dt_s)
            loop.tick()
    finally:
        with_live.close()
    by_rows.close()
    by_msgs.close()
    assert loop.bus.error_frames > 0 and by_rows.messages > 4000
    assert by_rows.messages == by_msgs.messages == with_live.messages
    assert (tmp_path / "rows.mcap").read_bytes() == (tmp_path / "msgs.mcap").read_bytes()
    assert (tmp_path / "rows.mcap").read_bytes() == (tmp_path / "live.mcap").read_bytes()


def test_sim_truth_holds_each_value_rounded_as_documented_and_non_finite_ones_as_json_writes_them(tmp_path):
    """/sim/truth is formatted by hand (it runs every tick): forces and torques rounded to 6 decimals,
    angles to 9, as round() rounds them, NaN and infinities as json writes them; a body region's limits."""
    import math
    from types import SimpleNamespace
    from hil_sim.recorder import McapRecorder, read_messages
    rng = np.random.default_rng(7)
    rec = McapRecorder(tmp_path / "t.mcap", 3)
    rec.contact_limits["chest"] = (280.0, 140.0)
    sent = []
    for k in range(200):
        vals = rng.standard_normal(11) * 10.0 ** rng.integers(-9, 4, 11)
        if k == 5:
            vals[[0, 4, 9]] = math.nan, math.inf, -math.inf
        if k == 6:
            vals[1] = -1e-8  # rounds to minus zero
        contacts = [SimpleNamespace(name="chest", link=3, force_N=vals[3:6], force_mag_N=float(vals[6]),
                                    in_contact=bool(k % 2)),
                    SimpleNamespace(name='hand "left"', link=7, force_N=np.zeros(3), force_mag_N=0.0, in_contact=False)]
        t = 0.001 * (k + 1)
        rec.truth(t, vals[:3], contacts, vals[8:11] if k % 3 else None)
        sent.append((t, vals.copy(), k % 3 != 0, bool(k % 2)))
    rec.close()
    got = [json.loads(data) for topic, _, data in read_messages(tmp_path / "t.mcap") if topic == "/sim/truth"]
    assert len(got) == 200

    def same(a, b):
        return all((math.isnan(x) and math.isnan(y)) or (x == y and math.copysign(1, x) == math.copysign(1, y))
                   for x, y in zip(a, b, strict=True))

    for m, (t, vals, has_q, on) in zip(got, sent):
        assert m["t_s"] == t and same(m["tau_ext_Nm"], [round(x, 6) for x in vals[:3]])
        chest, hand = m["contacts"]
        assert chest["name"] == "chest" and chest["link"] == 3 and chest["in_contact"] is on
        assert same(chest["force_N"], [round(x, 6) for x in vals[3:6]]) and same([chest["force_mag_N"]], [round(vals[6], 6)])
        assert (chest["limit_transient_N"], chest["limit_quasi_static_N"]) == (280.0, 140.0)
        assert hand == {"name": 'hand "left"', "link": 7, "force_N": [0.0, 0.0, 0.0], "force_mag_N": 0.0,
                        "in_contact": False}
        assert ("q_rad" in m) is has_q and (not has_q or same(m["q_rad"], [round(x, 9) for x in vals[8:11]]))
    assert math.isnan(got[5]["tau_ext_Nm"][0]) and got[5]["contacts"][0]["force_N"][1] == math.inf
    assert got[5]["q_rad"][1] == -math.inf
    assert math.copysign(1, got[6]["tau_ext_Nm"][1]) == -1


@pytest.mark.parametrize("name", ["hand_impact", "bus_classic_overload"])
def test_the_compiled_joins_of_the_loop_send_what_the_python_steps_send(tmp_path, monkeypatch, name):
    """On the timed bus the loop joins the participants in compiled calls: the modules sample at SYNC inside
    the bus run (kernels.bus_run_sampling) when nothing but the loop watches the SYNC, and the cycle's end
    (bus, commands, modules, plant) is one call (kernels.cycle_end); the firmware's tick is one call
    (kernels.quiet_tick) while nothing is going on, and such a tick is then all one call
    (lockstep.lockstep_tick). The same scenario four ways: in one call; joined in three; with a tap on the
    SYNC (the SYNC goes to Python, where the loop's watcher samples; the rest stays joined, no tick in one
    call); and with the joins and the firmware's quiet path off (each step from Python). Every frame (ID,
    payload, time) the same, the ground truth the same, and each compiled path taken at every tick where
    it is on and never where not (the firmware's: on every tick of the enabled arm before the impact; the
    tick in one call: on each of those but the telemetry ticks, where it stops after the firmware, and
    the ticks a host command goes out)."""
    from hil_sim import lockstep
    from hil_sim.loop import Loop, SYNC_ID
    from hil_sim.recorder import McapRecorder
    from joint_firmware import core, kernels as fk
    quiet, kernel = [], fk.quiet_tick
    monkeypatch.setattr(core.kernels, "quiet_tick", lambda *a: quiet.append(kernel(*a)) or quiet[-1])
    whole, one_call = [], lockstep.lockstep_tick
    monkeypatch.setattr(lockstep, "lockstep_tick", lambda *a: whole.append([one_call(*a), None]) or whole[-1][0])
    runs = []
    for mode in ("one call", "joined", "sync tap", "python"):
        sc = scenario.load(name, {"duration_s": "0.5"})
        loop = Loop(sc)
        loop.compiled_joins = loop.fw.quiet_path = mode != "python"
        loop.one_call = mode != "joined"
        rec = McapRecorder(tmp_path / f"{mode}.mcap", sc.robot.n, sc.firmware_params)
        loop.bus.add_row_tap(rec.frame_rows)
        if mode == "sync tap":
            loop.bus.add_tap(lambda m, s: None, frozenset({SYNC_ID}))
        sampled = ended = 0
        for _ in range(int(round(sc.duration_s / sc.dt_s))):
            loop._sampled[0] = 0.0
            loop._cycle_done[0] = 0
            loop.tick()
            if whole and whole[-1][1] is None:
                whole[-1][1] = int(loop._lt_status[1])  # the firmware's stage in that call (-1: not reached)
            sampled += int(loop._sampled[0])
            ended += int(loop._cycle_done[0])
        rec.close()
        ops = [t for t, s in loop.fw.sm.history if s.name == "OPERATIONAL"]
        enabled = 500 - ops[0] if ops else 0  # ticks of an enabled arm (bus_classic_overload faults at once)
        # the firmware's quiet ticks done: in Python's call of quiet_tick, or inside the one call
        in_one = sum(1 for lt, stage in whole if lt >= lockstep.LT_FIRMWARE and stage == fk.QT_DONE)
        runs.append(((sampled, ended, quiet.count(fk.QT_DONE) + in_one, loop.one_call_ticks), loop.plant.x.copy(),
                     (tmp_path / f"{mode}.mcap").read_bytes()))
        if mode == "one call":
            period = int(loop.fw.pv["telemetry_period_ticks"])
            assert loop.one_call_ticks == sum(1 for lt, _ in whole if lt == lockstep.LT_ALL)
            assert loop.one_call_ticks >= in_one * (1 - 1 / period) - len(sc.commands) - 2, (in_one, whole[-20:])
        quiet.clear()
        whole.clear()
    assert [r[0][:2] for r in runs] == [(500, 500), (500, 500), (0, 500), (0, 0)]
    assert runs[0][0][2] == runs[1][0][2] == runs[2][0][2] >= enabled - 5 and runs[3][0][2] == 0, (runs[0][0], enabled)
    assert [r[0][3] for r in runs[1:]] == [0, 0, 0] and (runs[0][0][3] > 0) == (enabled > 0)
    assert len(runs[0][2]) > 100_000 and runs[0][2] == runs[1][2] == runs[2][2] == runs[3][2]
    assert runs[0][1].tolist() == runs[1][1].tolist() == runs[2][1].tolist() == runs[3][1].tolist()


def test_the_arrays_in_the_one_call_bag_stay_the_participants_own_through_a_whole_episode(monkeypatch):
    """lockstep_tick takes most of its arrays in one bag, made once (again only when the bus replaces an
    array of its own, when its run_arrays() tuple is new), and the firmware's quiet tick its fixed ones in
    another, made at its first quiet tick: so the firmware, the modules and the plant must never replace
    one of those. Through a parameter write, moves, a collision with its reaction and HOLD,
    the acknowledgement and a move after it, every array the bag holds is at every tick the object it was
    at the first, and the bag was made no more often than the bus gave new arrays."""
    from hil_sim import lockstep
    from hil_sim.loop import Loop
    from hil_sim.scenario import HostCommand
    sc = scenario.load("hand_impact")
    sc.commands = sorted([*sc.commands, HostCommand(0.02, "param", param="collision_nominal_Nm_j3", value=12.0),
                          HostCommand(3.0, "move", q_rad=list(sc.q0_rad), duration_s=0.4)], key=lambda c: c.t_s)
    loop = Loop(sc)
    made, make = [], lockstep.make_bag
    monkeypatch.setattr(lockstep, "make_bag", lambda *a: made.append(a) or make(*a))

    def held() -> list:  # the loop's bag's arrays, and those of the firmware's bag inside it, as read now
        ra = loop.bus.run_arrays()
        return [a for aux in (False, True) for a in loop._bag_arrays(aux, ra) if isinstance(a, np.ndarray)] + [
            a for a in loop.fw.quiet_fixed().values() if isinstance(a, np.ndarray)]

    first = held()
    fw_bag = loop.fw.quiet_bag
    tuples, states = {id(loop.bus.run_arrays())}, set()
    for _ in range(int(round(sc.duration_s / sc.dt_s))):
        loop.tick()
        now = held()
        assert len(now) == len(first) and all(a is b for a, b in zip(now, first)), loop.k
        assert loop.fw.quiet_bag is fw_bag
        tuples.add(id(loop.bus.run_arrays()))
        states.add(loop.fw.state.name)
    assert {"OPERATIONAL", "REACTION", "HOLD"} <= states and loop.fw.pv["collision_nominal_Nm_j3"] == 12.0
    assert loop.one_call_ticks > 2000 and 0 < len(made) <= 2 * len(tuples)
    assert all(len(a) == len(lockstep.BAG_FIELDS) for a in made)


def test_a_recording_that_cannot_be_opened_fails_at_once_with_the_path_named(tmp_path):
    from hil_sim.recorder import RecorderProcess
    with pytest.raises(OSError) as e:
        RecorderProcess(tmp_path / "no" / "such" / "dir" / "x.mcap", 7)
    assert e.value.filename and e.value.filename.endswith("x.mcap")
    p = hil("run", "--duration", "0.2", "--out", str(tmp_path / "missing" / "x.mcap"), cwd=tmp_path)
    # refused before the run (a path found bad after it would lose the run's summary)
    assert p.returncode == 3 and "x.mcap: expected a file in an existing folder (there is no folder " in p.stderr
    assert "Traceback" not in p.stderr


def test_a_run_killed_by_sigterm_leaves_a_finished_recording_and_no_process_behind(tmp_path):
    from mcap.reader import make_reader
    out = tmp_path / "terminated.mcap"
    _recording_run_then(signal.SIGTERM, out)  # the loop's process dies at once (no handler)
    # THEN the recorder's process saw its pipe end, wrote the summary and footer, and exited
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 1000


def test_scenarios_lists_the_shipped_ones():
    p = hil("scenarios")
    assert p.returncode == 0
    for name in ("hand_impact", "chest_impact", "clamping", "free_motion", "sea_impact", "model_error"):
        assert name in p.stdout
    lines = {line.split()[0]: line.split() for line in p.stdout.splitlines()}
    assert lines["bus_classic_overload"][4] == "timed" and lines["sea_impact"][4] == "ideal"  # the bus model


def test_bad_input_to_run_is_a_clear_message_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('duration_s = "long"\n')
    p = hil("run", str(bad))
    assert p.returncode == 3 and "duration_s = 'long': expected a finite number" in p.stderr
    assert "Traceback" not in p.stderr
    p = hil("run", "no_such_scenario")
    assert p.returncode == 3 and "one of: " + ", ".join(scenario.shipped_names()) in p.stderr
    p = hil("run", "--set", "debounce_samples=0", "--duration", "0.1", "--out", "")
    assert p.returncode == 3 and "allowed range [1, 50]" in p.stderr
    p = hil("run", "--out", str(tmp_path / "x.txt"), "--duration", "0.1")
    assert p.returncode == 3 and "a file ending in .mcap" in p.stderr
    p = hil("run", "--out", str(tmp_path / "no" / "dir" / "x.mcap"), "--duration", "0.1")
    assert p.returncode == 3 and "expected a file in an existing folder" in p.stderr and "Traceback" not in p.stderr
    for verb in ("run", "serve"):
        p = hil(verb, "--duration", "-1")
        assert p.returncode == 2 and "argument --duration: -1 s: expected a finite duration > 0 s" in p.stderr


def test_run_takes_any_scenario_key_by_its_dotted_path_and_refuses_a_bad_one_clearly():
    # GIVEN hand_impact with its hand replaced by a face through --set
    p = hil("run", "hand_impact", "--duration", "1.0", "--out", "", "--json", "--no-verdict-exit",
            "--set", "obstacle.1.region=face")
    assert p.returncode == 0, p.stderr
    (c,) = json.loads(p.stdout)["contacts"]
    # THEN the run met a face: its region and its ISO/TS 15066 limits
    assert c["region"] == "face" and c["limit_quasi_static_N"] == 65
    # and a region that does not exist is a usage error naming the key and the regions, before any run
    p = hil("run", "hand_impact", "--out", "", "--set", "obstacle.1.region=elbow")
    assert p.returncode == 3 and "--set: obstacle.1.region = 'elbow': expected one of 'skull', 'face'" in p.stderr
    assert "Traceback" not in p.stderr


# ---- serve: a real server process and real clients in other processes

@pytest.fixture
def server(tmp_path):
    port = free_port()
    out = tmp_path / "serve.mcap"
    proc = subprocess.Popen(HIL + ["serve", "sea_impact", "--port", str(port), "--realtime-factor", "0.5",
                                   "--duration", "120", "--out", str(out)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    if not wait_for_port(port):
        proc.kill()
        pytest.fail("hil-sim serve did not start: " + proc.stderr.read())
    yield port, proc, out
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


CLIENT = """
import can, sys, time
bus = can.Bus(interface="remote", channel=sys.argv[1])
ids = set()
t0 = time.time()
while time.time() - t0 < 3.0:
    m = bus.recv(0.2)
    if m is not None:
        ids.add(m.arbitration_id)
bus.shutdown()
print(" ".join(hex(i) for i in sorted(ids)))
"""


def test_a_plain_python_can_client_in_another_process_sees_sync_and_sensor_frames(server):
    port, proc, out = server
    p = subprocess.run([sys.executable, "-c", CLIENT, f"ws://127.0.0.1:{port}/"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    ids = {int(x, 16) for x in p.stdout.split()}
    assert 0x080 in ids and 0x111 in ids and 0x101 in ids  # SYNC, JOINT_SENSORS_1, JOINT_CMD_1
    # and serve stops cleanly on SIGTERM, closing its recording
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0
    assert "stopped after" in proc.stderr.read()
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # a finished file has its summary
    assert summary is not None and summary.statistics.message_count > 100


def test_python_can_logger_records_frames_from_serve_that_cantools_decodes(server, tmp_path):
    port, proc, _ = server
    log = tmp_path / "x.asc"
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "remote", "-c", f"ws://127.0.0.1:{port}/",
                               "-f", str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(4)
    logger.send_signal(signal.SIGINT)
    logger.wait(30)
    db = cantools.database.load_file(str(protocol.DBC_PATH))
    frames = list(can.LogReader(str(log)))
    assert len(frames) > 50
    decoded = [db.decode_message(f.arbitration_id, f.data) for f in frames if f.arbitration_id == 0x111]
    assert decoded and all("LINK_COUNTS" in d for d in decoded)


def test_the_server_listens_on_loopback_only_and_a_client_cannot_choose_its_interface():
    from hil_sim.serve import make_locked_server
    import threading
    server = make_locked_server("127.0.0.1", 0, "virtual", "locked-test")
    port = server.server_port
    assert server.server_address[0] == "127.0.0.1"
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    try:
        inside = can.Bus(interface="virtual", channel="locked-test")
        # the client asks for socketcan on can0; it gets the served virtual channel, nothing else
        client = can.Bus(interface="remote", channel=f"ws://127.0.0.1:{port}/", bustype_request="socketcan",
                         can_interface="socketcan", receive_own_messages=False)
        time.sleep(0.3)
        inside.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        m = client.recv(3.0)
        assert m is not None and m.arbitration_id == 0x123
        client.shutdown()
        inside.shutdown()
    finally:
        server.shutdown()
        server.server_close()


# one of each kind the loop sends: classic, FD with and without BRS, 64 bytes, extended, remote, ESI
WIRE_CASES = [(0x080, False, False, False, False, False, 3, b"\x01\x02\x03"),
              (0x111, False, True, True, False, False, 20, bytes(range(20))),
              (0x100, False, True, False, False, False, 64, bytes(range(64))),
              (0x1ABCDEF, True, False, False, False, False, 8, b"\xff" * 8),
              (0x7AB, False, False, False, True, False, 4, b""),
              (0x123, False, True, True, False, True, 12, b"\x5a" * 12)]


def _wire_msg(fid, ext, fd, brs, remote, esi, dlc, data, t_s=0.0):
    return can.Message(timestamp=t_s, arbitration_id=fid, is_extended_id=ext, is_fd=fd, bitrate_switch=brs,
                       is_remote_frame=remote, error_state_indicator=esi, dlc=dlc, data=data)


def _wire_frame(fid, ext, fd, brs, remote, esi, dlc, data):
    from hil_sim.canbus import EF_BRS, EF_ESI, EF_EXT, EF_FD, EF_REMOTE
    return fid, (EF_EXT * ext) | (EF_FD * fd) | (EF_BRS * brs) | (EF_REMOTE * remote) | (EF_ESI * esi), dlc, data


def test_the_loops_frames_go_to_a_client_in_the_bytes_python_can_remote_writes_and_reads():
    """GIVEN one frame of each kind WHEN the server encodes them for a binary-protocol client (wire_frames,
    all in one write) THEN the bytes are those python-can-remote's own send_msg writes, frame by frame,
    and its own reader gives back the same messages."""
    import socket
    from can_remote.protocol import RemoteProtocolBase
    from can_remote.websocket import WebSocket
    from hil_sim.serve import wire_frames
    t_s = 1766520000.123456
    a, b = socket.socketpair()
    try:
        theirs = RemoteProtocolBase(WebSocket(None, "can.binary+json.v1", sock=a))
        for case in WIRE_CASES:
            theirs.send_msg(_wire_msg(*case, t_s=t_s))
        expected = b""
        while len(expected) < len(wire_frames([_wire_frame(*c) for c in WIRE_CASES], t_s)):
            expected += b.recv(65536)
        assert wire_frames([_wire_frame(*c) for c in WIRE_CASES], t_s) == expected
        a.sendall(wire_frames([_wire_frame(*c) for c in WIRE_CASES], t_s))
        reader = RemoteProtocolBase(WebSocket(None, "can.binary+json.v1", sock=b))
        for case in WIRE_CASES:
            got = reader.recv(2.0)
            assert isinstance(got, can.Message) and got.equals(_wire_msg(*case, t_s=t_s), timestamp_delta=None)
            assert got.timestamp == t_s and got.error_state_indicator == case[5]
    finally:
        a.close()
        b.close()


def test_the_server_broadcasts_a_ticks_frames_in_order_to_binary_and_json_clients_stamped_on_arrival():
    """GIVEN the locked server with a python-can remote client (binary protocol) and a can.json.v1 client
    WHEN the loop's side broadcasts two batches THEN each client gets every frame once, in order, with
    its flags and data, stamped with the wall clock as the virtual channel stamps what it carries; and
    what a client sends still reaches the served virtual channel."""
    import threading
    from can_remote.client import RemoteClientProtocol
    from can_remote.websocket import WebSocket
    from hil_sim.serve import make_locked_server
    server = make_locked_server("127.0.0.1", 0, "virtual", "broadcast-test")
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    inside = can.Bus(interface="virtual", channel="broadcast-test")
    try:
        url = f"ws://127.0.0.1:{server.server_port}/"
        binary = can.Bus(interface="remote", channel=url)
        json_client = RemoteClientProtocol({}, WebSocket(url, ["can.json.v1"]))
        assert json_client._ws.protocol == "can.json.v1" and binary.remote_protocol._use_binary
        deadline = time.time() + 5
        while len(server.clients) < 2 and time.time() < deadline:
            time.sleep(0.02)
        t_before = time.time()
        server.broadcast([_wire_frame(*c) for c in WIRE_CASES[:3]])
        server.broadcast([_wire_frame(*c) for c in WIRE_CASES[3:]])
        for client in (binary.remote_protocol, json_client):
            got = [client.recv(3.0) for _ in WIRE_CASES]
            for m, case in zip(got, WIRE_CASES):
                assert isinstance(m, can.Message) and m.equals(_wire_msg(*case), timestamp_delta=None)
                assert t_before <= m.timestamp <= time.time()
            assert client.recv(0.3) is None  # each frame once
        binary.send(can.Message(arbitration_id=0x7AC, is_extended_id=False, data=b"\x09"))
        m = inside.recv(3.0)
        assert m is not None and m.arbitration_id == 0x7AC and bytes(m.data) == b"\x09"
        binary.shutdown()
        json_client.close()
    finally:
        inside.shutdown()
        server.shutdown()
        server.server_close()


def test_a_client_that_stops_reading_has_its_frames_dropped_not_queued_without_bound_and_gets_them_again():
    """GIVEN the locked server (a backlog of 50 ticks a client) and a client that stops reading WHEN the
    loop's side broadcasts until the client's connection is full THEN broadcast never waits for it, at
    most 50 ticks wait unsent, the rest are dropped and counted; and once the client reads again it
    gets what was sent before the drop in order, then the ticks broadcast after it."""
    import socket
    import threading
    from can_remote.client import RemoteClientProtocol
    from can_remote.websocket import WebSocket
    from hil_sim.serve import make_locked_server
    server = make_locked_server("127.0.0.1", 0, "virtual", "backlog-test", backlog_batches=50)
    th = threading.Thread(target=server.serve_forever, daemon=True)
    th.start()
    try:
        ws = WebSocket(f"ws://127.0.0.1:{server.server_port}/", ["can.binary+json.v1"])
        ws.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        client = RemoteClientProtocol({}, ws)
        deadline = time.time() + 5
        while not server.clients and time.time() < deadline:
            time.sleep(0.02)
        served = server.clients[0]
        served._ws.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8192)  # fills within a few ticks

        def tick(k):  # one tick's frames, the tick's number in each
            return [(0x111 + j, 2 | 4, 16, k.to_bytes(4, "big") + bytes(12)) for j in range(7)]

        k, t0 = 0, time.time()
        while server.client_dropped == 0 and k < 20_000:
            server.broadcast(tick(k))
            k += 1
        assert server.client_dropped > 0 and time.time() - t0 < 5  # the broadcast did not wait for it
        first_dropped = k - 1
        for _ in range(100):
            server.broadcast(tick(k))
            k += 1
        assert served._batches.qsize() <= 50 and server.client_dropped >= 7 * 50  # most of the 101 more
        got = []
        while True:
            m = client.recv(1.0)
            if m is None:
                break
            got.append(int.from_bytes(m.data[:4], "big"))
        # every tick before the first drop, in order; after it only whole ticks, in order (the socket
        # may take a few more as the kernel frees room); every frame either delivered or counted dropped
        ticks = got[::7]
        assert got == [n for n in ticks for _ in range(7)] and ticks == sorted(set(ticks))
        assert ticks[:first_dropped] == list(range(first_dropped))
        assert len(got) + server.client_dropped == 7 * k
        server.broadcast(tick(k))  # it reads again: it gets the next tick
        again = [client.recv(2.0) for _ in range(7)]
        assert all(m is not None and int.from_bytes(m.data[:4], "big") == k for m in again)
        client.close()
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("low_cpu", [False, True])
def test_serve_paces_every_tick_busy_or_sleeping_between_them(low_cpu):
    # 0.4 s at a tenth of real time: 400 ticks of 10 ms wall each, room for this machine either way
    p = hil("serve", "sea_impact", "--port", "0", "--json", "--duration", "0.4", "--realtime-factor", "0.1",
            *(["--low-cpu"] if low_cpu else []), timeout=120)
    assert p.returncode == 0, p.stderr
    stats = json.loads(p.stdout)
    assert stats["low_cpu"] is low_cpu and stats["ticks"] == 400
    assert stats["lateness_us"]["median"] < 1000  # the ticks start on schedule (the median; the VM stalls)


def test_a_recorder_never_closed_does_not_hang_exit_and_leaves_a_readable_file(tmp_path):
    out = tmp_path / "forgotten.mcap"
    script = (
        "import can\n"
        "from hil_sim.recorder import RecorderProcess\n"
        f"rec = RecorderProcess({str(out)!r}, 7)\n"
        "for k in range(200):\n"
        "    rec.frame(can.Message(timestamp=k * 1e-3, arbitration_id=0x80, is_extended_id=False, data=b'\\x01\\x02\\x03'))\n"
        "# no close(): the interpreter exits with the child still running\n")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    from host_tools.mcap_io import McapCanReader
    frames = list(McapCanReader(str(out)))
    assert len(frames) == 200 and frames[-1].timestamp == pytest.approx(0.199)


def test_bus_off_joint_holds_the_silent_joint_at_its_last_reading():
    from hil_sim import scenario
    from hil_sim.faults import FaultInjector
    from hil_sim.loop import Loop
    sc = scenario.load("bus_off_joint")
    loop = Loop(sc)
    injector = FaultInjector(loop, sc.faults)
    for k in range(2000):
        injector.before_tick(k * sc.dt_s)
        loop.tick()
    assert loop.fw.fault_code.name == "SENSOR_TIMEOUT" and loop.fw.fault_joint == 3
    # the braked joint stands still; the firmware's estimate is held (it was extrapolated to 0.68 rad)
    assert abs(loop.fw.q[2] - loop.plant.q[2]) < 0.01 and loop.fw.dq[2] == 0.0 and loop.fw.stale[2]


def test_a_value_outside_its_dbc_range_is_saturated_and_counted_never_raised_inside_step():
    """GIVEN encoder noise of NaN inside the joint modules (past every scenario check) WHEN free motion runs
    with its scripted host THEN no step raises, the firmware's answers carry finite values at the DBC bounds
    (NaN as 0) and every such value is counted in values_saturated."""
    import math

    from hil_sim.loop import Loop
    sc = scenario.load("free_motion", {"duration_s": "0.6"})
    sc.sensors.encoder_noise_counts = math.nan
    loop = Loop(sc)
    answers = []
    resp = protocol.codec("HOST_RESP")
    loop.bus.add_tap(lambda m, s: answers.append(resp.decode(bytes(m.data))), frozenset({resp.frame_id}))
    loop.run()
    assert answers and all(math.isfinite(a["VALUE"]) for a in answers)
    assert loop.fw.counters["values_saturated"] > 0


def test_the_run_summary_says_how_many_detections_it_does_not_list():
    """GIVEN free motion with contact thresholds far below its residuals (many detections) WHEN the summary
    table is printed THEN it lists the first six and says how many more there are, as many as --json has."""
    # 0.3 Nm: at 0.5 the press at an identified point escalates the fourth contact to a reaction and its hold
    # ends the detections after four (the count this test needs is more than six)
    low = [a for j in range(1, 8) for a in ("--set", f"contact_nominal_Nm_j{j}=0.3", "--set", f"contact_accel_Nm_j{j}=0.3")]
    base = ["run", "free_motion", "--out", "", "--duration", "1.5", *low]
    doc = json.loads(hil(*base, "--json").stdout)
    n = len(doc["detections"])
    assert n > 6
    table = hil(*base).stdout
    assert table.count("contact detected") + table.count("collision detected") == 6
    assert f"... and {n - 6} more (all of them: --json)" in table


def test_serve_overrun_advice_follows_the_wall_period_of_the_factor_in_use():
    from hil_sim.serve import overrun_advice
    # 770 us of work at 1 kHz: x1 cannot hold it (0.7 / 0.77 = 0.91); at x0.5 it fits its 2000 us period, so the
    # overruns there are stalls and the advice is a factor below the one in use, never above it
    assert "try --realtime-factor 0.91" in overrun_advice(770.0, 1000.0, 1.0)
    at_half = overrun_advice(770.0, 1000.0, 0.5)
    assert "fits the 2000 us wall period at x0.5" in at_half and "--realtime-factor 0.25" in at_half
    assert "try --realtime-factor 0.42" in overrun_advice(168.0, 10000.0, 1.0)
    # stalls: a real-time priority first, unless the loop has it already
    assert "--rt-priority 50" in at_half and "--rt-priority" not in overrun_advice(770.0, 1000.0, 0.5, realtime=True)


def test_serve_runs_its_loop_under_sched_fifo_when_the_kernel_grants_it_and_names_what_it_needs_when_not(tmp_path):
    """--rt-priority: granted (root here, or an rtprio limit), the loop runs under SCHED_FIFO as the kernel
    reports it during the run, sleeping between ticks; refused (CAP_SYS_NICE dropped and an rtprio limit of 0:
    the kernel itself says no), exit 4 before anything is served, with what would allow it; out of range: a
    usage error naming 1 to 99."""
    import resource
    import shutil
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= 10:
        p = hil("serve", "hand_impact", "--port", "0", "--duration", "0.3", "--rt-priority", "10", "--json",
                timeout=120)
        assert p.returncode == 0, p.stderr
        stats = json.loads(p.stdout)
        assert stats["scheduler"] == "SCHED_FIFO 10" and stats["low_cpu"] is True and stats["ticks"] == 300
        assert "loop under SCHED_FIFO priority 10" in p.stderr
    drop = []
    if os.geteuid() == 0:  # root may always: take the capability away first
        if shutil.which("setpriv") is None:
            pytest.skip("setpriv (util-linux) is needed to take CAP_SYS_NICE from root")
        drop = ["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]
    p = subprocess.run(drop + [sys.executable, "-m", "hil_sim.cli", "serve", "hand_impact", "--port", "0",
                               "--duration", "0.3", "--rt-priority", "10", "--out", "x.mcap"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0)))
    assert p.returncode == 4, p.stderr
    assert "--rt-priority 10: the kernel refused SCHED_FIFO priority 10 (Operation not permitted)" in p.stderr
    assert "CAP_SYS_NICE" in p.stderr and "ulimit -r: 0" in p.stderr and "Traceback" not in p.stderr
    assert "python-can-remote" not in p.stderr and not (tmp_path / "x.mcap").exists()  # before anything was served
    for bad in ("0", "100", "high"):
        p = hil("serve", "hand_impact", "--duration", "0.3", "--rt-priority", bad, timeout=60)
        assert p.returncode == 2 and "--rt-priority" in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert "1 to 99" in p.stderr


def test_serve_warns_while_it_overruns_and_advises_a_factor_from_its_own_figures():
    """GIVEN serve at 10 kHz with 32 plant substeps a tick, more than this machine holds WHEN it runs for more
    than a wall second THEN it warns while it runs, and the closing advice is the factor at which the median
    tick work fills 70 % of the wall period. (The 1-DoF arm at its 2 substeps is now faster than 100 us a
    tick on a quiet machine: the substeps keep the tick beyond the period.)"""
    p = hil("serve", "sea_impact", "--port", "0", "--rate-hz", "10000", "--duration", "1.0", "--set", "substeps=32",
            "--json", timeout=120)
    assert p.returncode == 0, p.stderr
    stats = json.loads(p.stdout)
    assert stats["overruns"] > 0.5 * stats["ticks"]
    assert "ticks overran (at t = " in p.stderr  # the live warning, before the stop
    fit = max(0.01, round(0.7e6 / (stats["tick_work_us"]["median"] * 10000.0), 2))
    assert f"could not keep up ({stats['overruns']} of {stats['ticks']} ticks overran)" in p.stderr
    assert f"try --realtime-factor {fit:g}" in p.stderr and fit < 1.0


@pytest.mark.parametrize("name, suffix", [("hand_impact", ".asc"), ("bus_off_joint", ".log"), ("sea_impact", ".asc"),
                                          ("sea_impact", ".log")])
def test_the_python_can_log_written_from_the_frame_log_is_the_log_written_from_messages(name, suffix, tmp_path):
    """GIVEN a loop on its bus (timed: hand_impact, and bus_off_joint with its error frames; ideal: sea_impact)
    with two python-can log writers of the same start, one a tap of messages, one a row tap
    (run.log_rows_to, what `hil-sim run --log` uses, so that the tick stays on the row path) WHEN it runs
    THEN the two files are byte-identical, frame for frame."""
    from hil_sim.faults import FaultInjector
    from hil_sim.loop import Loop
    from hil_sim.run import _stamped, log_rows_to
    from host_tools.replay import log_writer
    sc = scenario.load(name, {"duration_s": "0.7"})
    loop = Loop(sc)
    epoch = 1_798_000_000.0
    by_msgs, by_rows = log_writer(tmp_path / f"m{suffix}", epoch), log_writer(tmp_path / f"r{suffix}", epoch)
    loop.bus.add_tap(lambda m, s: by_msgs.on_message_received(_stamped(m, epoch)))
    loop.bus.add_row_tap(log_rows_to(by_rows, epoch))
    injector = FaultInjector(loop, sc.faults)  # bus_off_joint's CRC errors from 0.1 s, its bus-off at 0.6 s
    for k in range(int(round(sc.duration_s / sc.dt_s))):
        injector.before_tick(k * sc.dt_s)
        loop.tick()
    by_msgs.stop()
    by_rows.stop()
    m, r = (tmp_path / f"m{suffix}").read_bytes(), (tmp_path / f"r{suffix}").read_bytes()
    assert len(m) > 100_000 and m == r
    if name == "bus_off_joint":  # its error frames, as python-can's canutils writer flags them
        assert m.count(b" 20000080#") > 10, m.count(b" 20000080#")
