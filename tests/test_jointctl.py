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
from joint_firmware import e2e, protocol
from joint_firmware import params as P

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
ROOT = Path(__file__).resolve().parents[1]
JOINTCTL = [sys.executable, "-m", "host_tools.cli"]


def test_builders_pin_their_exact_bytes():
    """Host requests with their E2E: CMD_ID (or OP) in the low nibble of byte 0, ALIVE (the sequence number's
    low nibble) in the high one, CRC-8/SAE-J1850 over the ID and payload in byte 7."""
    crc = lambda fid, body: bytes([e2e.crc8_sae_j1850(fid.to_bytes(2, "little") + body)])  # noqa: E731
    body = bytes([0x71, 7, 0, 0, 0, 0, 0])
    assert bytes(builders.enable(7).data) == body + crc(0x601, body)
    assert builders.enable(7).arbitration_id == 0x601
    body = bytes([0x84, 8, 3]) + bytes.fromhex("0000c03f")  # float32 1.5, little endian
    assert bytes(builders.set_target(8, 3, 1.5).data) == body + crc(0x601, body)
    m = builders.param_write(9, "debounce_samples", 5)
    body = bytes([0x92, 0x09, 0x20]) + bytes.fromhex("0000a040")  # OP 2, ALIVE 9, SEQ 9, INDEX 0x200, 5.0
    assert m.arbitration_id == 0x602 and bytes(m.data) == body + crc(0x602, body)
    body = bytes([0xA5, 10, 0, 0, 0, 0, 0])
    assert bytes(builders.move(10, 0.0).data) == body + crc(0x601, body)
    assert bytes(builders.restamp(builders.move(10, 0.0), 11).data)[:1] == bytes([0xB5])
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
    # a target past the joint's limit: the firmware's bound, reported in the unit typed
    rc, _, err = run(bus_args + ["move", "400", "--deg", "--joint", "1"])
    assert rc == 1 and "move: target of joint 1: BAD_ARGUMENT (the firmware's maximum: " in err, err
    bound = float(err.split("the firmware's maximum: ")[1].split()[0])
    assert err.rstrip().endswith(" deg)") and 90 < bound < 360, err  # degrees, as typed
    # WHEN it moves into the forearm
    rc, out, err = run(bus_args + ["move", "40", "--deg"])
    assert rc == 0, err
    # THEN status shows the collision on joint 1, held until acknowledged
    doc = _wait_state(bus_args, "HOLD", runner=runner)
    assert doc["collision_joint"] == 1
    # and its table says so on the joint's row, from the firmware's latched mask, whatever the residual is now
    assert doc["joints"][0]["detected"] == "collision"
    # with the identified contact (repeated with the telemetry while the episode lasts): the one link, a
    # point on its surface and a force pushing the pendulum back
    ident = doc["identified_contact"]
    assert ident["link"] == 1 and ident["candidate_links"] == [1] and ident["force_norm_N"] > 1.0, ident
    assert run(bus_args + ["ack"])[0] == 0
    doc = _wait_state(bus_args, "OPERATIONAL", runner=runner)
    assert doc["collision_joint"] == 0 and doc["identified_contact"] is None


