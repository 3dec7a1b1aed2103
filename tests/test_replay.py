"""Replay: MCAP in python-can's own tools, timed playback, offline re-run, foreign traffic, damaged logs."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import can
import cantools
import pytest
from netutil import free_port, wait_for_port

from host_tools.cli import main as jointctl_main
from hil_sim import scenario
from hil_sim.loop import firmware_config
from host_tools.mcap_io import McapLogError
from host_tools.replay import classify, read_log, schedule
from hil_sim.rerun import rerun
from joint_firmware.core import Firmware
from joint_firmware import protocol

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
PY = sys.executable


@pytest.fixture(scope="module")
def run_logs(tmp_path_factory):
    """A complete sea_impact run (collision at about 0.98 s) as MCAP and BLF, written by hil-sim run."""
    d = tmp_path_factory.mktemp("logs")
    p = subprocess.run([PY, "-m", "hil_sim.cli", "run", "sea_impact", "--duration", "1.5", "--json",
                        "--out", str(d / "run.mcap"), "--log", str(d / "run.blf")], capture_output=True, text=True,
                       timeout=300, cwd=d, env=ENV)
    assert p.returncode == 0, p.stderr
    return d, json.loads(p.stdout)


def jctl(*args, timeout=300):
    return subprocess.run([PY, "-m", "host_tools.cli", *args], capture_output=True, text=True, timeout=timeout,
                          env=ENV)


def test_python_can_reads_and_converts_mcap_through_its_entry_points(run_logs, tmp_path):
    d, doc = run_logs
    mcap_frames = list(can.LogReader(str(d / "run.mcap")))
    blf_frames = list(can.LogReader(str(d / "run.blf")))
    assert len(mcap_frames) == len(blf_frames) == doc["frames"]
    p = subprocess.run([PY, "-m", "can.logconvert", str(d / "run.blf"), str(tmp_path / "conv.mcap")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    conv = list(can.LogReader(str(tmp_path / "conv.mcap")))
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in conv] == \
           [(m.arbitration_id, bytes(m.data), m.is_fd) for m in blf_frames]
    assert all(abs(a.timestamp - b.timestamp) < 1e-6 for a, b in zip(conv, blf_frames))


def test_python_can_player_plays_an_mcap(run_logs):
    d, doc = run_logs
    p = subprocess.run([PY, "-m", "can.player", "-i", "virtual", "-c", "player-test", "--ignore-timestamps", "-v",
                        str(d / "run.mcap")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert sum("ID:" in line for line in p.stdout.splitlines()) == doc["frames"]


def test_python_can_logger_writes_mcap_from_a_live_bus(tmp_path):
    port = free_port()
    server = subprocess.Popen([PY, "-m", "hil_sim.cli", "serve", "sea_impact", "--port", str(port),
                               "--realtime-factor", "0.5", "--duration", "120"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=ENV, cwd=tmp_path)
    try:
        assert wait_for_port(port), "hil-sim serve did not start"
        out = tmp_path / "live.mcap"
        logger = subprocess.Popen([PY, "-m", "can.logger", "-i", "remote", "-c", f"ws://127.0.0.1:{port}/",
                                   "-f", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        time.sleep(4)
        logger.send_signal(signal.SIGINT)
        _, err = logger.communicate(timeout=30)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    try:
        frames = list(can.LogReader(str(out)))  # the whole file: a truncated one raises McapLogError
    except McapLogError as e:
        pytest.fail(f"{e}; can.logger exit {logger.returncode}, stderr: {err[-2000:]}")
    assert len(frames) > 50, err
    db = cantools.database.load_file(str(protocol.DBC_PATH))
    assert any("MOTOR_COUNTS" in db.decode_message(m.arbitration_id, m.data) for m in frames
               if m.arbitration_id == 0x111)


def test_an_mcap_writer_never_stopped_is_finished_at_exit(tmp_path):
    """python-can's logger stops the bus before the writer: a process that dies of an exception in between
    (never calling stop) still leaves a complete file, every frame readable."""
    out = tmp_path / "x.mcap"
    code = (f"import can\nw = can.Logger({str(out)!r})\n"
            "for k in range(5000):\n"
            "    w(can.Message(timestamp=k * 1e-3, arbitration_id=0x111, is_extended_id=False, data=bytes([k % 256] * 8)))\n"
            "raise RuntimeError('the bus would not shut down')\n")
    p = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=60, env=ENV)
    assert p.returncode == 1 and "the bus would not shut down" in p.stderr
    frames = list(can.LogReader(str(out)))  # a file without its footer would raise McapLogError here
    assert [m.data[0] for m in frames] == [k % 256 for k in range(5000)]


def test_offline_rerun_of_a_hil_sim_log_is_bit_identical(run_logs, tmp_path):
    d, doc = run_logs
    out = tmp_path / "rerun.mcap"
    p = jctl("replay", str(d / "run.mcap"), "--offline", "--json", "--out", str(out))
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    for key in ("frames_read", "frames_used", "frames_ignored", "ticks", "identical", "first_difference",
                "detections", "log_detections"):
        assert key in rep
    assert rep["identical"] is True and rep["first_difference"] is None
    assert rep["frames_read"] == doc["frames"] and rep["ticks"] == doc["ticks"] and rep["frames_ignored"] == 0
    assert rep["detections"] == rep["log_detections"] and any(x["kind"] == "collision" for x in rep["detections"])
    assert len(list(can.LogReader(str(out)))) == doc["frames"]  # the re-run, recorded
    # the BLF of the same run, with the scenario named, gives the same verdict
    p = jctl("replay", str(d / "run.blf"), "--offline", "--scenario", "sea_impact", "--set", "duration_s=1.5")
    assert p.returncode == 0 and "outputs identical" in p.stdout


def test_offline_rerun_with_a_changed_threshold_reports_the_first_difference_and_the_changed_events(run_logs):
    d, _ = run_logs
    p = jctl("replay", str(d / "run.mcap"), "--offline", "--set", "collision_nominal_Nm_j1=40",
             "--set", "collision_accel_Nm_j1=40")
    assert p.returncode == 1
    assert "first difference at t = " in p.stdout and "JOINT_CMD_1" in p.stdout
    assert "in the log: collision at t = " in p.stdout and "the re-run: none" in p.stdout
    p = jctl("replay", str(d / "run.mcap"), "--offline", "--json", "--set", "collision_nominal_Nm_j1=2",
             "--set", "contact_nominal_Nm_j1=1")
    rep = json.loads(p.stdout)
    assert rep["identical"] is False and rep["first_difference"]["arbitration_id"] in (0x101, 0x301, 0x300)
    assert rep["detections"][0]["t_s"] < rep["log_detections"][0]["t_s"]  # lower thresholds: detected earlier


def test_foreign_traffic_is_ignored_and_counted(run_logs, tmp_path):
    d, doc = run_logs
    frames = list(can.LogReader(str(d / "run.blf")))
    foreign = [
        can.Message(timestamp=0.5, arbitration_id=0x18FEF100, is_extended_id=True, data=b"\x01\x02"),  # J1939
        can.Message(timestamp=0.6, is_error_frame=True),
        can.Message(timestamp=0.7, arbitration_id=0x111, is_remote_frame=True, is_extended_id=False),
        can.Message(timestamp=0.8, arbitration_id=0x7E0, data=b"\x02\x01\x00", is_extended_id=False),  # OBD
    ]
    mixed = sorted(frames + foreign, key=lambda m: m.timestamp)
    with can.Logger(str(tmp_path / "mixed.asc")) as w:
        for m in mixed:
            w.on_message_received(m)
    p = jctl("replay", str(tmp_path / "mixed.asc"), "--offline", "--json", "--scenario", "sea_impact",
             "--set", "duration_s=1.5")
    rep = json.loads(p.stdout)
    assert p.returncode == 0 and rep["identical"] is True, p.stderr
    assert rep["frames_ignored"] == len(foreign) and rep["frames_read"] == len(mixed)
    # a log of foreign traffic only: read and counted, but nothing to compare is not "identical"
    with can.Logger(str(tmp_path / "foreign.asc")) as w:
        for m in foreign:
            w.on_message_received(m)
    p = jctl("replay", str(tmp_path / "foreign.asc"), "--offline", "--json")
    rep = json.loads(p.stdout)
    assert p.returncode == 4 and rep["identical"] is None and rep["frames_ignored"] == len(foreign)
    assert "no SYNC frame" in p.stderr
    p = jctl("replay", str(tmp_path / "foreign.asc"), "--offline")
    assert p.returncode == 4 and (p.stdout + p.stderr).count("no SYNC frame") == 1  # said once, with the file
    assert "foreign.asc" in p.stderr and "Traceback" not in p.stderr


def test_damaged_unknown_and_missing_logs_get_a_clear_error_and_keep_what_was_read(run_logs, tmp_path):
    d, doc = run_logs
    data = (d / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    p = jctl("replay", str(cut), "--offline", "--json")
    assert p.returncode == 4 and "Traceback" not in p.stderr
    assert str(cut) in p.stderr and "byte" in p.stderr
    rep = json.loads(p.stdout)
    assert 0 < rep["frames_read"] < doc["frames"] and "error" in rep
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    p = jctl("replay", str(junk), "--offline")
    assert p.returncode == 4 and "not an MCAP file" in p.stderr
    p = jctl("replay", str(tmp_path / "x.xyz"))
    assert p.returncode == 4 and "no such file" in p.stderr
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    p = jctl("replay", str(tmp_path / "x.xyz"))
    assert p.returncode == 4 and "unknown log format '.xyz'" in p.stderr and ".mcap" in p.stderr
    blf = (d / "run.blf").read_bytes()
    (tmp_path / "cut.blf").write_bytes(blf[: len(blf) // 2] + b"\x00garbage\xff" * 10)
    got = read_log(tmp_path / "cut.blf")
    assert 0 < len(got.frames) < doc["frames"]


def _rerun_report(frames, name: str, seconds: float) -> dict:
    sc = scenario.load(name, {"duration_s": str(seconds)})
    deadline = None
    if sc.bus.model == "timed":
        deadline = Firmware(firmware_config(sc)).pv["sensor_deadline_us"] * 1e-6
    return rerun(frames, lambda: Firmware(firmware_config(sc)), None, None, deadline)


@pytest.mark.parametrize("name, seconds", [("sea_impact", 1.5), ("hand_impact", 0.3)])  # ideal bus, timed bus
def test_a_log_cut_short_in_its_last_tick_is_compared_as_far_as_it_goes(run_logs, tmp_path, name, seconds):
    if name == "sea_impact":
        frames = list(can.LogReader(str(run_logs[0] / "run.mcap")))
    else:
        p = subprocess.run([PY, "-m", "hil_sim.cli", "run", name, "--duration", str(seconds), "--out",
                            str(tmp_path / "t.mcap")], capture_output=True, text=True, timeout=300, env=ENV)
        assert p.returncode == 0, p.stderr
        frames = list(can.LogReader(str(tmp_path / "t.mcap")))
    sync_id = protocol.codec("SYNC").frame_id
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == sync_id]
    assert _rerun_report(frames, name, seconds)["identical"] is True
    # GIVEN the log cut off one frame after its last SYNC (a capture stopped in the middle of a tick)
    cut = frames[: syncs[-1] + 2]
    assert len(cut) < len(frames)
    # THEN what it has is compared and matches; the frames it lacks are no difference
    rep = _rerun_report(cut, name, seconds)
    assert rep["identical"] is True and rep["ticks"] == len(syncs), rep["first_difference"]
    # BUT a controller frame missing from a tick in the middle is one
    mid = syncs[len(syncs) // 2]
    gone = next(i for i in range(mid + 1, len(frames))
                if classify(frames[i]) == "controller" and frames[i].arbitration_id != sync_id)
    rep = _rerun_report(frames[:gone] + frames[gone + 1:], name, seconds)
    assert rep["identical"] is False and abs(rep["first_difference"]["t_s"] - frames[gone].timestamp) < 1e-3
    # AND a wrong frame in the last tick still is one
    last = next(i for i in range(syncs[-1] + 1, len(frames))
                if classify(frames[i]) == "controller" and frames[i].arbitration_id != sync_id)
    bad = frames[last]
    changed = can.Message(timestamp=bad.timestamp, arbitration_id=bad.arbitration_id, is_extended_id=False,
                          is_fd=bad.is_fd, bitrate_switch=bad.bitrate_switch,
                          data=bytes([bad.data[0] ^ 0xFF]) + bytes(bad.data[1:]))
    rep = _rerun_report(frames[:last] + [changed] + frames[last + 1:], name, seconds)
    assert rep["identical"] is False and rep["first_difference"]["arbitration_id"] == bad.arbitration_id


def test_a_cut_off_or_unfinished_blf_says_so_with_what_its_header_promised(run_logs, tmp_path):
    d, doc = run_logs
    blf = (d / "run.blf").read_bytes()
    # GIVEN the BLF cut at two thirds of its bytes (python-can's reader ends there without a word)
    cut = tmp_path / "cut.blf"
    cut.write_bytes(blf[: 2 * len(blf) // 3])
    got = read_log(cut)
    assert 0 < len(got.frames) < doc["frames"]
    assert got.error and f"cut off: {2 * len(blf) // 3} of {len(blf)} bytes, {len(got.frames)} of " \
                         f"{doc['frames']} frames" in got.error
    p = jctl("replay", str(cut), "--offline", "--json", "--scenario", "sea_impact", "--set", "duration_s=1.5")
    assert p.stdout, (p.returncode, p.stderr)  # once seen empty under load: say what the process said instead
    rep = json.loads(p.stdout)
    assert p.returncode == 4 and "cut off" in p.stderr and "Traceback" not in p.stderr
    assert rep["identical"] is True and rep["frames_read"] == len(got.frames)  # what it has still re-runs
    # GIVEN a BLF whose writer never closed it (killed): containers on disk, the header still a placeholder
    frames = list(can.LogReader(str(d / "run.blf")))
    w = can.BLFWriter(str(tmp_path / "open.blf"))
    for m in frames[:500]:
        w.on_message_received(m)
    w._flush()  # what its buffer would have written when full
    w.file.flush()
    got = read_log(tmp_path / "open.blf")
    assert len(got.frames) == 500
    assert got.error and "never completed" in got.error and "500 frames read" in got.error
    w.stop()
    assert read_log(tmp_path / "open.blf").error is None  # closed: complete, nothing to say


@pytest.mark.parametrize("suffix", [".log", ".asc", ".trc", ".csv"])
def test_a_text_log_cut_off_in_its_last_line_loses_that_line_not_its_meaning(run_logs, tmp_path, suffix):
    # GIVEN the run converted to a text format by python-can, then cut off in the middle of a frame's line
    d, doc = run_logs
    frames = list(can.LogReader(str(d / "run.blf")))
    full = tmp_path / f"full{suffix}"
    with can.Logger(str(full)) as w:
        for m in frames:
            w.on_message_received(m)
    text = full.read_bytes()
    assert text.endswith(b"\n") and read_log(full).error is None  # complete: nothing to say
    start = text.find(b"\n", len(text) // 2) + 1  # a line in the middle...
    end = text.find(b"\n", start)
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(text[: end - 3])  # ...cut off before its last data digits
    got = read_log(cut)
    # THEN the cut line is reported and not read as a frame with fewer data bytes
    assert got.error and "the last line has no newline, so it may be cut off" in got.error, got.error
    assert 0 < len(got.frames) < doc["frames"]
    ref = frames[: len(got.frames)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got.frames] == [(m.arbitration_id, bytes(m.data)) for m in ref]
    p = jctl("replay", str(cut), "--offline", "--json", "--scenario", "sea_impact", "--set", "duration_s=1.5")
    assert p.returncode == 4 and json.loads(p.stdout)["identical"] is True and "may be cut off" in p.stderr
    # BUT a complete log whose closing line (not a frame) merely lacks its newline is no damage
    if suffix == ".asc":
        assert text.rstrip().endswith(b"End TriggerBlock")
        closed = tmp_path / f"closed{suffix}"
        closed.write_bytes(text.rstrip(b"\r\n"))
        got = read_log(closed)
        assert got.error is None and len(got.frames) == doc["frames"]


def test_a_frame_record_with_fewer_data_bytes_than_its_dlc_is_dropped_and_reported(tmp_path):
    # GIVEN a TRC log (python-can's writer) in which one line lost a data byte but kept its DLC of 4
    frames = [can.Message(timestamp=0.001 * i, arbitration_id=0x101, is_extended_id=False, data=bytes([i, 1, 2, 3]))
              for i in range(5)]
    log = tmp_path / "x.trc"
    with can.Logger(str(log)) as w:
        for m in frames:
            w.on_message_received(m)
    lines = log.read_text().splitlines(keepends=True)
    k = next(i for i, line in enumerate(lines) if line.rstrip().endswith("02 01 02 03"))
    lines[k] = lines[k].replace("02 01 02 03", "02 01 02")
    log.write_text("".join(lines))
    got = read_log(log)
    assert [m.data[0] for m in got.frames] == [0, 1, 3, 4]
    assert "1 frame record with fewer data bytes than its DLC dropped (the first: frame 3, log time 0.002000 s, " \
           "ID 0x101, DLC 4, 3 bytes)" in got.error


def test_replay_options_are_checked_and_an_empty_selection_says_what_the_log_holds(run_logs):
    d, doc = run_logs
    blf = str(d / "run.blf")
    p = jctl("replay", blf, "-i", "virtual", "-c", "opt-test", "--speed", "0", "--loop", "0")
    assert p.returncode == 2 and "--speed 0: expected a factor > 0; --loop 0: expected a count >= 1" in p.stderr
    p = jctl("replay", blf, "--ids", "0xZZ")
    assert p.returncode == 2 and "'0xZZ': expected comma-separated hex IDs" in p.stderr
    p = jctl("replay", blf, "-i", "virtual", "-c", "opt-test", "--start", "100")
    assert p.returncode == 2 and f"--start 100.0 selects none of its {doc['frames']} frames (log time 0 to 1.4" \
        in p.stderr
    p = jctl("replay", blf, "--offline", "--ids", "7FF")
    assert p.returncode == 2 and "--ids 7FF selects none" in p.stderr and "IDs 80,101,111" in p.stderr
    assert "Traceback" not in p.stderr
    # the bus options may follow the command, as in python-can's own tools
    p = jctl("replay", blf, "-i", "virtual", "-c", "opt-test", "--fast", "--stop", "0.01", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["frames_selected"] > 0, p.stderr
    p = jctl("replay", blf, "-i", "virtual", "--bogus", "3")
    assert p.returncode == 2 and "unrecognized arguments: --bogus 3" in p.stderr


def _listen(channel: str, count: int, out: list, ready: threading.Event):
    bus = can.Bus(interface="virtual", channel=channel)
    ready.set()
    deadline = time.time() + 60
    while len(out) < count and time.time() < deadline:
        m = bus.recv(0.5)
        if m is not None:
            out.append((time.monotonic(), m))
    bus.shutdown()


def test_timed_playback_follows_the_log_schedule_speed_selection_loops_and_gap_skipping(tmp_path):
    # a log of 200 frames every 5 ms with one 2 s gap in the middle, two channels
    frames = []
    for k in range(200):
        t = k * 0.005 + (2.0 if k >= 100 else 0.0)
        frames.append(can.Message(timestamp=t, arbitration_id=0x100 + (k % 4), data=bytes([k % 256]),
                                  is_extended_id=False, channel="1" if k % 2 else "0"))
    log = tmp_path / "t.asc"
    with can.Logger(str(log)) as w:
        for m in frames:
            w.on_message_received(m)
    offsets = schedule(list(can.LogReader(str(log))), speed=2.0, skip_gaps_s=0.1)
    assert offsets[99] == pytest.approx(99 * 0.005 / 2, abs=1e-6)
    assert offsets[100] - offsets[99] == pytest.approx(0.1 / 2, abs=1e-6)  # the 2 s gap shortened to 0.1 s

    def play(*extra, expect):
        channel = f"replay-{time.monotonic_ns()}"
        got, ready = [], threading.Event()
        th = threading.Thread(target=_listen, args=(channel, expect, got, ready), daemon=True)
        th.start()
        ready.wait(5)
        t0 = time.monotonic()
        rc = jointctl_main(["-i", "virtual", "-c", channel, "replay", str(log), *extra])
        th.join(30)
        return rc, got, time.monotonic() - t0

    switch = sys.getswitchinterval()
    rc, got, wall = play("--skip-gaps", "0.1", "--speed", "2", expect=200)
    assert rc == 0 and len(got) == 200
    assert sys.getswitchinterval() == switch  # the shorter GIL switch interval lasts only while it plays
    assert [m.data[0] for _, m in got] == [k % 256 for k in range(200)]  # in order, nothing lost
    assert 0.5 < wall < 2.0  # about (1.0 + 0.1) / 2 s, not the 3 s of the log
    rc, got, _ = play("--fast", "--ids", "100,101", "--channel", "1", expect=50)
    assert rc == 0 and {m.arbitration_id for _, m in got} == {0x101} and len(got) == 50
    # after the gap the frames sit at 2.5 s + k * 5 ms; a window between frame times: k = 101..119
    rc, got, _ = play("--fast", "--start", "2.5025", "--stop", "2.5975", "--loop", "2", expect=38)
    assert rc == 0 and len(got) == 2 * 19


# ---- logs as real buses and other tools write them

@pytest.fixture(scope="module")
def raw_logs(tmp_path_factory):
    """hand_impact (timed CAN FD bus) and sea_impact (ideal bus) as candump .log files from hil-sim run,
    their clock pinned at 1797363343 s (SOURCE_DATE_EPOCH)."""
    d = tmp_path_factory.mktemp("raw")
    out = {}
    for name, secs in (("hand_impact", "1.0"), ("sea_impact", "1.2")):
        p = subprocess.run([PY, "-m", "hil_sim.cli", "run", name, "--duration", secs, "--out", "", "--json",
                            "--log", str(d / f"{name}.log")], capture_output=True, text=True, timeout=300, cwd=d,
                           env=dict(ENV, SOURCE_DATE_EPOCH="1797363343"))
        assert p.returncode == 0, p.stderr
        out[name] = d / f"{name}.log"
    return out


def _shift(src, dst, offset_s: float, start_line: int = 0) -> None:
    """A candump .log with offset_s added to every timestamp (and its lines from start_line on)."""
    lines = src.read_text().splitlines(keepends=True)[start_line:]
    with open(dst, "w") as f:
        for line in lines:
            ts, rest = line.split(" ", 1)
            f.write(f"({float(ts.strip('()')) + offset_s:.6f}) {rest}")


@pytest.mark.parametrize("name", ["hand_impact", "sea_impact"])
def test_a_log_at_any_epoch_reruns_identical_on_the_timed_and_the_ideal_bus(raw_logs, tmp_path, name):
    """GIVEN a run's raw log (wall-clock stamps from 1797363343 s), the same log moved to run time 0 and to
    an epoch with a fraction of a tick WHEN each is re-run offline THEN each is identical, and the report
    finds the log time of tick 0 to the microsecond and gives the detections in run time."""
    src = raw_logs[name]
    assert src.read_text().startswith("(1797363343.0000")  # tick 0 at the pinned wall clock
    cases = {"as written": (src, 1797363343.0)}
    for label, offset in (("run time", -1797363343.0), ("odd epoch", 14.1234567 + 0.0005)):
        dst = tmp_path / f"{label.replace(' ', '_')}.log"
        _shift(src, dst, offset)
        cases[label] = (dst, round(1797363343.0 + offset, 6))
    dets = []
    for label, (path, origin) in cases.items():
        p = jctl("replay", str(path), "--offline", "--json", *(["--scenario", name] if name != "hand_impact" else []))
        rep = json.loads(p.stdout)
        assert p.returncode == 0 and rep["identical"] is True, (label, p.stderr, rep["first_difference"])
        assert rep["frames_ignored"] == 0 and rep["ticks"] > 900, label
        assert abs(rep["log_time_of_tick_0_s"] - origin) < 0.6e-6, (label, rep["log_time_of_tick_0_s"], origin)
        dets.append(rep["detections"])
    assert dets[0] == dets[1] == dets[2]
    if name == "sea_impact":
        assert dets[0] and all(0.5 < d["t_s"] < 1.2 for d in dets[0])  # run time, not epochs


def _can_utils(tool: str) -> str:
    import shutil
    path = shutil.which(tool)
    assert path, f"{tool} not found: the tests need can-utils (apt-get install can-utils; .ci/run installs it)"
    return path


def test_a_whole_second_that_asc2log_wrote_uncarried_is_read_as_that_second_and_the_rerun_is_identical(
        raw_logs, tmp_path):
    """can-utils' asc2log, on an ASC whose date it cannot read, stamps frames from the current time and
    carries a microsecond sum into the seconds only above 1000000: a frame at a whole second gets
    "(S.1000000)", which read as a float lies 0.9 s early, before the SYNC of its tick (the round-trip test
    below failed so whenever the current time put a frame there: the re-run missed that sensor frame and
    differed at the next command). GIVEN hand_impact's raw log moved so that a sensor frame falls on a whole
    second, that frame's time written as asc2log writes it WHEN jointctl replays it offline THEN the time is
    read as the whole second, stderr and the report say so, and the re-run is identical."""
    lines = raw_logs["hand_impact"].read_text().splitlines(keepends=True)
    k = next(i for i, line in enumerate(lines) if i > 1000 and " 116##" in line)
    us = [int(line.split(" ", 1)[0].strip("()").replace(".", "")) for line in lines]
    shift = (1_798_077_908_000_000 - us[k])  # frame k lands on 1798077908.000000
    with open(tmp_path / "carry.log", "w") as f:
        for i, (t, line) in enumerate(zip(us, lines)):
            sec, usec = divmod(t + shift, 1_000_000)
            stamp = f"({sec - 1}.1000000)" if i == k else f"({sec}.{usec:06d})"
            assert i != k or usec == 0
            f.write(stamp + " " + line.split(" ", 1)[1])
    assert "(1798077907.1000000) " in (tmp_path / "carry.log").read_text()
    p = jctl("replay", str(tmp_path / "carry.log"), "--offline", "--json")
    rep = json.loads(p.stdout)
    assert p.returncode == 0 and rep["identical"] is True and rep["frames_ignored"] == 0, rep.get("first_difference")
    note = ("1 time with 1000000 microseconds read as the next whole second (the first: (1798077907.1000000) as "
            "(1798077908.000000); can-utils' asc2log writes a whole second so)")
    assert note in rep["log_note"] and note in p.stderr
    # and python-can, which reads the time as written, puts that frame 0.9 s early: what the re-run had missed
    frames = list(can.LogReader(str(tmp_path / "carry.log")))
    assert abs(frames[k].timestamp - 1798077907.1) < 1e-6 and frames[k].timestamp < frames[k - 1].timestamp


def test_can_utils_convert_a_hil_sim_log_and_its_round_trip_reruns_identical(raw_logs, tmp_path):
    """GIVEN hand_impact's raw .log WHEN can-utils' log2asc converts it THEN the ASC has one date header and
    its frames start at 0 s with the log's gaps; and asc2log's log of that ASC re-runs identical."""
    src = raw_logs["hand_impact"]
    asc, back = tmp_path / "x.asc", tmp_path / "back.log"
    p = subprocess.run([_can_utils("log2asc"), "-I", str(src), "-O", str(asc), "vcan0"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    text = asc.read_text().splitlines()
    assert sum(line.startswith("date ") for line in text) == 1
    stamps = [float(line.split()[0]) for line in text if line[:1] == " " and "Rx" in line]
    first = [float(ts.strip("()")) for ts in (line.split(" ", 1)[0] for line in src.read_text().splitlines()[:50])]
    assert len(stamps) == len(src.read_text().splitlines())
    assert all(abs(s - (f - first[0])) < 1.5e-6 for s, f in zip(stamps, first))  # the log's own gaps from 0
    p = subprocess.run([_can_utils("asc2log"), "-I", str(asc), "-O", str(back)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    p = jctl("replay", str(back), "--offline", "--json")
    rep = json.loads(p.stdout)
    # the report's first difference in the message, whole: this failed in full runs until asc2log's
    # uncarried whole second was read right (asc2log stamps from the current time: the test above)
    assert p.returncode == 0 and rep["identical"] is True and rep["frames_ignored"] == 0, \
        f"rc {p.returncode}, ignored {rep['frames_ignored']}, origin {rep.get('log_time_of_tick_0_s')!r}, " \
        f"first difference {json.dumps(rep.get('first_difference'))}; {p.stderr}"


def test_an_asc_from_hil_sim_has_one_start_date_in_its_header_and_its_triggerblock(tmp_path):
    """GIVEN hil-sim run --log x.asc with the clock pinned THEN the header's date and Begin Triggerblock's
    are the same instant (python-can alone writes the time the file was opened in one, the first frame's in
    the other), in CANoe's three-digit milliseconds; and python-can reads the frames back."""
    p = subprocess.run([PY, "-m", "hil_sim.cli", "run", "sea_impact", "--duration", "0.2", "--out", "",
                        "--log", str(tmp_path / "x.asc")], capture_output=True, text=True, timeout=300,
                       env=dict(ENV, SOURCE_DATE_EPOCH="1797363343", TZ="UTC"))
    assert p.returncode == 0, p.stderr
    lines = (tmp_path / "x.asc").read_text().splitlines()
    assert lines[0] == "date Tue Dec 15 19:35:43.000 2026"
    assert lines[3] == "Begin Triggerblock Tue Dec 15 19:35:43.000 2026"
    assert len(list(can.LogReader(str(tmp_path / "x.asc")))) > 200


