"""The bus timing model in the loop, and fault injection: every fault class with the firmware's reaction."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import pytest
from netutil import free_port, wait_for_port

from hil_sim import scenario
from hil_sim.canframe import frame_time_s
from hil_sim.errors import ConfigError
from hil_sim.recorder import read_messages
from hil_sim.run import run_scenario
from joint_firmware import protocol


def _frame(name, n_bytes=None, fd=False):
    c = protocol.codec(name)
    return can.Message(arbitration_id=c.frame_id, is_extended_id=False, data=bytes(n_bytes or c.length), is_fd=fd,
                       bitrate_switch=fd)


def _cycle_demand_s(fd: bool) -> float:
    """Bus time one 1 kHz cycle needs: SYNC, 7 sensor frames, the commands (zero payloads: fewest stuff bits)."""
    frames = [_frame("SYNC", fd=fd)] + [_frame(f"JOINT_SENSORS_{j}", fd=fd) for j in range(1, 8)]
    frames += [_frame("JOINT_CMD_FD", fd=True)] if fd else [_frame(f"JOINT_CMD_{j}") for j in range(1, 8)]
    return sum(frame_time_s(m, 1e6, 5e6) for m in frames)


def test_classic_can_cannot_carry_a_7_dof_cycle_at_1_khz_and_fd_can():
    assert _cycle_demand_s(fd=False) > 1e-3  # more than a cycle even with the fewest stuff bits
    assert _cycle_demand_s(fd=True) < 0.55e-3


def test_the_classic_overload_scenario_misses_sensor_deadlines_and_times_out():
    res = run_scenario(scenario.load("bus_classic_overload"))
    b = res.bus
    assert b["model"] == "timed" and b["bitrate"] == 1_000_000
    assert b["load_mean"] > 0.99 and b["load_peak"] == 1.0
    assert b["late_frames"] > 100 and b["unsent_frames"] > 1000
    assert b["unsent_by_id"].get("0x117", 0) > 400  # the lowest-priority sensor frame hardly ever gets the bus
    internal = res.internal
    assert internal["state"] == "FAULT" and internal["fault_code"] == "SENSOR_TIMEOUT"
    assert internal["fault_joint"] >= 4  # a joint whose sensor frame loses arbitration to the commands
    # and the host cannot even see it: TELEM_EVENT (0x301) starves on the saturated bus
    assert internal["faults_not_seen_on_bus"] == 1 and res.faults == []
    assert b["queued_at_end_by_id"]["0x301"] >= 1  # the fault event is still waiting for the bus at the end


def test_the_fd_scenario_fits_detects_the_impact_and_states_its_load():
    res = run_scenario(scenario.load("bus_fd"))
    b = res.bus
    assert b["model"] == "timed" and b["data_bitrate"] == 5_000_000
    assert 0.4 < b["load_mean"] < 0.65
    assert b["error_frames"] == 0 and b["late_frames"] <= 2  # the host's 8 classic move frames, once
    assert res.faults == [] and res.internal["faults"] == []
    assert any(d["kind"] == "collision" for d in res.detections)
    assert [s for _, s in res.reflex][:4] == ["DISABLED", "OPERATIONAL", "CONTACT", "REACTION"]
    # every node stayed error active with clean counters
    assert all(n["state"] == "error active" and n["tec"] == 0 for n in b["nodes"])
    assert b["latency_max_us"]["0x117"] < 600  # the last sensor frame of a cycle inside the deadline


BASE = """
name = "fault_{kind}"
robot = "lwr7"
duration_s = 0.4
seed = 3
command_frames = "fd"
[initial]
q_deg = [0, -45, 0, -135, 0, 90, 45]
[bus]
model = "timed"
[host]
heartbeat_period_ms = 20
[firmware]
heartbeat_timeout_ms = 100
[[command]]
t_s = 0.02
cmd = "enable"
[[command]]
t_s = 0.05
cmd = "move"
q_deg = [40, -30, 20, -110, 20, 110, 60]
[[fault]]
kind = "{kind}"
t_s = 0.2
"""

# kind -> (extra keys of the fault, expected fault code, joint); the reactions of docs/FAULTS.md
CASES = {
    "frame_drop": ('frame = "JOINT_SENSORS_2"', "SENSOR_TIMEOUT", 2),
    "frame_delay": ('frame = "JOINT_SENSORS_6"\ndelay_us = 700', "SENSOR_TIMEOUT", 6),
    "crc_error": ('frame = "JOINT_SENSORS_4"', "SENSOR_TIMEOUT", 4),
    "payload_corrupt": ('frame = "JOINT_SENSORS_5"', "E2E_CRC", 5),
    "babbling_node": ("duration_s = 0.05", "SENSOR_TIMEOUT", 1),
    "bus_off": ('node = "joint6"', "SENSOR_TIMEOUT", 6),
    "encoder_glitch": ("joint = 2\ncounts = 30000", "ENCODER_JUMP", 2),
    "encoder_stuck": ('joint = 1\nencoder = "link"', "TORQUE_PLAUSIBILITY", 1),
    "encoder_wire_break": ("joint = 7", "ENCODER_ERROR", 7),
    "sg_wire_break": ("joint = 4", "TORQUE_PLAUSIBILITY", 4),
    "driver_fault": ("joint = 3", "DRIVER_FAULT", 3),
    "heartbeat_stop": ("", "HEARTBEAT_TIMEOUT", 0),
}


@pytest.mark.parametrize("kind", list(CASES))
def test_every_fault_class_gets_its_documented_reaction(kind, tmp_path):
    extra, code, joint = CASES[kind]
    sc = scenario.parse(BASE.format(kind=kind) + extra + "\n")
    out = tmp_path / "run.mcap"
    res = run_scenario(sc, out=out)
    doc = json.loads(json.dumps(res.to_json()))  # what `hil-sim run --json` prints
    # the firmware's reaction, as seen on the bus: the fault code and joint, then FAULT
    assert [(f["code"], f["joint"]) for f in doc["faults"]] == [(code, joint)], doc["faults"]
    t_fault = doc["faults"][0]["t_s"]
    assert 0.2 <= t_fault <= 0.3  # within the detection time of the mechanism after the injection
    assert doc["reflex"][-1][1] == "FAULT"
    # the safe state: every joint's brake engaged (a module that lost its commands brakes on its own)
    assert all(doc["firmware_internal"]["brakes_engaged"])
    # the injected fault itself is in the summary and the MCAP
    assert [f["kind"] for f in doc["injected_faults"]] == [kind]
    topics = {}
    for topic, _, data in read_messages(out):
        if topic not in ("/tf", "/scene"):  # the 3D topics are protobuf
            topics.setdefault(topic, []).append(json.loads(data))
    assert [(e["kind"], e["event"]) for e in topics["/sim/faults"]][0] == (kind, "start")
    faults = [e for e in topics["/firmware/events"] if e["event"] == "FAULT"]
    assert [(e["code"], e["joint"]) for e in faults] == [(code, joint)]
    assert topics["/bus/stats"] and topics["/bus/stats"][-1]["model"] == "timed"
    if kind == "bus_off":
        last = {n["name"]: n for n in topics["/bus/stats"][-1]["nodes"]}
        assert last["joint6"]["state"] == "bus off" and last["joint6"]["tec"] > 255
    if kind in ("crc_error", "bus_off"):
        assert doc["bus"]["error_frames"] >= 32  # 32 errors of +8 take a TEC past 255


def test_sporadic_crc_errors_cost_retransmissions_but_no_fault():
    sc = scenario.parse(BASE.format(kind="crc_error") + 'frame = "JOINT_SENSORS_2"\nprobability = 0.05\n')
    res = run_scenario(sc)
    b = res.bus
    assert b["error_frames"] > 0 and res.faults == []
    hit = res.injected[0]["frames_hit"]
    assert b["error_frames"] == hit
    joint2 = next(n for n in b["nodes"] if n["name"] == "joint2")
    assert joint2["state"] == "error active" and joint2["tx_errors"] == hit and joint2["tec"] < 128


def test_a_timed_run_with_random_faults_is_deterministic(tmp_path):
    text = BASE.format(kind="crc_error") + 'frame = ["JOINT_SENSORS_2", "JOINT_SENSORS_3"]\nprobability = 0.1\n'
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    ra = run_scenario(scenario.parse(text), out=a)
    rb = run_scenario(scenario.parse(text), out=b)
    assert a.read_bytes() == b.read_bytes()
    assert ra.bus == rb.bus and ra.bus["error_frames"] > 0


@pytest.mark.parametrize("text, key, allowed", [
    ('[[fault]]\nkind = "frame_drop"\nt_s = 0.1\n', "fault[1].kind", 'model = "timed"'),
    ('[bus]\nmodel = "timed"\n[[fault]]\nkind = "melt"\nt_s = 0.1\n', "fault[1].kind", "frame_drop"),
    ('[bus]\nmodel = "timed"\n[[fault]]\nkind = "frame_drop"\nt_s = 0.1\nframe = "NOPE"\n', "fault[1].frame",
     "JOINT_SENSORS_1"),
    ('[bus]\nmodel = "timed"\n[[fault]]\nkind = "bus_off"\nt_s = 0.1\nnode = "joint9"\n', "fault[1].node",
     "joint7"),
    ('[[fault]]\nkind = "heartbeat_stop"\nt_s = 0.1\n', "fault[1].kind", "heartbeat_period_ms"),
    ('[bus]\nmodel = "timed"\nbitrate = 2000000\n', "bus.bitrate", "[10000, 1000000]"),
    ('[bus]\nmodel = "wireless"\n', "bus.model", "'timed'"),
    ('[bus.nodes.joint3]\nlatency = 3\n', "bus.nodes.joint3.latency", "receive_to_act_us"),
])
def test_a_bad_bus_or_fault_table_names_the_key_and_what_is_allowed(text, key, allowed):
    with pytest.raises(ConfigError) as e:
        scenario.parse('robot = "lwr7"\n' + text)
    assert key in str(e.value) and allowed in str(e.value)


def test_a_deadline_beyond_the_cycle_is_refused_and_an_unset_one_scales_with_a_faster_cycle():
    from hil_sim.loop import Loop
    sc = scenario.parse('robot = "sea1"\n[bus]\nmodel = "timed"\n[firmware]\nsensor_deadline_us = 1500\n')
    with pytest.raises(ConfigError, match="below the cycle time"):
        Loop(sc)
    fast = Loop(scenario.parse('robot = "sea1"\ndt_s = 0.0005\n[bus]\nmodel = "timed"\n'))  # 2 kHz, no setting
    assert fast.fw.pv["sensor_deadline_us"] == 300  # 60 % of the cycle, and readable as the parameter
    for _ in range(200):
        fast.tick()
    # classic CAN at 2 kHz is tight: telemetry and aux cycles push some sensor frames late, never three
    # cycles in a row, so the firmware stays up
    assert fast.fw.state.name == "DISABLED" and fast.fw.fault_code.name == "NONE"


def test_hil_sim_run_reports_a_bus_off_node_in_the_summary_json_and_mcap(tmp_path):
    out = tmp_path / "r.mcap"
    p = subprocess.run([sys.executable, "-m", "hil_sim.cli", "run", "bus_off_joint", "--json", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 5, p.stderr  # a fault: the verdict fails, and the exit code says so
    doc = json.loads(p.stdout)
    assert {"bitrate", "data_bitrate", "load_mean", "load_peak", "late_frames", "error_frames", "nodes"} <= set(
        doc["bus"])
    assert [(f["code"], f["joint"]) for f in doc["faults"]] == [("SENSOR_TIMEOUT", 3)]
    assert doc["verdict"]["ok"] is False
    assert [(c["check"], c["ok"]) for c in doc["verdict"]["checks"]] == [("fault SENSOR_TIMEOUT joint 3", False)]
    joint3 = next(n for n in doc["bus"]["nodes"] if n["name"] == "joint3")
    assert joint3["state"] == "bus off" and joint3["tx_errors"] == 32
    assert 0.6 < joint3["bus_off_at_s"] < 0.61  # 32 attempts of a ~13-bit start plus an error frame each
    assert {f["kind"] for f in doc["injected_faults"]} == {"crc_error", "bus_off"}
    states = [(m["t_s"], {n["name"]: n["state"] for n in m["nodes"]}["joint3"])
              for topic, _, d in read_messages(out) if topic == "/bus/stats" for m in [json.loads(d)]]
    assert states[0][1] == "error active" and states[-1][1] == "bus off"
    p = subprocess.run([sys.executable, "-m", "hil_sim.cli", "run", "bus_off_joint", "--out", ""],
                       capture_output=True, text=True, timeout=300)
    assert "node joint3" in p.stdout and "bus off" in p.stdout and "injected bus_off" in p.stdout
    assert "bus by frame" in p.stdout and "JOINT_SENSORS_j" in p.stdout


def test_an_offline_rerun_of_a_timed_bus_log_is_identical_and_sees_a_changed_threshold(tmp_path):
    out = tmp_path / "fd.mcap"
    run_scenario(scenario.load("bus_fd", {"duration_s": "1.0"}), out=out)

    def replay(*extra, code=0):  # jointctl: exit 0 identical, 1 different
        p = subprocess.run([sys.executable, "-m", "host_tools.cli", "replay", str(out), "--offline", "--json", *extra],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == code, p.stderr
        return json.loads(p.stdout)

    same = replay()
    assert same["identical"] is True and same["ticks"] == 1000 and same["bus"] == "timed"
    assert same["detections"] == same["log_detections"] and same["detections"]
    changed = replay("--set", "collision_nominal_Nm_j3=80", "--set", "collision_accel_Nm_j3=80", code=1)
    assert changed["identical"] is False
    assert not any(d["kind"] == "collision" and d["joint"] == 3 for d in changed["detections"])


SEEN_CLIENT = """
import can, sys, time
bus = can.Bus(interface="remote", channel=sys.argv[1])
seen = {}
t0 = time.time()
while time.time() - t0 < 3.0:
    m = bus.recv(0.2)
    if m is not None:
        seen[m.arbitration_id] = [m.is_fd, m.bitrate_switch, m.is_error_frame]