def _answers_checks(bus_args, run):
    """The answers of section 3 on the 1-DoF controller, DISABLED: read-only refused before sending, a
    parameter of a joint it lacks, live values in `param list`, one target per joint, bounds in the unit typed."""
    rc, _, err = run(bus_args + ["param", "set", "aux_period_ticks", "5"])
    assert rc == 2 and "refused before sending: aux_period_ticks is read-only (fixed at 10 ticks" in err, err
    rc, _, err = run(bus_args + ["param", "get", "collision_nominal_Nm_j7"])
    assert rc == 1 and "NO_SUCH_JOINT (a parameter of a joint this controller lacks: it drives 1 joint)" in err, err
    assert run(bus_args + ["param", "set", "telemetry_period_ticks", "20"])[0] == 0
    rc, out, _ = run(bus_args + ["param", "list"])
    row = [line for line in out.splitlines() if " telemetry_period_ticks " in line]
    assert rc == 0 and len(row) == 1 and row[0].split()[2:5] == ["20", "*", "10"], row
    assert "collision_nominal_Nm_j1" in out and "collision_nominal_Nm_j2" not in out  # its joints only
    assert out.rstrip().endswith("changed from the default (*)")
    rc, out, _ = run(["param", "list", "--defaults", "--json"])  # no bus named, none needed
    assert rc == 0 and [r["default"] for r in json.loads(out) if r["name"] == "telemetry_period_ticks"] == [10]
    assert run(bus_args + ["param", "set", "telemetry_period_ticks", "10"])[0] == 0
    rc, _, err = run(bus_args + ["move", "40", "20", "--deg"])
    assert rc == 2 and "2 targets for a controller of 1 joint: give one per joint (in deg), or one with --joint J" \
        in err, err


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
        # 4 s: on a loaded machine the first second can pass before the remote client hears the loop
        rc, out, _ = run(bus_args + ["monitor", "--duration", "4"])
        assert rc == 0 and "DISABLED" in out and "frames/s" in out
        # a healthy bus: no E2E error, also not for the frames heard while the thresholds were read
        assert "E2E errors: CRC 0, counter 0, length 0" in out and "{" not in out, out
        rc, out, _ = run(bus_args + ["send", "601#0901000000000000"])  # a raw HEARTBEAT: the frame and the answer
        sent, answer = out.splitlines()  # the E2E filled in: a fresh ALIVE in byte 0's high nibble, the CRC
        assert rc == 0 and sent.startswith("sent ") and " 601  [ 8]  " in sent and "HOST_REQ CMD_ID=HEARTBEAT" in sent
        data = bytes.fromhex(sent.split("[ 8]")[1].split("HOST_REQ")[0].replace(" ", ""))
        assert data[0] & 0x0F == 9 and data[1:7] == bytes([1, 0, 0, 0, 0, 0])
        assert data[7] == e2e.crc8_sae_j1850(b"\x01\x06" + data[:7]), out
        assert answer.startswith("answer ") and "HOST_RESP CMD_ID=HEARTBEAT" in answer and "SEQ=1, STATUS=OK" in answer
        # as typed (--raw), the CRC byte 00 fails: the controller drops the frame and nothing answers
        rc, out, err = run(bus_args + ["send", "--raw", "601#0901000000000000"])
        assert rc == 3 and out.startswith("sent ") and "no answer (0x581) within 1 s" in err, (out, err)
        _answers_checks(bus_args, run)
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
    # SIGTERM once it records (its file exists: the handler is in place by then), however long a loaded
    # machine takes to start it; then 2 s of frames
    deadline = time.time() + 30
    while not (tmp_path / "until.mcap").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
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
    p = _run(["param", "list", "--defaults", "--json"])  # the table alone: no bus
    assert p.returncode == 0 and any(r["name"] == "k_obs_1_s_j1" for r in json.loads(p.stdout))
    p = _run(["-c", "ws://127.0.0.1:9/", "param", "list"])  # the controller's values: none answers here
    assert p.returncode == 3 and "jointctl param list --defaults" in p.stderr