def test_a_capture_that_starts_mid_run_says_what_it_can_compare(raw_logs, tmp_path):
    """GIVEN sea_impact's log cut to start at a SYNC before the enable (t = 0.05 s) and at one after it
    WHEN each is re-run THEN the first starts a fresh core at that tick, compares no bytes (a fresh core lacks
    the logged one's history) but the detections, which match (exit 0), and a changed threshold shows as
    other detections (exit 1); the second says the capture began at tick N with the controller OPERATIONAL
    while a fresh core starts DISABLED, compares nothing (exit 1) and still reports what the fresh core did (no collision: it was never enabled)."""
    src = raw_logs["sea_impact"]
    lines = src.read_text().splitlines()
    syncs = [i for i, line in enumerate(lines) if line.split()[2].startswith("080#")]
    early, late = tmp_path / "early.log", tmp_path / "late.log"
    _shift(src, early, 0.0, syncs[20])
    _shift(src, late, 0.0, syncs[400])
    p = jctl("replay", str(early), "--offline", "--json", "--scenario", "sea_impact")
    rep = json.loads(p.stdout)
    assert p.returncode == 0 and rep["identical"] is None and rep["detections_match"] is True, p.stderr
    assert rep["capture"]["first_tick"] == 20 and rep["capture"]["state"] == "DISABLED"
    assert rep["log_detections"] and [d["kind"] for d in rep["detections"]] == [d["kind"] for d in rep["log_detections"]]
    assert "the capture began at tick 20 with the controller DISABLED: a fresh core started there lacks" in p.stderr
    p = jctl("replay", str(early), "--offline", "--scenario", "sea_impact", "--set", "collision_nominal_Nm_j1=40")
    assert p.returncode == 1 and "detections other than the log's" in p.stdout, p.stdout
    p = jctl("replay", str(late), "--offline", "--scenario", "sea_impact")
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert ("the capture began at tick 400 with the controller OPERATIONAL, while a fresh core starts DISABLED: "
            "its outputs cannot be compared") in p.stderr
    assert "identical" not in p.stdout and "first difference" not in p.stdout
    p = jctl("replay", str(late), "--offline", "--json", "--scenario", "sea_impact")
    rep = json.loads(p.stdout)
    assert rep["identical"] is None and rep["ticks"] == 800 and rep["capture"]["comparable"] is False
    # a fresh core never enabled declares no collision (the log's did); it still reports contacts
    assert not any(d["kind"] == "collision" for d in rep["detections"]) and "detections_match" not in rep
    assert any(d["kind"] == "collision" for d in rep["log_detections"])


