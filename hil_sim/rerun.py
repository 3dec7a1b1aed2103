"""Offline re-run of a captured log through a fresh firmware core: `hil-sim rerun LOG`, which
`jointctl replay --offline` hands over to (the re-run needs scenarios, which live here).

The log's joint and host frames drive a fresh Firmware tick by tick, each tick opened by a SYNC frame
of the log; the controller frames the log holds for that tick are what the fresh core must reproduce.

Time. A log keeps its own clock: run time from 0 (hil-sim's MCAP), or wall-clock epochs (candump -l,
asc2log, hil-sim's --log, live captures). The re-run finds the log time of tick 0 from the log's SYNC
frames: SYNC k leaves the controller at k * dt and, when the bus is idle then, arrives one frame time
later (at its end of frame; no time on the ideal bus), so the smallest (arrival - k * dt - frame time) over all SYNCs is the
origin. Every time the re-run reports is run time from there; the origin is reported once.

Captures that begin mid-run (`jointctl record` on a live bus; the first SYNC's tick is not 0). The
re-run starts a fresh core at that SYNC's tick. A core keeps history (estimator and observer states,
E2E counters), so a fresh one's frames are never compared byte for byte with a core that ran before the
capture. If the logged controller was DISABLED then (its first TELEM_STATE), as a fresh core is, the two
cores' detections are compared; otherwise nothing can be, and the report says why and shows what the
fresh core did with the log's inputs.
"""
from __future__ import annotations

import json
import math
import sys

import can

from host_tools.replay import classify
from joint_firmware import protocol

from .canframe import IFS_BITS, frame_time_s

NO_SYNC_NOTE = "no SYNC frame of the protocol in the log: nothing to align a re-run on"
_SENSOR_IDS = frozenset(protocol.joint_frame("JOINT_SENSORS", j).frame_id for j in range(1, protocol.MAX_JOINTS + 1))
_EVENT = protocol.choices("TELEM_EVENT", "EVENT")
_STATE = protocol.choices("TELEM_STATE", "STATE")
_SYNC = protocol.codec("SYNC")
_TELEM_STATE = protocol.codec("TELEM_STATE")
# text logs keep microseconds (candump .log, ASC, TRC, CSV); MCAP and BLF nanoseconds
TEXT_SUFFIXES = (".log", ".asc", ".trc", ".csv")


def resolution_of(path) -> float | None:
    """The time resolution a log's format keeps (None: finer than any bus event)."""
    name = str(path).lower()
    if name.endswith(".gz"):
        name = name[:-3]
    return 1e-6 if name.endswith(TEXT_SUFFIXES) else None


def rerun(frames: list[can.Message], make_firmware, channel: str | None = None, out=None,
          deadline_s: float | None = None, bitrates: tuple[float, float] | None = None,
          resolution_s: float | None = None) -> dict:
    """Drive a fresh firmware with the log's inputs, tick by tick on the log's SYNCs; compare outputs.

    deadline_s: the log comes from a timed bus (hil-sim's bus timing model) whose firmware stepped at
    tick * dt + deadline on what had arrived by then: inputs are assigned to ticks by their receive
    time, sensor frames received before their tick's SYNC are late (as in the loop), and the outputs,
    which the bus delivers in arbitration order, are compared ID by ID in sequence. bitrates (nominal,
    data) give the SYNC's frame time for finding the log's origin (default 1 and 5 Mbit/s).
    resolution_s: the log's time resolution (resolution_of); times are rebased to run time on it.
    The frames' timestamps are rebased to run time in place.
    """
    fw = make_firmware()
    dt = fw.dt
    selected, ignored = _select(frames, channel)
    syncs, bad = _syncs(selected)
    ignored += bad
    report = {"frames_read": len(frames)}
    if not syncs:
        report.update(frames_used=0, frames_ignored=len(frames), ticks=0, identical=None, first_difference=None,
                      detections=[], log_detections=[], note=NO_SYNC_NOTE)
        return report
    timed = deadline_s is not None
    nominal, data = bitrates or (1e6, 5e6)
    origin = log_origin_s(syncs, dt, (lambda m: frame_time_s(m, nominal, data) - IFS_BITS / nominal) if timed else None, resolution_s)
    digits = None if resolution_s is None else max(0, round(-math.log10(resolution_s)))
    for m, _ in selected:
        t = m.timestamp - origin
        m.timestamp = round(t, digits) if digits is not None else t
    first_tick, first_sync = syncs[0]
    t_first = first_sync.timestamp
    before = [(m, k) for m, k in selected if m.timestamp < t_first and m is not first_sync]
    if before:  # they belong to ticks the log does not open: nothing to align them on
        ignored += len(before)
        drop = {id(m) for m, _ in before}
        selected = [(m, k) for m, k in selected if id(m) not in drop]
    capture = _capture(first_tick, selected)
    if timed:
        body, got_all, expected_all = _timed(fw, syncs, selected, out, deadline_s, dt)
    else:
        body, got_all, expected_all = _ideal(fw, syncs, selected, out, dt)
    report.update(body)
    report["frames_ignored"] += ignored
    report["log_time_of_tick_0_s"] = round(origin, digits if digits is not None else 9) + 0.0  # never -0.0
    report["capture"] = capture
    report["detections"] = _detections_from_frames(got_all, dt)
    report["log_detections"] = _detections_from_frames(expected_all, dt)
    if timed:
        report["bus"] = "timed"
    if not capture["comparable"]:
        report["identical"] = None
        report["first_difference"] = None
        report["note"] = capture["note"]
        if capture["state"] == "DISABLED":
            report["detections_match"] = detections_match(report["detections"], report["log_detections"], dt)
    return report