# ---- bad input: a message that names it and what is allowed, a documented exit code, never a traceback
NO_BUS = ["-c", "ws://127.0.0.1:9/"]  # nothing listens there: a command that needs the bus says so (exit 3)
JOINTCTL_BAD = [
    (["status", "--bogus"], 2, "unrecognized arguments: --bogus"),
    (["move"], 2, "required: targets"),
    (["move", "abc"], 2, "invalid float value: 'abc'"),
    (["move", "1", "--duration", "-1"], 2, "--duration: -1: expected a finite time > 0 s"),
    (["strategy", "bogus"], 2, "invalid choice: 'bogus'"),
    (["param", "set", "k_obs_1_s_j1", "abc"], 2, "'abc' is not a number"),
    (["param", "set", "k_obs_1_s_j1", "nan"], 2, "NaN is not a value; allowed [1, 500]"),
    (["param", "set", "k_obs_1_s_j1", "1e9"], 2, "outside the allowed range [1, 500]"),
    (["param", "get", "0xZZ"], 2, "unknown parameter '0xZZ': give a name or an index 0x0100 to 0x0401"),
    (["param", "set", "0x", "1"], 2, "unknown parameter '0x'"),
    (["param", "set", "0x9999", "1"], 2, "unknown parameter '0x9999'"),
    (["send", "601##Z00"], 2, "needs one hex flags digit after ##"),
    (["send", "601##."], 2, "needs one hex flags digit after ##"),
    (["send", "XYZ#00"], 2, "'XYZ' is not hex"),
    (["send", "601#0"], 2, "whole bytes"),
    (["send", "601#" + "00" * 9], 2, "9 bytes, at most 8"),
    (["replay", "/no/such.log"], 4, "no such file"),
    (["replay", "x.log", "--speed", "-1"], 2, "--speed -1: expected a factor > 0"),
    (["replay", "x.log", "--ids", "ZZ"], 2, "expected comma-separated hex IDs"),
    (["record", "x.txt"], 2, "expected a file ending in .mcap"),
    (["record", "x.mcap", "--joints", "0"], 2, "--joints 0: expected 1 to 7"),
    (["record", "x.mcap", "--duration", "-5"], 2, "--duration: -5: expected a finite time > 0 s"),
    (["dump", "--count", "-1"], 2, "--count: -1: expected a frame count >= 1"),
    (["dump", "--ids", "Q"], 2, "expected comma-separated hex IDs"),
    (["--timeout", "-1", "status"], 2, "--timeout: -1: expected a timeout in (0, 60] s"),
    (["--retries", "x", "status"], 2, "--retries: 'x' is not a whole number"),
    (["status"], 3, "start a simulated controller with: hil-sim serve"),
    (["dump", "--duration", "1"], 3, "cannot open remote channel ws://127.0.0.1:9/"),
    (["-i", "nosuchinterface", "status"], 2, "-i nosuchinterface: not a python-can interface here (allowed: "),
]
HIL_SIM_BAD = [
    (["run", "nosuch"], 3, "expected an existing scenario file or one of: bus_classic_overload"),
    (["run", "--set", "x"], 3, "expected KEY=VALUE"),
    (["run", "--set", "duration_s=inf"], 3, "duration_s = 'inf': expected a number in (0, 3600]"),
    (["run", "--set", "dt_s=inf"], 3, "dt_s = 'inf': expected a number in [0.0001, 0.01]"),
    (["run", "--set", "seed=4294967296"], 3, "expected a whole number in [0, 4294967295]"),
    (["run", "--set", "sensors.encoder_noise_counts=nan"], 3, "expected a number in [0, 1e+06]"),
    (["run", "--set", "sensors.encoder_noise_counts=-1"], 3, "expected a number in [0, 1e+06]"),
    (["run", "--seed", "x"], 2, "invalid int value: 'x'"),
    (["run", "--duration", "0"], 2, "expected a finite duration > 0 s"),
    (["run", "--out", "x.txt"], 3, "expected a file ending in .mcap"),
    (["run", "--plot", "x.jpg"], 3, "expected a file ending in .png, .pdf, .svg"),
    (["run", "/etc/hostname"], 3, "expected valid TOML"),
    (["run", "--plot", "/no-such-dir/x.png"], 3, "x.png: expected a file in an existing folder (there is no folder "
                                                 "/no-such-dir)"),
    (["run", "--log", "/no-such-dir/x.log"], 3, "expected a file in an existing folder"),
    (["run", "--out", "/tmp"], 3, "expected a file ending in .mcap"),
    (["rerun", "no-such.log"], 4, "no-such.log: no such file"),
    (["rerun", "x.log", "--ids", "ZZ"], 2, "expected comma-separated hex IDs"),
    (["serve", "nosuch"], 3, "expected an existing scenario file"),
    (["serve", "--port", "99999"], 2, "99999 outside 0..65535"),
    (["serve", "--rate-hz", "1"], 3, "expected a rate in [10, 10000] Hz"),
    (["serve", "--realtime-factor", "0"], 3, "expected a factor in [0.01, 100]"),
    (["scenarios", "extra"], 2, "unrecognized arguments: extra"),
    (["bogus"], 2, "invalid choice: 'bogus'"),
]