bus.shutdown()
print(__import__("json").dumps(seen))
"""


def test_serve_runs_the_timed_fd_bus_for_clients_in_other_processes(tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "bus_off_joint", "--port", str(port),
                             "--realtime-factor", "0.25", "--duration", "60"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for_port(port), proc.stderr.read() if proc.poll() is not None else "no server"
        time.sleep(0.5)
        p = subprocess.run([sys.executable, "-c", SEEN_CLIENT, f"ws://127.0.0.1:{port}/"], capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        seen = {int(k): v for k, v in json.loads(p.stdout).items()}
        # the controller's and the modules' frames go as FD with bit-rate switch on this bus; the timing
        # model's error frames (joint 5's CRC errors) stay statistics inside the loop
        for fid in (0x080, 0x100, 0x111, 0x117):
            assert seen[fid] == [True, True, False]
        assert not any(v[2] for v in seen.values())
    finally:
        proc.terminate()
        proc.wait(30)


ECHO_CLIENT = """
import can, sys, time
bus = can.Bus(interface="remote", channel=sys.argv[1])
time.sleep(0.3)
bus.send(can.Message(arbitration_id=0x7AB, is_extended_id=False, data=bytes([1, 2, 3])))
ids, seq = {}, []
t0 = time.time()
while time.time() - t0 < 1.5:
    m = bus.recv(0.2)
    if m is not None:
        ids[m.arbitration_id] = ids.get(m.arbitration_id, 0) + 1
        seq.append([m.arbitration_id, m.is_fd, m.bitrate_switch, bytes(m.data).hex()])