def _syncs(selected) -> tuple[list[tuple[int, can.Message]], int]:
    """The log's SYNCs with their tick, unwrapped from the first (SYNC_TICK counts modulo 2^16)."""
    sync_id = _SYNC.frame_id
    out, bad = [], 0
    for m, _ in selected:
        if m.arbitration_id != sync_id:
            continue
        try:
            tick = _SYNC.decode(m.data)["SYNC_TICK"]
        except protocol.ProtocolError:
            bad += 1
            continue
        base = out[-1][0] + 1 if out else tick
        out.append((base + ((tick - base) & 0xFFFF), m))
    return out, bad


def log_origin_s(syncs, dt: float, frame_time=None, resolution_s: float | None = None) -> float:
    """The log time of tick 0: the smallest (arrival - tick * dt - frame time) over the SYNCs, the one a
    SYNC sent onto an idle bus shows. On a log that kept only resolution_s, each arrival is rounded, so
    the origin is the mean over the SYNCs within that rounding of the smallest, put on the log's grid."""
    res = [m.timestamp - tick * dt - (frame_time(m) if frame_time else 0.0) for tick, m in syncs]
    low = min(res)
    if resolution_s is None:
        return low
    near = [r - low for r in res if r <= low + 1.5 * resolution_s]  # from low: a sum of epochs loses digits
    return round((low + sum(near) / len(near)) / resolution_s) * resolution_s


def _capture(first_tick: int, selected) -> dict:
    """Where the log begins: its first SYNC's tick and its controller's state then (the first TELEM_STATE),
    and whether a fresh core, which starts DISABLED, can be compared with it."""
    state = None
    for m, kind in selected:
        if kind == "controller" and m.arbitration_id == _TELEM_STATE.frame_id:
            try:
                state = _STATE.get(_TELEM_STATE.decode(m.data)["STATE"])
            except protocol.ProtocolError:
                continue
            break
    doc = {"first_tick": first_tick, "state": state, "comparable": first_tick == 0}
    if first_tick == 0:
        return doc
    # a core keeps history (the estimator's and observer's states, the E2E counters): a fresh one started
    # at this tick sends other bytes than the logged one did, even while both are DISABLED
    began = f"the capture began at tick {first_tick}" + (f" with the controller {state}" if state else "")
    if state == "DISABLED":
        doc["note"] = (f"{began}: a fresh core started there lacks the logged core's history (estimator and "
                       f"observer states, E2E counters), so frames are not compared byte for byte; the "
                       f"detections of both are (same kind and joint, within {DETECTION_SLACK_TICKS} ticks)")
    else:
        doc["note"] = (f"{began}, while a fresh core starts DISABLED: its outputs cannot be compared with the "
                       f"log's (the re-run shows what a fresh core does with the log's inputs); compare a "
                       f"capture that starts before the arm is enabled, or an MCAP from hil-sim run")
    return doc


DETECTION_SLACK_TICKS = 2


def detections_match(a: list[dict], b: list[dict], dt: float) -> bool:
    """The same detections (kind, joint, in order), each within DETECTION_SLACK_TICKS of the other."""
    return len(a) == len(b) and all(x["kind"] == y["kind"] and x["joint"] == y["joint"]
                                    and abs(x["t_s"] - y["t_s"]) <= DETECTION_SLACK_TICKS * dt + 1e-9
                                    for x, y in zip(a, b))