def _in_process(main, argv, capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's usage errors
        rc = e.code
    return rc, capsys.readouterr().err


def test_every_subcommand_answers_malformed_arguments_with_a_message_and_its_exit_code(capsys, tmp_path,
                                                                                       monkeypatch):
    """GIVEN malformed arguments to every subcommand of both CLIs WHEN each runs THEN it exits with its
    documented non-zero code and a message naming the bad input and what is allowed; nothing raises."""
    from hil_sim.cli import main as hil_sim_main
    monkeypatch.chdir(tmp_path)
    for argv, code, says in JOINTCTL_BAD:
        rc, err = _in_process(jointctl_main, NO_BUS + argv, capsys)
        assert rc == code and says in err, (argv, rc, err)
    for argv, code, says in HIL_SIM_BAD:
        rc, err = _in_process(hil_sim_main, argv, capsys)
        assert rc == code and says in err, (argv, rc, err)
    # and through the installed entry points, as a user meets them: the same answers, no traceback
    for cmd, argv, code, says in ((JOINTCTL, JOINTCTL_BAD[11][0], 2, JOINTCTL_BAD[11][2]),
                                  ([sys.executable, "-m", "hil_sim.cli"], HIL_SIM_BAD[2][0], 3, HIL_SIM_BAD[2][2])):
        p = subprocess.run(cmd + argv, capture_output=True, text=True, timeout=60, env=ENV, cwd=tmp_path)
        assert p.returncode == code and says in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_dump_record_and_monitor_say_the_bus_went_away_and_record_finishes_its_file(tmp_path):
    """GIVEN dump, record (MCAP) and monitor on a served bus WHEN the server stops THEN each says the bus went
    away, exits 5 without a traceback, and the recording reads back whole (its summary is written)."""
    from mcap.reader import make_reader
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "sea_impact", "--port", str(port),
                               "--duration", "5", "--realtime-factor", "0.5", "--low-cpu"], env=ENV, cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_for_port(port)
        bus = ["-c", f"ws://127.0.0.1:{port}/"]
        out = tmp_path / "gone.mcap"
        clients = [subprocess.Popen(JOINTCTL + bus + verb, env=ENV, cwd=tmp_path, stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, text=True)
                   for verb in (["dump"], ["record", str(out)], ["monitor"])]
        errs = [c.communicate(timeout=60)[1] for c in clients]
    finally:
        server.kill()
        server.wait(10)
    for c, err in zip(clients, errs):
        assert c.returncode == 5 and "the bus went away" in err and "Traceback" not in err, err
    assert "recorded to" in errs[1] and "which is complete" in errs[1]
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 1000


def test_an_offline_rerun_of_a_log_without_metadata_checks_the_joint_count_and_names_its_scenario(tmp_path):
    """GIVEN a 1-DoF run's raw .log (no metadata) WHEN it is re-run offline THEN the 7-DoF default is refused
    with the log's joint count and the shipped scenarios that match it; with --scenario sea_impact it re-runs
    identical and says which scenario it used and how to choose another."""
    log = tmp_path / "sea.log"
    p = subprocess.run([sys.executable, "-m", "hil_sim.cli", "run", "sea_impact", "--duration", "0.5", "--out", "",
                        "--log", str(log)], capture_output=True, text=True, timeout=120, env=ENV)
    assert p.returncode == 0, p.stderr
    p = _run(["replay", str(log), "--offline"])
    assert p.returncode == 2 and "drives 1 joint" in p.stderr and "hand_impact (the default) has 7" in p.stderr
    assert "shipped with 1: sea_impact" in p.stderr and "Traceback" not in p.stderr
    p = _run(["replay", str(log), "--offline", "--scenario", "sea_impact"])
    assert p.returncode == 0 and "outputs identical" in p.stdout, p.stderr
    assert "with scenario sea_impact (--scenario; --scenario NAME|FILE for another)" in p.stderr