PEAK_TRC_V1_0 = """;##########################################################################
;   C:\\\\BUS1.trc
;    Start time: 18.12.2021 14:28:07.062
;    Generated by PEAK-Converter Version 3.0.4.594
;----+-   ---+---  ----+---  +  -+ -- -- ...
     1)     17535  00000100  8  00 00 00 00 00 00 00 00
     2)     17700  00000100  8  00 11 22 33 44 55 66 77
     3)     19295      0000  8  00 00 00 00 00 00 00 00
     4)     48937      0704  1  RTR"""


@pytest.mark.parametrize("ending, frames, complete", [
    ("", 4, True),             # PEAK's converter ends its TRC files so: the RTR line is a whole frame
    ("\n", 4, True),
    ("__CUT_RT", 3, False),    # cut inside "RTR"
])
def test_a_trc_whose_last_line_is_a_whole_frame_without_its_newline_is_read_whole(tmp_path, ending, frames, complete):
    """GIVEN a PEAK TRC 1.0 file whose last line, an RTR frame, has no newline WHEN read THEN all its frames
    are read, as python-can's LogReader reads them, with no damage reported; the same line cut inside its
    RTR token is reported as possibly cut off and not read."""
    text = PEAK_TRC_V1_0 + ending if not ending.startswith("__CUT") else PEAK_TRC_V1_0[:-1]
    path = tmp_path / "peak.trc"
    path.write_text(text)
    got = read_log(path)
    assert len(got.frames) == frames and (got.error is None) == complete, got.error
    if complete:
        assert len(list(can.LogReader(str(path)))) == frames
        assert got.frames[-1].is_remote_frame and got.frames[-1].arbitration_id == 0x704
        assert bytes(got.frames[1].data) == bytes.fromhex("0011223344556677")
    else:
        assert "may be cut off" in got.error