def _ideal(fw, syncs, selected, out, dt):
    used = 0
    ticks: list[tuple[int, can.Message, list, list]] = []  # (tick, SYNC, inputs, expected outputs)
    at = {id(m): tick for tick, m in syncs}
    ignored = 0
    for m, kind in selected:
        if m.arbitration_id == _SYNC.frame_id:
            if id(m) in at:
                ticks.append((at[id(m)], m, [], []))
                used += 1
            continue
        if not ticks:
            ignored += 1  # stamped with the first SYNC but before it in the file: no tick is open yet
            continue
        ticks[-1][2 if kind == "input" else 3].append(m)
        used += 1
    first_diff = None
    got_all, expected_all = [], []
    for k, (tick, sync, inputs, expected) in enumerate(ticks):
        expected_all.extend(expected)
        for m in inputs:
            m.timestamp = sync.timestamp
        got = [fw.sync(tick)] + fw.step(inputs, tick)
        got_all.extend(got)
        if out is not None:
            for m in [*got[:1], *inputs, *got[1:]]:
                out.frame(m)
        if first_diff is None:
            exp = [sync] + expected
            for a, b in zip(exp, got):
                if a.arbitration_id != b.arbitration_id or bytes(a.data) != bytes(b.data):
                    first_diff = _diff(a, b)
                    break
            else:
                # the log's last tick may be cut short (a capture stopped, a file cut off): the frames it
                # has are compared, the ones it lacks are not a difference
                cut_short = k == len(ticks) - 1 and len(exp) < len(got)
                if len(exp) != len(got) and not cut_short:
                    longer = exp if len(exp) > len(got) else got
                    extra = longer[min(len(exp), len(got))]  # the first frame only one side has
                    first_diff = {"t_s": round(sync.timestamp, 6), "arbitration_id": extra.arbitration_id,
                                  "expected": bytes(extra.data).hex() if longer is exp else "-",
                                  "got": bytes(extra.data).hex() if longer is got else "-",
                                  "note": f"{len(exp)} frames in the log, {len(got)} from the re-run"}
    body = {"frames_used": used, "frames_ignored": ignored, "ticks": len(ticks), "identical": first_diff is None,
            "first_difference": first_diff}
    return body, got_all, expected_all


def _timed(fw, syncs, selected, out, deadline_s, dt):
    inputs = sorted((m for m, kind in selected if kind == "input"), key=lambda m: m.timestamp)
    expected: dict[int, list[can.Message]] = {}
    for m, kind in selected:
        if kind == "controller" and m.arbitration_id != _SYNC.frame_id:
            expected.setdefault(m.arbitration_id, []).append(m)
    got: dict[int, list[can.Message]] = {}
    got_all: list[can.Message] = []
    i = 0
    for tick, sync in syncs:
        t_step = tick * dt + deadline_s
        rx, late = [], []
        while i < len(inputs) and inputs[i].timestamp <= t_step + 1e-12:
            m = inputs[i]
            i += 1
            (late if m.arbitration_id in _SENSOR_IDS and m.timestamp < sync.timestamp else rx).append(m)
        step = fw.step(rx, tick, late)
        got_all.extend(step)
        if out is not None:
            for m in [fw.sync(tick), *rx, *step]:
                out.frame(m)
        for m in step:
            got.setdefault(m.arbitration_id, []).append(m)
    first_diff = None
    last_tick_s = syncs[-1][0] * dt
    for fid in sorted(set(expected) | set(got)):
        exp, g = expected.get(fid, []), got.get(fid, [])
        for a, b in zip(exp, g):
            if bytes(a.data) != bytes(b.data):
                d = _diff(a, b)
                if first_diff is None or d["t_s"] < first_diff["t_s"]:
                    first_diff = d
                break
        else:
            # frames the re-run made in the log's last tick may be missing from a log cut short there
            if len(exp) < len(g) and g[len(exp)].timestamp >= last_tick_s - 1e-12:
                continue
            if len(exp) != len(g):
                extra = (exp if len(exp) > len(g) else g)[min(len(exp), len(g))]
                d = {"t_s": round(extra.timestamp, 6), "arbitration_id": fid,
                     "note": f"{len(exp)} frames of ID 0x{fid:03X} in the log, {len(g)} from the re-run"}
                if first_diff is None or d["t_s"] < first_diff["t_s"]:
                    first_diff = d
    used = len(syncs) + i + sum(len(v) for v in expected.values())
    body = {"frames_used": used, "frames_ignored": len(inputs) - i, "ticks": len(syncs),
            "identical": first_diff is None, "first_difference": first_diff}
    return body, got_all, [m for v in expected.values() for m in v]