def test_a_jointctl_move_killed_mid_move_stops_the_arm_after_the_heartbeat_timeout(tmp_path):
    """GIVEN hil-sim serve in real time with the default configuration, the arm enabled by jointctl WHEN a
    `jointctl move` (which stays with its move, sending heartbeats) is SIGKILLed in the middle of it THEN the
    controller faults with HEARTBEAT_TIMEOUT, 500 ms of simulated time after the last heartbeat on the bus
    (to the tick); and a move that runs to its end says goodbye, so the arm stays enabled after it."""
    port = free_port()
    out = tmp_path / "serve.mcap"
    server = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", "serve", "sea_impact", "--no-script",
                               "--port", str(port), "--duration", "120", "--out", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV, cwd=tmp_path)
    try:
        assert wait_for_port(port), "hil-sim serve did not start"
        bus_args = ["-i", "remote", "-c", f"ws://127.0.0.1:{port}/", "--timeout", "1.0"]
        _wait_state(bus_args, "DISABLED", runner=_subprocess_runner)
        assert _run(bus_args + ["enable"]).returncode == 0
        _wait_state(bus_args, "OPERATIONAL", runner=_subprocess_runner)
        p = _run(bus_args + ["move", "-10", "--deg", "--duration", "0.5", "--json"])
        assert p.returncode == 0 and json.loads(p.stdout)["supervised"] is True, p.stderr
        time.sleep(1.5)  # three timeouts after its goodbye
        assert _subprocess_runner(bus_args + ["--json", "status"])["state"] == "OPERATIONAL"
        # a slow move (20 s): a loaded machine's slow status calls still find it under way
        mover = subprocess.Popen(JOINTCTL + bus_args + ["move", "-40", "--deg", "--duration", "20"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
        # killed once its move is under way (the arm moving), however long a loaded machine takes to start it
        deadline = time.time() + 30
        while time.time() < deadline:
            doc = _subprocess_runner(bus_args + ["--json", "status"])
            if doc and abs(doc["joints"][0]["dq_rad_s"]) > 0.01:
                break
            time.sleep(0.2)
        else:
            raise AssertionError(f"the move never started: {doc}")
        assert mover.poll() is None  # still with its move
        mover.kill()
        mover.wait(10)
        # (the fault's timing is asserted from the recording below, to the tick; this wait is only wall time)
        doc = _wait_state(bus_args, "FAULT", seconds=20, runner=_subprocess_runner)
        assert doc["fault"] == "HEARTBEAT_TIMEOUT"
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    from hil_sim.recorder import read_messages
    import base64
    hb, faults = [], []
    for topic, t_ns, data in read_messages(out):
        if topic in ("/tf", "/scene"):  # the 3D topics are protobuf
            continue
        m = json.loads(data)
        if topic == "/can" and m["arbitration_id"] == 0x601:
            raw = base64.b64decode(m["data"])
            if raw[0] & 0x0F == int(protocol.Command.HEARTBEAT):
                hb.append(t_ns * 1e-9)
        elif topic == "/firmware/events" and m["event"] == "FAULT":
            faults.append((m["t_s"], m["code"]))
    assert [code for _, code in faults] == ["HEARTBEAT_TIMEOUT"]
    last = max(t for t in hb if t < faults[0][0])
    assert 0.5 <= faults[0][0] - last <= 0.502 + 0.001, (last, faults)


def test_param_save_and_load_round_trip_a_controllers_parameters_and_load_is_refused_while_operational(
        capsys, tmp_path):
    # GIVEN a served 1-joint controller on the in-process virtual bus
    channel = f"params-{time.monotonic_ns()}"
    sc = scenario.load("sea_impact")
    sc.commands = []
    shared = SharedBus(can.Bus(interface="virtual", channel=channel))
    stop = threading.Event()
    th = threading.Thread(target=serve, args=(Loop(sc), shared, 1000.0, 0.5, None, stop), daemon=True)
    th.start()
    bus = ["-i", "virtual", "-c", channel, "--timeout", "1.0"]

    def run(*args):
        capsys.readouterr()
        rc = jointctl_main(bus + list(args))
        cap = capsys.readouterr()
        return rc, cap.out, cap.err
    try:
        _wait_state(bus, "DISABLED", runner=lambda a: json.loads(run(*a[len(bus):])[1] or "null"))
        # WHEN a file of thresholds is loaded into the disabled arm and the controller's parameters saved
        mine = tmp_path / "mine.toml"
        mine.write_text("collision_nominal_Nm_j1 = 12.5\ncontact_nominal_Nm_j1 = 4.25\ndebounce_samples = 4\n")
        rc, out, err = run("--json", "param", "load", str(mine))
        assert rc == 0 and json.loads(out)["written"] == 3, err
        saved = tmp_path / "saved.toml"
        rc, out, err = run("--json", "param", "save", str(saved))
        assert rc == 0, err
        # THEN the saved file has every writable parameter of this controller with the loaded values, and
        # hil-sim run --params reads it as it is
        values = P.read_file(saved)
        assert values["collision_nominal_Nm_j1"] == 12.5 and values["contact_nominal_Nm_j1"] == 4.25
        assert values["debounce_samples"] == 4 and "aux_period_ticks" not in values  # read-only: not saved
        assert "collision_nominal_Nm_j2" not in values  # a 1-joint controller has no joint 2
        assert json.loads(out)["saved"] == len(values)
        from hil_sim.tune import read_params
        assert scenario.load("sea_impact", read_params(saved)).firmware_params["collision_nominal_Nm_j1"] == 12.5
        # a bad file is refused before anything is sent, naming the key
        bad = tmp_path / "bad.toml"
        bad.write_text("contact_nominal_Nm_j1 = 3.0\naux_period_ticks = 5\n")
        rc, _, err = run("param", "load", str(bad))
        assert rc == 2 and "refused before sending" in err and "aux_period_ticks is read-only" in err
        assert P.read_file(saved)["contact_nominal_Nm_j1"] == 4.25
        # and while the arm is enabled the firmware refuses the safety parameters: the load stops at once
        assert run("enable")[0] == 0
        _wait_state(bus, "OPERATIONAL", runner=lambda a: json.loads(run(*a[len(bus):])[1] or "null"))
        rc, _, err = run("param", "load", str(mine))
        assert rc == 1 and "0 of 3 written before it" in err and "load the file with the arm disabled" in err
    finally:
        stop.set()
        th.join(10)
        shared.bus.shutdown()