@pytest.mark.parametrize("last, complete", [("123#DEADBEEF", True), ("123#DEADBEE", False), ("123#R", True),
                                            ("1A0##1DEAD", True), ("1A0##1DEA", False)])
def test_a_candump_log_whose_last_line_lacks_its_newline(tmp_path, last, complete):
    """The last line of a candump .log without its newline: whole frames are read, a cut one is reported."""
    path = tmp_path / "x.log"
    path.write_text(f"(1797363343.000000) can0 080#0000\n(1797363343.001000) can0 {last}")
    got = read_log(path)
    assert (got.error is None) == complete and len(got.frames) == (2 if complete else 1), got.error


def test_a_timed_replay_shows_its_progress_and_ends_with_a_readable_summary(tmp_path):
    """GIVEN a 2.2 s log WHEN replayed onto a virtual bus with stderr on a pipe THEN a progress line comes
    about once a second (time, frames sent of all, timing error so far) and stdout ends with one sentence
    (no dict repr); with no bus to open, the hint says how to start one or name one (exit 3)."""
    log = tmp_path / "t.log"
    with can.Logger(str(log)) as w:
        for k in range(221):
            w.on_message_received(can.Message(timestamp=1797363343 + k * 0.01, arbitration_id=0x123, data=[k % 256]))
    p = jctl("-i", "virtual", "-c", "progress-test", "replay", str(log))
    assert p.returncode == 0, p.stderr
    progress = [line for line in p.stderr.splitlines() if line.startswith("jointctl replay: ")]
    assert 2 <= len(progress) <= 4, p.stderr
    assert all(" of 221 frames sent, timing error so far max " in line for line in progress)
    assert progress[-1].split()[4:8] == ["221", "of", "221", "frames"]  # the final line: all sent
    assert p.stdout.startswith("sent 221 frames of 221 selected (221 in the log) at x1, 0 send errors; timing "
                               "error median ") and "{" not in p.stdout
    port = free_port()
    p = jctl("-c", f"ws://127.0.0.1:{port}/", "replay", str(log))
    assert p.returncode == 3 and "start a simulated controller with: hil-sim serve, or name a bus" in p.stderr