def _detections_from_frames(frames, dt_s: float | None = None) -> list[dict]:
    """Contact/collision events; timed by their TICK field when dt_s is known (a frame on a timed bus
    arrives some time after the tick that sent it), else by the frame's timestamp."""
    out = []
    ev = protocol.codec("TELEM_EVENT")
    for m in frames:
        if m.arbitration_id == ev.frame_id:
            try:
                v = ev.decode(m.data)
            except protocol.ProtocolError:
                continue
            kind = _EVENT.get(v["EVENT"], "")
            if kind in ("CONTACT", "COLLISION"):
                t = v["TICK"] * dt_s if dt_s else m.timestamp
                out.append({"t_s": round(t, 6), "kind": kind.lower(), "joint": v["JOINT"],
                            "isolated_link": v["ISOLATED_LINK"]})
    return out


def _select(frames, channel: str | None) -> tuple[list[tuple[can.Message, str]], int]:
    """The protocol frames of the chosen channel with their kind, and how many others were ignored."""
    out, ignored = [], 0
    for m in frames:
        kind = classify(m)
        if (channel is not None and str(m.channel) != channel) or kind == "foreign":
            ignored += 1
        else:
            out.append((m, kind))
    return out, ignored


def _diff(a: can.Message, b: can.Message) -> dict:
    d = {"t_s": round(a.timestamp, 6), "arbitration_id": a.arbitration_id, "expected": bytes(a.data).hex(),
         "got": bytes(b.data).hex()}
    c = protocol.CODECS_BY_ID.get(a.arbitration_id)
    if c is not None and a.arbitration_id == b.arbitration_id:
        d["frame"] = c.name
        try:
            va, vb = c.decode(a.data), c.decode(b.data)
            d["signals"] = {k: [va[k], vb[k]] for k in va if va[k] != vb[k]}
        except protocol.ProtocolError:
            pass
    return d


def describe_changes(report: dict) -> list[str]:
    """Human lines for detections that differ: 'collision detected at t = 1.2345 s on joint 4; in the log: none'."""
    def key(d):
        return (d["kind"], d["joint"])
    lines = []
    log = report["log_detections"]
    for d in report["detections"]:
        match = [x for x in log if key(x) == key(d) and abs(x["t_s"] - d["t_s"]) < 1e-9]
        if not match:
            near = [x for x in log if x["kind"] == d["kind"]]
            was = (f"{near[0]['kind']} at t = {near[0]['t_s']:.4f} s on joint {near[0]['joint']}" if near else "none")
            lines.append(f"{d['kind']} detected at t = {d['t_s']:.4f} s on joint {d['joint']}; in the log: {was}")
    for x in log:
        if not any(key(x) == key(d) and abs(x["t_s"] - d["t_s"]) < 1e-9 for d in report["detections"]):
            near = [d for d in report["detections"] if d["kind"] == x["kind"]]
            if not near:
                lines.append(f"in the log: {x['kind']} at t = {x['t_s']:.4f} s on joint {x['joint']}; "
                             f"the re-run: none")
    return lines




# ---- `hil-sim rerun` (and `jointctl replay --offline`, which hands over to it)
EXIT_OK, EXIT_DIFFERS, EXIT_USAGE, EXIT_BAD_LOG = 0, 1, 2, 4  # as jointctl's replay


def joints_in_log(frames) -> int | None:
    """The joint count of a log's arm: the highest j of its JOINT_SENSORS_j data frames (None: none in it; a
    remote or error frame with such an ID is no joint's)."""
    ids = {protocol.joint_frame("JOINT_SENSORS", j).frame_id: j for j in range(1, protocol.MAX_JOINTS + 1)}
    seen = {ids[m.arbitration_id] for m in frames
            if not (m.is_extended_id or m.is_remote_frame or m.is_error_frame) and m.arbitration_id in ids}
    return max(seen) if seen else None


def _shipped_joints(scn, name: str) -> int | None:
    try:
        return scn.load(name).robot.n
    except Exception:  # noqa: BLE001 (a shipped scenario that does not load is not offered)
        return None


def _say(text: str) -> None:
    print(f"hil-sim rerun: {text}", file=sys.stderr)


