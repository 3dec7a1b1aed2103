"""jointctl end to end: against hil-sim serve in a subprocess, on the in-process virtual bus, and alone."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import pytest
from netutil import free_port, wait_for_port

from hil_sim import scenario
from hil_sim.loop import Loop
from hil_sim.serve import SharedBus, serve
from host_tools import builders
from host_tools.cli import main as jointctl_main, parse_cansend

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
ROOT = Path(__file__).resolve().parents[1]
JOINTCTL = [sys.executable, "-m", "host_tools.cli"]


def test_builders_pin_their_exact_bytes():
    assert bytes(builders.enable(7).data) == bytes([1, 7, 0, 0, 0, 0, 0, 0])
    assert builders.enable(7).arbitration_id == 0x601
    m = builders.set_target(8, 3, 1.5)
    assert bytes(m.data) == bytes([4, 8, 3, 0]) + bytes.fromhex("0000c03f")  # float32 1.5, little endian
    m = builders.param_write(9, "debounce_samples", 5)
    assert m.arbitration_id == 0x602 and bytes(m.data) == bytes([2, 9, 0x00, 0x02]) + bytes.fromhex("0000a040")
    assert bytes(builders.move(10, 0.0).data) == bytes([5, 10, 0, 0, 0, 0, 0, 0])
    with pytest.raises(builders.ArgumentError, match=r"outside the allowed range \[1, 50\]"):
        builders.param_write(1, "debounce_samples", 99)


def test_cansend_syntax():
    m = parse_cansend("601#0107000000000000")
    assert m.arbitration_id == 0x601 and bytes(m.data) == bytes([1, 7, 0, 0, 0, 0, 0, 0]) and not m.is_extended_id
    assert parse_cansend("1ABCDEF0#11.22").is_extended_id and bytes(parse_cansend("1ABCDEF0#11.22").data) == b"\x11\x22"
    assert parse_cansend("123#R").is_remote_frame
    fd = parse_cansend("100##1" + "00" * 20)
    assert fd.is_fd and fd.bitrate_switch and len(fd.data) == 20
    for bad in ("12#00", "123#0", "800#00", "123#" + "00" * 9, "xyz#00"):
        with pytest.raises(Exception):
            parse_cansend(bad)


def _run(args, timeout=60):
    return subprocess.run(JOINTCTL + args, capture_output=True, text=True, timeout=timeout, env=ENV)


def _wait_state(bus_args, want, seconds=20.0, runner=None):
    deadline = time.time() + seconds
    doc = None
    while time.time() < deadline:
        doc = runner(bus_args + ["--json", "status"])
        if doc and doc["state"] == want:
            return doc
        time.sleep(0.3)
    raise AssertionError(f"state {want} not reached: {doc}")


def _subprocess_runner(args):
    p = _run(args)
    return json.loads(p.stdout) if p.returncode == 0 else None


def _flow(bus_args, run, runner):
    # GIVEN the 1-DoF pendulum with a forearm at +20 degrees, nothing scripted: jointctl is the host,
    # and like a real host it waits for the controller to come up (ENABLE in INIT is refused)
    _wait_state(bus_args, "DISABLED", runner=runner)
    assert run(bus_args + ["enable"])[0] == 0
    doc = _wait_state(bus_args, "OPERATIONAL", runner=runner)
    assert doc["joints"][0]["collision_threshold_Nm"] == 10.0
    # a safety parameter cannot change while operational: rejected by the firmware, with its status
    rc, out, err = run(bus_args + ["param", "set", "collision_nominal_Nm_j1", "12"])
    assert rc == 1 and "NOT_ALLOWED in state OPERATIONAL" in err
    # a value outside the table's range is refused before anything is sent, naming the range
    rc, out, err = run(bus_args + ["param", "set", "collision_nominal_Nm_j1", "900"])
    assert rc == 2 and "allowed range [0.1, 300]" in err
    # WHEN it moves into the forearm
    rc, out, err = run(bus_args + ["move", "40", "--deg"])
    assert rc == 0, err
    # THEN status shows the collision on joint 1, held until acknowledged
    doc = _wait_state(bus_args, "HOLD", runner=runner)
    assert doc["collision_joint"] == 1
    assert run(bus_args + ["ack"])[0] == 0
    doc = _wait_state(bus_args, "OPERATIONAL", runner=runner)
    assert doc["collision_joint"] == 0


def test_the_host_flow_against_hil_sim_serve_in_a_subprocess(tmp_path):
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "sea_impact", "--no-script",
                               "--port", str(port), "--realtime-factor", "0.5", "--duration", "300"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV, cwd=tmp_path)
    try:
        assert wait_for_port(port), "hil-sim serve did not start"
        bus_args = ["-i", "remote", "-c", f"ws://127.0.0.1:{port}/", "--timeout", "1.0"]

        def run(args):
            p = _run(args)
            return p.returncode, p.stdout, p.stderr
        _flow(bus_args, run, _subprocess_runner)
        # the other commands, through the real CLI
        assert run(bus_args + ["strategy", "zero_g"])[0] == 0
        assert _subprocess_runner(bus_args + ["--json", "status"])["strategy"] == "ZERO_G"
        assert run(bus_args + ["stop"])[0] == 0
        rc, _, err = run(bus_args + ["reset"])
        assert rc == 1 and "NOT_ALLOWED" in err  # nothing to reset outside FAULT
        assert run(bus_args + ["disable"])[0] == 0
        assert _wait_state(bus_args, "DISABLED", runner=_subprocess_runner)["state"] == "DISABLED"
        rc, out, _ = run(bus_args + ["status"])
        assert rc == 0 and "state DISABLED" in out and "residual" in out
        rc, out, _ = run(bus_args + ["dump", "--count", "40"])
        assert rc == 0 and "JOINT_SENSORS_1 MOTOR_COUNTS=" in out and "SYNC SYNC_TICK=" in out
        rc, out, _ = run(bus_args + ["monitor", "--duration", "2"])
        assert rc == 0 and "DISABLED" in out and "frames/s" in out
        assert run(bus_args + ["send", "601#0901000000000000"])[0] == 0  # a raw HEARTBEAT
        _record_checks(bus_args, tmp_path)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)


def _record_checks(bus_args, tmp_path):
    """jointctl record against the running serve: MCAP with decoded topics, a python-can format, SIGTERM."""
    from hil_sim.recorder import read_messages
    # WHEN it records 1.5 s to MCAP, the joint count taken from the controller's own telemetry
    p = _run(bus_args + ["record", str(tmp_path / "live.mcap"), "--duration", "1.5", "--json"])
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["joints"] == 1 and doc["frames"] > 500
    msgs = read_messages(tmp_path / "live.mcap")
    topics = [t for t, _, _ in msgs]
    assert topics.count("/can") == doc["frames"]
    states = [json.loads(d) for t, _, d in msgs if t == "/joint_states"]
    assert len(states) > 10 and states[0]["name"] == ["joint1"] and len(states[0]["position"]) == 1
    assert {json.loads(d)["state"] for t, _, d in msgs if t == "/firmware/state"} == {"DISABLED"}
    assert len(list(can.LogReader(str(tmp_path / "live.mcap")))) == doc["frames"]  # python-can reads it too
    # AND to candump's log format through python-can's writer: frames that cantools decodes with the DBC
    p = _run(bus_args + ["record", str(tmp_path / "live.log"), "--duration", "0.5", "--ids", "80,111"])
    assert p.returncode == 0, p.stderr
    db = cantools.database.load_file(str(ROOT / "joint_firmware" / "protocol.dbc"))
    frames = list(can.LogReader(str(tmp_path / "live.log")))
    assert frames and {m.arbitration_id for m in frames} == {0x80, 0x111}
    assert all("SYNC_TICK" in db.decode_message(m.arbitration_id, m.data) for m in frames if m.arbitration_id == 0x80)
    # AND until SIGTERM: a clean stop, the file complete (its summary section written)
    proc = subprocess.Popen(JOINTCTL + bus_args + ["record", str(tmp_path / "until.mcap")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "frames in" in err, err
    from mcap.reader import make_reader
    with open(tmp_path / "until.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 100


def test_the_same_flow_on_the_in_process_virtual_bus(capsys):
    channel = f"jointctl-{time.monotonic_ns()}"
    sc = scenario.load("sea_impact")
    sc.commands = []
    loop = Loop(sc)
    shared = SharedBus(can.Bus(interface="virtual", channel=channel))
    stop = threading.Event()
    th = threading.Thread(target=serve, args=(loop, shared, 1000.0, 0.5, None, stop), daemon=True)
    th.start()
    bus_args = ["-i", "virtual", "-c", channel, "--timeout", "1.0"]

    def run(args):
        capsys.readouterr()
        rc = jointctl_main(args)
        cap = capsys.readouterr()
        return rc, cap.out, cap.err

    def runner(args):
        rc, out, _ = run(args)
        return json.loads(out) if rc == 0 else None

    try:
        _flow(bus_args, run, runner)
    finally:
        stop.set()
        th.join(10)
        shared.bus.shutdown()


def test_no_firmware_on_the_bus_exits_with_the_no_answer_code_within_its_timeout():
    t0 = time.monotonic()
    p = _run(["-i", "virtual", "-c", f"empty-{time.monotonic_ns()}", "--timeout", "0.3", "--retries", "1", "enable"])
    assert p.returncode == 3
    assert time.monotonic() - t0 < 30
    assert "no answer on virtual channel empty-" in p.stderr and "hil-sim serve" in p.stderr
    assert "Traceback" not in p.stderr


def test_usage_errors_exit_2_without_touching_the_bus():
    p = _run(["param", "set", "no_such_param", "1"])
    assert p.returncode == 2 and "unknown parameter" in p.stderr
    p = _run(["send", "12#00"])
    assert p.returncode == 2 and "3 or 8 hex digits" in p.stderr
    for args, says in ((["record", "x.txt"], "expected a file ending in .mcap, .asc"),
                       (["record", "/no/such/dir/x.mcap"], "no directory /no/such/dir"),
                       (["record", "x.mcap", "--joints", "9"], "--joints 9: expected 1 to 7")):
        p = _run(args)
        assert p.returncode == 2 and says in p.stderr and "Traceback" not in p.stderr, p.stderr
    p = _run(["param", "list", "--json"])
    assert p.returncode == 0 and any(r["name"] == "k_obs_1_s_j1" for r in json.loads(p.stdout))