bus.shutdown()
print(__import__("json").dumps({"ids": ids, "seq": seq}))
"""


def test_serve_on_the_timed_bus_gives_clients_and_the_recording_every_frame_once(tmp_path):
    """GIVEN serve on the timed FD bus (frames leave the loop as its row tap's arrays) with a recording
    WHEN a client sends one foreign frame and listens THEN the client gets the loop's frames but not its
    own frame back, the recording holds that frame once among all the others, and what serve says it
    sent to the shared bus is what the recording holds, less the client's frame."""
    port, out = free_port(), tmp_path / "serve.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "hand_impact", "--port", str(port),
                             "--realtime-factor", "0.5", "--duration", "3", "--json", "--out", str(out)],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for_port(port), proc.stderr.read() if proc.poll() is not None else "no server"
        p = subprocess.run([sys.executable, "-c", ECHO_CLIENT, f"ws://127.0.0.1:{port}/"], capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        got = json.loads(p.stdout)
        seen = {int(k): v for k, v in got["ids"].items()}
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, stderr
    stats = json.loads(stdout)
    assert 0x7AB not in seen  # what a client sends is not echoed back to it by the simulation
    assert seen[0x080] > 100 and seen[0x100] > 100 and seen[0x117] > 100  # SYNC, JOINT_CMD_FD, JOINT_SENSORS_7
    recorded = [m for m in can.LogReader(str(out)) if not m.is_error_frame]
    assert sum(m.arbitration_id == 0x7AB for m in recorded) == 1 and stats["frames_from_shared_bus"] == 1
    assert stats["frames_to_shared_bus"] == len(recorded) - 1 > 10_000
    assert stats["frames_dropped_for_slow_clients"] == 0  # the server process's count, reported at its close
    # what the client got is a stretch of the recording, frame for frame, in the bus's order
    rec = [[m.arbitration_id, m.is_fd, m.bitrate_switch, bytes(m.data).hex()] for m in recorded
           if m.arbitration_id != 0x7AB]
    seq = got["seq"]
    assert len(seq) > 1000
    starts = [i for i in range(len(rec) - len(seq) + 1) if rec[i] == seq[0] and rec[i:i + len(seq)] == seq]
    assert len(starts) == 1


def test_a_controller_gone_bus_off_leaves_every_module_braked_on_its_own_command_timeout():
    sc = scenario.parse(BASE.format(kind="bus_off") + 'node = "controller"\n')
    res = run_scenario(sc)
    ctrl = next(n for n in res.bus["nodes"] if n["name"] == "controller")
    assert ctrl["state"] == "bus off"
    # no SYNC, so no sensor frames: the firmware faults, but cannot say so on the bus
    assert res.internal["fault_code"] == "SENSOR_TIMEOUT" and res.faults == []
    assert all(res.internal["brakes_engaged"])  # each module's own safe state (cmd_timeout_cycles)


def test_corrupted_host_requests_are_never_executed_and_the_run_reports_them(tmp_path):
    """GIVEN hand_impact with every HOST_REQ payload corrupted before the host's CAN controller (a bit flips:
    the CAN CRC is good, the E2E CRC-8 is not) WHEN it runs, with two seeds THEN the firmware executes none of
    them: the arm is never enabled, never moves, nothing is detected; it answers none, and the run reports
    every request as dropped for its CRC."""
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    for seed in (7, 8):
        sc = scenario.parse(text + f'\n[[fault]]\nkind = "payload_corrupt"\nt_s = 0.0\nframe = "HOST_REQ"\n'
                                   f'probability = 1.0\nseed = {seed}\n')
        res = run_scenario(sc, out=None)
        doc = json.loads(json.dumps(res.to_json()))
        internal = doc["firmware_internal"]
        sent = len(sc.commands) + sum(len(c.q_rad) for c in sc.commands if c.cmd == "move")  # a move: targets too
        assert internal["host_requests"] == sent >= 10
        assert internal["host_dropped"] == {"crc": sent, "repeated": 0, "malformed": 0}
        assert [state for _, state in doc["reflex"]] == ["DISABLED"] and doc["detections"] == []
        assert all(internal["brakes_engaged"])
        assert [(c["onset_s"], c["peak_force_N"]) for c in doc["contacts"]] == [(None, 0.0)]  # it never moved
        hit = [f for f in doc["injected_faults"] if f["kind"] == "payload_corrupt"]
        assert len(hit) == 1 and hit[0]["frames_hit"] == sent and hit[0]["target"] == "0x601"