def cmd_rerun(args) -> int:
    from host_tools.mcap_io import read_metadata
    from host_tools.replay import LogError, NothingSelected, select_frames
    from joint_firmware.core import Firmware
    from . import scenario as scn
    from .errors import ConfigError
    from .loop import firmware_config
    from .warmup import ensure
    ensure(preload=False)  # not paced by a clock: each kernel loads at its first call
    try:
        got, frames = select_frames(args.log, args.start, args.stop, args.ids, args.log_channel)
    except NothingSelected as e:
        _say(str(e))
        return EXIT_USAGE
    except LogError as e:
        _say(str(e))
        return EXIT_BAD_LOG
    meta = read_metadata(args.log, "hil_sim.run") if str(args.log).lower().endswith(".mcap") else None
    overrides = json.loads(meta["overrides"]) if meta and "overrides" in meta else {}
    try:
        overrides.update(scn.parse_set(args.set))
        name = args.scenario or (meta or {}).get("scenario") or "hand_impact"
        source = ("--scenario" if args.scenario else
                  ("the log's metadata" if (meta or {}).get("scenario") else "the default"))
        sc = scn.load(name, overrides)
    except ConfigError as e:
        _say(str(e))
        return EXIT_USAGE
    joints = joints_in_log(frames)
    if joints is not None and joints != sc.robot.n:
        same = [n for n in scn.shipped_names() if _shipped_joints(scn, n) == joints]
        _say(f"{args.log}: the log's controller drives {joints} joint{'s' if joints > 1 else ''} (its sensor "
             f"frames' IDs), scenario {sc.name} ({source}) has {sc.robot.n}: name one with --scenario"
             + (f" (shipped with {joints}: {', '.join(same)})" if same else ""))
        return EXIT_USAGE
    _say(f"re-running {args.log} with scenario {sc.name} ({source}; --scenario NAME|FILE for another)")
    if got.note:
        _say(got.note)
    rec = None
    try:
        if args.out:
            from .recorder import McapRecorder
            rec = McapRecorder(args.out, sc.robot.n, sc.firmware_params)
        deadline = None
        if sc.bus.model == "timed":  # the firmware stepped at its sensor deadline on what had arrived
            deadline = Firmware(firmware_config(sc)).pv["sensor_deadline_us"] * 1e-6
        report = rerun(frames, lambda: Firmware(firmware_config(sc)), args.log_channel, rec, deadline,
                       (sc.bus.bitrate, sc.bus.data_bitrate), resolution_of(args.log))
    except OSError as e:
        _say(f"{args.out}: cannot write ({e.strerror or e})")
        return EXIT_BAD_LOG
    finally:
        if rec is not None:
            rec.close()
    report["scenario"] = sc.name
    if got.note:
        report["log_note"] = got.note
    if got.error:
        report["error"] = got.error
    print(to_json(report) if args.json else "\n".join(summary_lines(report)))
    if got.error:
        _say(got.error)
        return EXIT_BAD_LOG
    if "note" in report:
        _say(f"{args.log}: {report['note']}")
    if report["identical"] is None:
        if report["ticks"] == 0:
            return EXIT_BAD_LOG
        return EXIT_OK if report.get("detections_match") else EXIT_DIFFERS
    return EXIT_OK if report["identical"] else EXIT_DIFFERS


def to_json(report: dict) -> str:
    return json.dumps(report, indent=2)


def summary_lines(report: dict) -> list[str]:
    lines = [f"{report['frames_read']} frames read, {report['frames_used']} used, {report['frames_ignored']} "
             f"ignored; {report['ticks']} ticks re-run with scenario {report['scenario']}"]
    if report.get("ticks"):
        origin = report["log_time_of_tick_0_s"]
        if origin != 0:
            lines.append(f"log time {origin:.6f} s is tick 0; the times below are run time (tick x dt)")
    if "detections_match" in report:
        lines.append("detections " + ("the same as" if report["detections_match"] else "other than") + " the log's")
    if report["identical"] is None:
        pass  # no frames compared: why is said once, on stderr with the file's name
    elif report["identical"]:
        lines.append("outputs identical to the log's controller frames")
    else:
        d = report["first_difference"]
        what = d["note"] if "expected" not in d else f"log {d['expected']}, re-run {d['got']}"
        lines.append(f"first difference at t = {d['t_s']:.4f} s, ID 0x{d['arbitration_id']:03X}: {what}"
                     + (f" ({d.get('frame')}: {d.get('signals')})" if d.get("frame") else ""))
    lines += describe_changes(report)
    return lines
