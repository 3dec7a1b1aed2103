"""`jointctl`: host CLI for a running HIL loop or a real controller, on any python-can interface.

Bus options are python-can's (`-i/-c/-b/--fd/--data-bitrate`, `CAN_INTERFACE`,
`CAN_CHANNEL`, `~/.canrc`); with nothing configured it connects to the default
`hil-sim serve` (`remote`, ws://127.0.0.1:54701/).

Exit codes: 0 done; 1 rejected by the firmware (its reason printed); 2 usage error
(also: an argument outside the parameter table's range, refused before sending);
3 no answer (the interface and channel tried, and how to start hil-sim serve).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import can

from joint_firmware import params as P
from joint_firmware import protocol
from joint_firmware.protocol import Status, Strategy

from . import builders
from .client import HostClient, NoAnswer, is_ok, status_text

EXIT_OK, EXIT_REJECTED, EXIT_USAGE, EXIT_NO_ANSWER, EXIT_BAD_LOG, EXIT_BUS_LOST = 0, 1, 2, 3, 4, 5
DEFAULT_REMOTE = "ws://127.0.0.1:54701/"
STATES = protocol.choices("TELEM_STATE", "STATE")
FAULTS = protocol.choices("TELEM_STATE", "FAULT_CODE")
STRATEGIES = protocol.choices("TELEM_STATE", "STRATEGY")


class Usage(Exception):
    pass


class EmptySelection(Usage):
    """--start/--stop/--ids/--channel leave nothing of a log that has frames."""


class Rejected(Exception):
    pass


class BusLost(Exception):
    """The bus went away under a running command (a served bus stopped, a network link dropped)."""


def _bus_errors() -> tuple[type[BaseException], ...]:
    """What python-can's interfaces raise when their bus goes away."""
    errors: list[type[BaseException]] = [can.CanError, OSError]
    try:
        from can_remote.websocket import WebsocketClosed
        errors.append(WebsocketClosed)
    except ImportError:
        pass
    return tuple(errors)


BUS_ERRORS = _bus_errors()


def recv(bus: can.BusABC, timeout: float) -> can.Message | None:
    """bus.recv, with the bus going away raised as BusLost (its cause named)."""
    try:
        return bus.recv(timeout=timeout)
    except BUS_ERRORS as e:
        raise BusLost(f"{type(e).__name__}: {e}") from None


def shutdown(bus: can.BusABC) -> None:
    """bus.shutdown that a bus already gone cannot turn into a traceback (now or at interpreter exit)."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 (a remote whose socket is gone raises from its close)
        bus._is_shutdown = True  # python-can's flag: its __del__ would try (and print) again


def bus_config(args) -> dict:
    given = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate),
                               ("data_bitrate", args.data_bitrate)) if v is not None}
    if args.fd:
        given["fd"] = True
    try:
        cfg = can.util.load_config(config=given)  # CAN_INTERFACE, CAN_CHANNEL, ~/.canrc fill the rest
    except can.exceptions.CanInterfaceNotImplementedError:
        if "interface" in given:  # typed by the user: a typo must not quietly become the remote default
            names = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
            raise Usage(f"-i {given['interface']}: not a python-can interface here (allowed: {names})") from None
        cfg = dict(given, interface="remote")
        cfg.setdefault("channel", DEFAULT_REMOTE)
    if cfg.get("interface") == "remote" and not cfg.get("channel"):
        cfg["channel"] = DEFAULT_REMOTE
    return cfg


NO_BUS_HINT = ("  start a simulated controller with: hil-sim serve, or name a bus: -i INTERFACE -c CHANNEL "
               "(socketcan can0, virtual, remote ws://HOST:PORT/)")


def open_bus(cfg: dict) -> can.BusABC:
    try:
        return can.Bus(**cfg)
    except Exception as e:  # python-can raises per-interface errors (OSError, CanInitializationError, ...)
        raise NoAnswer(f"cannot open {cfg.get('interface')} channel {cfg.get('channel')}: {e}") from None


def _reason(resp: dict, what: str) -> str:
    st = resp["STATUS"]
    text = f"{what}: {status_text(st)}"
    if st == Status.NOT_ALLOWED:
        detail = resp.get("DETAIL", resp.get("VALUE"))
        state = STATES.get(int(detail), str(detail)) if detail is not None else "?"
        text += f" in state {state}"
    elif st == Status.BAD_ARGUMENT:
        bound = "minimum" if resp.get("DETAIL") == 1 else "maximum" if resp.get("DETAIL") == 2 else "bound"
        text += f" (the firmware's {bound}: {resp['VALUE']:g})"
    elif st == Status.BUSY:
        text += " (a reaction or a motion is in progress)"
    elif st == Status.READ_ONLY:
        text += f" (no write changes it; its value: {resp['VALUE']:g})"
    elif st == Status.NO_SUCH_JOINT:
        n = int(resp["VALUE"])
        text += f" (a parameter of a joint this controller lacks: it drives {n} joint{'s' if n != 1 else ''})"
    return text


def _command(client: HostClient, build, what: str) -> dict:
    resp = client.request(build)
    if not is_ok(resp):
        raise Rejected(_reason(resp, what))
    return resp


def _param(client: HostClient, name: str) -> dict:
    p = P.lookup(name)
    out = {"name": p.name, "index": f"0x{p.index:04X}", "unit": p.unit, "min": p.minimum, "max": p.maximum,
           "write": p.write.value}
    resp = client.request(lambda s: builders.param_read(s, p.name), is_param=True)
    if resp["STATUS"] != Status.OK:
        raise Rejected(_reason(resp, f"param get {p.name}"))
    out["value"] = resp["VALUE"]
    return out


def cmd_status(client: HostClient, args) -> dict:
    resp = _command(client, builders.get_state, "status")
    tel = client.gather_telemetry(seconds=max(1.0, client.timeout * 2))
    st = tel.state or {}
    n = len(tel.joints)
    phase = "accel" if st.get("PHASE_ACCEL") else "nominal"
    joints = []
    for j in range(1, n + 1):
        v = tel.joints[j]
        contact = _param(client, f"contact_{phase}_Nm_j{j}")["value"]
        collision = _param(client, f"collision_{phase}_Nm_j{j}")["value"]
        joints.append({"joint": j, "q_rad": v["Q"], "dq_rad_s": v["DQ"], "tau_J_Nm": v["TAU_J"],
                       "residual_Nm": v["RESIDUAL"], "contact_threshold_Nm": contact,
                       "collision_threshold_Nm": collision,
                       # what the firmware declared (TELEM_STATE's masks, held until acknowledged), which a
                       # residual back below its threshold after the reaction does not undo
                       "detected": "collision" if st.get("COLLISION_MASK", 0) >> (j - 1) & 1 else
                       "contact" if st.get("CONTACT_MASK", 0) >> (j - 1) & 1 else None,
                       "level": "collision" if abs(v["RESIDUAL"]) > collision else
                       "contact" if abs(v["RESIDUAL"]) > contact else "free"})
    state = STATES.get(int(resp["VALUE"]), str(resp["VALUE"]))
    c = tel.contact
    ident = None if not c or "FORCE_X" not in c else {
        "link": c["LINK"], "candidate_links": [k + 1 for k in range(7) if c["CANDIDATES"] >> k & 1],
        "point_m": [c["POINT_X"], c["POINT_Y"], c["POINT_Z"]], "force_N": [c["FORCE_X"], c["FORCE_Y"], c["FORCE_Z"]],
        "force_norm_N": math.sqrt(c["FORCE_X"] ** 2 + c["FORCE_Y"] ** 2 + c["FORCE_Z"] ** 2), "misfit_Nm": c["MISFIT"]}
    return {"state": state, "identified_contact": ident, "fault": FAULTS.get(st.get("FAULT_CODE", 0), "?"), "fault_joint": st.get("FAULT_JOINT", 0),
            "collision_joint": st.get("COLLISION_JOINT", 0), "collision_mask": st.get("COLLISION_MASK", 0),
            "contact_mask": st.get("CONTACT_MASK", 0), "isolated_link": st.get("ISOLATED_LINK", 0),
            "strategy": STRATEGIES.get(st.get("STRATEGY", 0), "?"), "phase": phase, "joints": joints}


def _kv(doc: dict) -> str:
    """key=value pairs for the terminal; floats to 6 significant digits (--json keeps them whole)."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.6g}"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return str(v)
    return " ".join(f"{k}={fmt(v)}" for k, v in doc.items())


def print_status(doc: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    con = Console()
    head = f"state [bold]{doc['state']}[/bold], fault {doc['fault']}"
    if doc["fault_joint"]:
        head += f" (joint {doc['fault_joint']})"
    if doc["collision_joint"]:
        head += f", [red]collision on joint {doc['collision_joint']}[/red] (isolated link >= {doc['isolated_link']})"
    con.print(head + f", strategy {doc['strategy']}, thresholds: {doc['phase']}")
    c = doc.get("identified_contact")
    if c:
        p, f = c["point_m"], c["force_N"]
        con.print(f"identified contact: link {c['link']} (candidates {', '.join(map(str, c['candidate_links'])) or 'none'}), "
                  f"point [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}] m in its frame, force {c['force_norm_N']:.1f} N "
                  f"[{f[0]:.1f}, {f[1]:.1f}, {f[2]:.1f}] (base frame), fit {c['misfit_Nm']:.2f} Nm")
    t = Table()
    for col in ("joint", "q (deg)", "tau_J (Nm)", "residual (Nm)", "contact / collision (Nm)", "detected", "now"):
        t.add_column(col)
    for j in doc["joints"]:
        t.add_row(str(j["joint"]), f"{math.degrees(j['q_rad']):8.2f}", f"{j['tau_J_Nm']:8.2f}",
                  f"{j['residual_Nm']:8.2f}", f"{j['contact_threshold_Nm']:g} / {j['collision_threshold_Nm']:g}",
                  {"collision": "[red]COLLISION[/red]", "contact": "[yellow]contact[/yellow]"}.get(j["detected"], ""),
                  {"collision": "above collision", "contact": "above contact"}.get(j["level"], ""))
    con.print(t)


def _joint_count(client: HostClient) -> int:
    """The controller's joint count, in one request: the last joint's parameter answers NO_SUCH_JOINT with it."""
    resp = client.request(lambda s: builders.param_read(s, f"collision_nominal_Nm_j{protocol.MAX_JOINTS}"),
                          is_param=True)
    return int(resp["VALUE"]) if resp["STATUS"] == Status.NO_SUCH_JOINT else protocol.MAX_JOINTS


def cmd_move(client: HostClient, args) -> dict:
    n = _joint_count(client)
    unit = "deg" if args.deg else "rad"
    if args.joint is not None:
        if not 1 <= args.joint <= n:
            raise Usage(f"--joint {args.joint}: this controller drives joints 1 to {n}")
        if len(args.targets) != 1:
            raise Usage(f"--joint {args.joint} takes one target, got {len(args.targets)}")
    elif len(args.targets) != n:
        raise Usage(f"{len(args.targets)} target{'s' if len(args.targets) != 1 else ''} for a controller of {n} "
                    f"joint{'s' if n != 1 else ''}: give one per joint (in {unit}), or one with --joint J")
    joints = [args.joint] if args.joint is not None else list(range(1, n + 1))
    targets = [math.radians(x) for x in args.targets] if args.deg else list(args.targets)
    duration = args.duration or 0.0
    if args.speed is not None:
        if args.speed <= 0:
            raise Usage("--speed must be > 0 (rad/s, or deg/s with --deg)")
        tel = client.gather_telemetry(seconds=1.0)
        if len(tel.joints) < len(targets):
            raise NoAnswer("no joint telemetry to measure the distance for --speed")
        speed = math.radians(args.speed) if args.deg else args.speed
        dist = max(abs(q - tel.joints[j]["Q"]) for j, q in zip(joints, targets))
        duration = dist / speed
    period = None if args.no_wait else _heartbeat_period_s(client)
    if period is None:
        return _move(client, args, joints, targets, duration, unit)
    # supervised from here: if this process dies, the arm stops (heartbeat_timeout_ms); whatever ends the
    # command (a refused target, the move's end, Ctrl-C), it says goodbye
    _command(client, builders.heartbeat, "move: heartbeat")
    try:
        doc = _move(client, args, joints, targets, duration, unit)
        doc["supervised"] = True
        _supervise(client, doc["duration_s"], period)
        return doc
    finally:
        client.request(lambda s: builders.heartbeat(s, goodbye=True))


def _move(client: HostClient, args, joints: list[int], targets: list[float], duration: float, unit: str) -> dict:
    for j, q in zip(joints, targets):
        resp = client.request(lambda s, j=j, q=q: builders.set_target(s, j, q))
        if not is_ok(resp):
            what = f"move: target of joint {j}"
            if resp["STATUS"] == Status.BAD_ARGUMENT and resp.get("DETAIL") in (1, 2):  # a joint limit
                bound = math.degrees(resp["VALUE"]) if args.deg else resp["VALUE"]  # in the unit typed
                side = "minimum" if resp["DETAIL"] == 1 else "maximum"
                raise Rejected(f"{what}: BAD_ARGUMENT (the firmware's {side}: {bound:.6g} {unit})")
            raise Rejected(_reason(resp, what))
    resp = _command(client, lambda s: builders.move(s, duration), "move")
    return {"duration_s": resp["VALUE"], "joints": joints, "targets_rad": targets, "supervised": False}


def _heartbeat_period_s(client: HostClient) -> float | None:
    """How often a supervised command sends HEARTBEAT: a quarter of the controller's timeout, at most
    every 100 ms (None: the controller supervises no host, heartbeat_timeout_ms = 0)."""
    timeout_ms = _param(client, "heartbeat_timeout_ms")["value"]
    return None if timeout_ms <= 0 else min(0.1, timeout_ms * 1e-3 / 4)


def _supervise(client: HostClient, duration_s: float, period_s: float) -> None:
    """Stay with the move until it ends, sending heartbeats (the caller then says goodbye). Ctrl-C stops
    the arm first: the user who started the move aborted it. A process that dies says no goodbye, and the
    controller stops the arm after its heartbeat timeout."""
    end = time.monotonic() + duration_s
    try:
        while time.monotonic() < end:
            time.sleep(max(0.0, min(period_s, end - time.monotonic())))
            _command(client, builders.heartbeat, "move: heartbeat")
    except KeyboardInterrupt:
        _command(client, builders.stop, "stop")
        raise


def cmd_param(client: HostClient, args) -> dict | list:
    if args.param_verb == "list":
        rows = []
        for p in P.TABLE:
            row = {"index": f"0x{p.index:04X}", "name": p.name, "unit": p.unit, "default": p.default,
                   "min": p.minimum, "max": p.maximum, "write": p.write.value, "doc": p.doc}
            if client is not None:  # the controller's own values, for the joints it has
                resp = client.request(lambda s, p=p: builders.param_read(s, p.name), is_param=True)
                if resp["STATUS"] == Status.NO_SUCH_JOINT:
                    continue
                if resp["STATUS"] != Status.OK:
                    raise Rejected(_reason(resp, f"param get {p.name}"))
                row["value"] = resp["VALUE"]
                row["changed"] = resp["VALUE"] != P.lookup(p.name).default
            rows.append(row)
        return rows
    if args.param_verb == "load":
        return _param_load(client, args.values)
    if args.param_verb == "save":
        return _param_save(client, args.file)
    p = _lookup_param(args.name)
    if args.param_verb == "get":
        return _param(client, p.name)
    try:
        value = float(args.value)
    except ValueError:
        raise Usage(f"{args.value!r} is not a number") from None
    reason = _write_refusal(p, value)
    if reason:
        raise Usage(f"refused before sending: {reason}")
    resp = client.request(lambda s: builders.param_write(s, p.name, value), is_param=True)
    if resp["STATUS"] != Status.OK:
        raise Rejected(_reason(resp, f"param set {p.name}") + (
            " (a safety parameter: write it with the arm disabled)" if resp["STATUS"] == Status.NOT_ALLOWED else ""))
    return {"name": p.name, "value": resp["VALUE"]}


def _print_params(rows: list[dict], as_json: bool) -> None:
    """The parameter table; with the controller's values, those that differ from the default marked *."""
    if as_json:
        print(json.dumps(rows, indent=2))
        return
    live = bool(rows) and "value" in rows[0]
    print(f"{'index':<6} {'name':<28} " + (f"{'value':>10}   " if live else "") + f"{'default':>10} {'unit':<12} "
          f"{'range':<20} write")
    for r in rows:
        value = f"{r['value']:>10g} {'*' if r['changed'] else ' '} " if live else ""
        print(f"{r['index']} {r['name']:<28} {value}{r['default']:>10g} {r['unit']:<12} "
              f"{'[' + format(r['min'], 'g') + ', ' + format(r['max'], 'g') + ']':<20} {r['write']}")
    if live:
        changed = sum(r["changed"] for r in rows)
        print(f"{len(rows)} parameters of this controller, {changed} changed from the default (*)")


def _with_e2e(msg: can.Message) -> can.Message:
    """A protected frame of the protocol as typed, with a fresh ALIVE counter and its CRC filled in (the
    controller drops a request whose CRC fails); any other frame as it is."""
    from joint_firmware import e2e
    c = protocol.CODECS_BY_ID.get(msg.arbitration_id) if not (msg.is_extended_id or msg.is_remote_frame) else None
    if c is None or not c.protected or len(msg.data) != c.length:
        return msg
    body = bytes(msg.data[:-1])
    try:
        v = c.decode(body + bytes([e2e.frame_crc(msg.arbitration_id, body)]))
        v.pop("CRC", None)  # encode computes it
        v["ALIVE"] = int(time.monotonic() * 1000) & 0x0F
        data = c.encode(v)
    except protocol.ProtocolError:
        return msg  # a value the codec refuses: sent as typed, and the controller will say what it thinks
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, is_fd=msg.is_fd,
                       bitrate_switch=msg.bitrate_switch, data=data)


def _seq_of(msg: can.Message) -> int | None:
    """The SEQ of a request or answer (None: it does not decode, its CRC fails)."""
    try:
        return protocol.codec_for_id(msg.arbitration_id).decode(msg.data)["SEQ"]
    except (protocol.ProtocolError, KeyError):
        return None


def cmd_send(bus: can.BusABC, msg: can.Message, args) -> int:
    """Send one frame (a protected one of the protocol with its E2E filled in, unless --raw), say what it
    was (decoded with the DBC), and for a host or parameter request show the controller's answer (or that
    none came within --timeout)."""
    answer_ids = {protocol.codec("HOST_REQ").frame_id: protocol.codec("HOST_RESP").frame_id,
                  protocol.codec("PARAM_REQ").frame_id: protocol.codec("PARAM_RESP").frame_id}
    want = answer_ids.get(msg.arbitration_id) if not (msg.is_extended_id or msg.is_remote_frame) else None
    if not args.raw:
        msg = _with_e2e(msg)
    bus.send(msg)
    print(f"sent   {describe(msg)}", flush=True)
    if want is None:
        return EXIT_OK
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        got = recv(bus, max(0.0, deadline - time.monotonic()))
        if got is not None and got.arbitration_id == want and not got.is_extended_id \
                and _seq_of(got) is not None and _seq_of(got) == _seq_of(msg):
            print(f"answer {describe(got)}", flush=True)
            return EXIT_OK
    print(f"jointctl: no answer (0x{want:03X}) within {args.timeout:g} s", file=sys.stderr)
    return EXIT_NO_ANSWER


def _load_file(path: str) -> dict[str, float]:
    """A parameter file's values, every one writable and in range, or Usage naming the first that is not."""
    from arm_description import ConfigError
    try:
        values = P.read_file(path)
    except ConfigError as e:
        raise Usage(f"refused before sending: {e}") from None
    for name, value in values.items():
        reason = _write_refusal(P.BY_NAME[name], value)
        if reason:
            raise Usage(f"refused before sending: {path}: {reason}")
    return values


def _param_load(client: HostClient, values: dict[str, float]) -> dict:
    """Write the values in the file's order; the first the firmware refuses stops the load, saying how far it
    got (the ones before it are written: the controller's state is what `param list` then shows)."""
    done = []
    for name, value in values.items():
        resp = client.request(lambda s, name=name, value=value: builders.param_write(s, name, value), is_param=True)
        if resp["STATUS"] != Status.OK:
            raise Rejected(_reason(resp, f"param load: {name}") + f"; {len(done)} of {len(values)} written before it" + (
                " (a safety parameter: load the file with the arm disabled)"
                if resp["STATUS"] == Status.NOT_ALLOWED else ""))
        done.append(name)
    return {"written": len(done), "params": values}


def _param_save(client: HostClient, path: str) -> dict:
    values = {}
    for p in P.TABLE:
        if p.write is P.Write.READ_ONLY:
            continue
        resp = client.request(lambda s, p=p: builders.param_read(s, p.name), is_param=True)
        if resp["STATUS"] == Status.NO_SUCH_JOINT:
            continue
        if resp["STATUS"] != Status.OK:
            raise Rejected(_reason(resp, f"param save: {p.name}"))
        values[p.name] = float(resp["VALUE"])
    try:
        Path(path).write_text(P.file_text(values, "firmware parameters saved by jointctl param save (jointctl param "
                                                  "load and hil-sim run --params read them)"), encoding="utf-8")
    except OSError as e:
        raise Usage(f"{path}: cannot be written ({e.strerror})") from None
    return {"saved": len(values), "file": path}


def check_save_target(path: str) -> None:
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise Usage(f"{path}: expected a file in an existing folder")


def _write_refusal(p: P.Param, value: float) -> str | None:
    """Why the table refuses this write (read-only, out of range), or None."""
    if p.write is P.Write.READ_ONLY:
        return f"{p.name} is read-only (fixed at {p.default:g} {p.unit}; `jointctl param get {p.name}` reads it)"
    return p.check(value)


def _lookup_param(name: str) -> P.Param:
    """The parameter named or indexed, or Usage saying what is allowed."""
    try:
        return P.lookup(name)
    except KeyError:
        lo, hi = min(P.BY_INDEX), max(P.BY_INDEX)
        raise Usage(f"unknown parameter {name!r}: give a name or an index 0x{lo:04X} to 0x{hi:04X} of the "
                    f"table (see `jointctl param list`)") from None


def parse_cansend(text: str) -> can.Message:
    """can-utils' cansend syntax: 123#DEADBEEF, 12345678#00 (extended), 123#R (remote), 123##1AABB (FD, flags)."""
    ident, sep, rest = text.partition("#")
    if not sep or not ident or len(ident) not in (3, 8):
        raise Usage(f"{text!r}: expected <3 or 8 hex digits>#<data>, e.g. 601#0100000000000000")
    try:
        fid = int(ident, 16)
    except ValueError:
        raise Usage(f"{text!r}: {ident!r} is not hex") from None
    extended = len(ident) == 8
    fd = brs = False
    if rest.startswith("#"):
        if len(rest) < 2 or rest[1] not in "0123456789abcdefABCDEF":
            raise Usage(f"{text!r}: an FD frame needs one hex flags digit after ## (1: bit-rate switch), "
                        f"e.g. 601##1AABB")
        flags = int(rest[1], 16)
        fd, brs, rest = True, bool(flags & 1), rest[2:]
    if rest.upper().startswith("R") and not fd:
        return can.Message(arbitration_id=fid, is_extended_id=extended, is_remote_frame=True)
    hexdata = rest.replace(".", "")
    if len(hexdata) % 2:
        raise Usage(f"{text!r}: data must be whole bytes (pairs of hex digits)")
    try:
        data = bytes.fromhex(hexdata)
    except ValueError:
        raise Usage(f"{text!r}: data is not hex") from None
    if len(data) > (64 if fd else 8):
        raise Usage(f"{text!r}: {len(data)} bytes, at most {64 if fd else 8}")
    if fid > (0x1FFFFFFF if extended else 0x7FF):
        raise Usage(f"{text!r}: ID out of range for a {'29' if extended else '11'}-bit identifier")
    return can.Message(arbitration_id=fid, is_extended_id=extended, data=data, is_fd=fd, bitrate_switch=brs)


def describe(msg: can.Message) -> str:
    data = bytes(msg.data).hex(" ").upper()
    line = f"{msg.arbitration_id:>8X}  [{len(msg.data):2d}]  {data:<24}"
    c = protocol.CODECS_BY_ID.get(msg.arbitration_id) if not msg.is_extended_id else None
    if c is None:
        return line + "  (not in protocol.dbc)"
    try:
        v = c.decode(msg.data)
    except protocol.ProtocolError as e:
        return line + f"  {c.name}: {e}"
    sig = ", ".join(f"{k}={c.signal(k).choices.get(x, x) if c.signal(k).choices else round(x, 4)}"
                    for k, x in v.items() if k not in ("CRC",))
    return line + f"  {c.name} {sig}"


def cmd_dump(bus: can.BusABC, args) -> int:
    deadline = time.monotonic() + args.duration if args.duration else None
    n = 0
    try:
        while (args.count is None or n < args.count) and (deadline is None or time.monotonic() < deadline):
            msg = recv(bus, 0.2)
            if msg is None:
                continue
            if args.ids and msg.arbitration_id not in args.ids:
                continue
            print(describe(msg), flush=True)
            n += 1
    except KeyboardInterrupt:
        pass
    return EXIT_OK


RECORD_SUFFIXES = (".mcap", ".asc", ".blf", ".log", ".csv", ".trc", ".db", ".mf4")
JOINT_COUNT_WINDOW_S = 0.5  # how long `record` listens for one telemetry set before it opens an MCAP


def check_record_target(path: str) -> None:
    """Refuse, before the bus is opened, a file that cannot be written as a recording."""
    from pathlib import Path
    out = Path(path)
    if out.suffix.lower() not in RECORD_SUFFIXES:
        raise Usage(f"{path}: expected a file ending in {', '.join(RECORD_SUFFIXES)} (MCAP with decoded topics, "
                    f"or a python-can format)")
    if not out.parent.is_dir():
        raise Usage(f"{path}: no directory {out.parent}")


def _count_joints(bus: can.BusABC, seconds: float) -> tuple[int | None, list[can.Message]]:
    """Joints of the controller on the bus, from one telemetry set (a TELEM_STATE, its TELEM_JOINT_j, the
    next TELEM_STATE), listening passively; the frames heard meanwhile, to be recorded first."""
    state_id = protocol.codec("TELEM_STATE").frame_id
    joint_ids = {protocol.joint_frame("TELEM_JOINT", j).frame_id: j for j in range(1, protocol.MAX_JOINTS + 1)}
    heard: list[can.Message] = []
    seen: set[int] | None = None
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = recv(bus, max(0.0, deadline - time.monotonic()))
        if msg is None:
            break
        heard.append(msg)
        if msg.is_extended_id:
            continue
        if msg.arbitration_id == state_id:
            if seen:
                return max(seen), heard
            seen = set()
        elif seen is not None and msg.arbitration_id in joint_ids:
            seen.add(joint_ids[msg.arbitration_id])
    return (max(seen) if seen else None), heard


def cmd_record(bus: can.BusABC, args) -> int:
    """Every frame of the bus into FILE until Ctrl-C, SIGTERM, --duration or --count.

    MCAP gets the raw /can topic plus the decoded /joint_states, /firmware/residuals, /firmware/state and
    /firmware/events (hil-sim's recorder, small chunks written through: a killed recorder leaves every
    completed chunk readable); the thresholds in /firmware/residuals are the parameter table's and every
    write seen on the bus: the recorder only listens. Other suffixes go through python-can's writers.
    """
    import signal
    stop = []
    old = signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    t_start = time.monotonic()
    deadline = t_start + args.duration if args.duration else None
    n = 0
    joints = None
    try:
        if args.out.lower().endswith(".mcap"):
            from .recorder import McapRecorder
            joints, first = (args.joints, []) if args.joints else _count_joints(bus, JOINT_COUNT_WINDOW_S)
            if joints is None:
                joints = protocol.MAX_JOINTS
                print(f"jointctl record: no telemetry in the first {JOINT_COUNT_WINDOW_S:g} s: decoded topics set up "
                      f"for {joints} joints (--joints N to choose)", file=sys.stderr)
            sink = McapRecorder(args.out, joints)  # no "hil_sim.run" metadata: no run to rebuild offline
            write, close = (lambda m: sink.frame(m, str(m.channel) if m.channel is not None else "bus")), sink.close
        else:
            first = []
            sink = can.Logger(args.out)
            write, close = sink.on_message_received, sink.stop
    except OSError as e:
        signal.signal(signal.SIGTERM, old)
        print(f"jointctl: {args.out}: cannot write ({e.strerror or e})", file=sys.stderr)
        return EXIT_BAD_LOG
    lost = None
    try:
        pending = iter(first)
        while not stop and (args.count is None or n < args.count) and (deadline is None or time.monotonic() < deadline):
            msg = next(pending, None)  # the frames heard while counting joints come first
            if msg is None:
                try:
                    msg = recv(bus, 0.2)  # (not `or`: a can.Message of no data bytes is falsy)
                except BusLost as e:
                    lost = e
                    break
            if msg is None or (args.ids and msg.arbitration_id not in args.ids):
                continue
            write(msg)
            n += 1
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the disk filled up, the file went away: what was written stays readable
        print(f"jointctl: {args.out}: writing stopped after {n} frames ({e.strerror or e})", file=sys.stderr)
        close()
        return EXIT_BAD_LOG
    finally:
        signal.signal(signal.SIGTERM, old)
    close()
    if lost is not None:  # the file is finished: it reads back whole
        print(f"jointctl record: the bus went away ({lost}); {n} frames recorded to {args.out}, which is complete",
              file=sys.stderr)
        return EXIT_BUS_LOST
    doc = {"file": args.out, "frames": n, "seconds": round(time.monotonic() - t_start, 3), "joints": joints}
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(f"jointctl record: {n} frames in {doc['seconds']:.1f} s to {args.out}"
              + (f" (decoded topics for {joints} joint{'s' if joints > 1 else ''})" if joints else ""), file=sys.stderr)
    return EXIT_OK


def cmd_monitor(client: HostClient, args) -> int:
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table
    from joint_firmware.e2e import E2eResult
    from joint_firmware.e2e_monitor import E2eMonitor
    monitors: dict[int, E2eMonitor] = {}
    counts: dict[int, int] = {}
    e2e_errors = {"CRC": 0, "counter": 0, "length": 0}
    last = time.monotonic()
    rates: dict[int, float] = {}
    tel = client.telemetry
    thresholds = {}
    deadline = time.monotonic() + args.duration if args.duration else None

    def account(msg: can.Message) -> None:
        """Rates and E2E checks of every frame heard, also those heard while a parameter read waited (a
        frame the checks did not see would look like a counter jump)."""
        counts[msg.arbitration_id] = counts.get(msg.arbitration_id, 0) + 1
        c = protocol.CODECS_BY_ID.get(msg.arbitration_id) if not msg.is_extended_id else None
        if c is None or not c.protected:
            return
        mon = monitors.setdefault(msg.arbitration_id, E2eMonitor(1 << 30))  # syncs on its first frame
        try:
            if mon.accept_counter(c.decode(msg.data)["ALIVE"]) is not E2eResult.OK:
                e2e_errors["counter"] += 1
        except protocol.CrcError:
            e2e_errors["CRC"] += 1
        except protocol.ProtocolError:
            e2e_errors["length"] += 1

    console = Console()

    def table() -> Table:
        width = console.width  # the terminal's (80 when not a terminal)
        bar_w = max(10, min(80, width - 30))  # the bar takes what the other columns leave
        st = tel.state or {}
        t = Table(title=f"{STATES.get(st.get('STATE', -1), '?')}  fault {FAULTS.get(st.get('FAULT_CODE', 0), '?')}"
                        f"  collision joint {st.get('COLLISION_JOINT', 0)}", width=min(width, bar_w + 30))
        t.add_column("joint", width=5)
        t.add_column("residual / collision threshold", width=bar_w)
        t.add_column("Nm", width=16)
        for j, v in sorted(tel.joints.items()):
            thr = thresholds.get(j, 10.0)
            frac = min(1.0, abs(v["RESIDUAL"]) / thr) if thr else 0.0
            bar = "#" * int(round(bar_w * frac))
            color = "red" if frac >= 1 else "yellow" if frac > 0.5 else "green"
            t.add_row(str(j), f"[{color}]{bar:<{bar_w}}[/{color}]", f"{v['RESIDUAL']:7.2f} / {thr:g}")
        errors = ", ".join(f"{k} {v}" for k, v in e2e_errors.items())
        t.caption = (f"E2E errors: {errors}\nframes/s: "
                     + ", ".join(f"{k:03X} {r:.0f}" for k, r in sorted(rates.items())))
        return t

    client.on_frame = account
    try:
        with Live(table(), console=console, refresh_per_second=5) as live:
            while deadline is None or time.monotonic() < deadline:
                msg = recv(client.bus, 0.1)
                if msg is not None:
                    tel.take(msg)
                    account(msg)
                now = time.monotonic()
                if now - last >= 0.5:
                    rates = {k: v / (now - last) for k, v in counts.items()}
                    counts.clear()
                    last = now
                    if not thresholds and tel.joints:
                        for j in tel.joints:
                            try:
                                thresholds[j] = _param(client, f"collision_nominal_Nm_j{j}")["value"]
                            except (NoAnswer, Rejected):
                                pass
                    live.update(table())
    except KeyboardInterrupt:
        pass
    finally:
        client.on_frame = None
    return EXIT_OK


def _load_selected(args):
    from .replay import LogError, NothingSelected, select_frames
    try:
        return select_frames(args.log, args.start, args.stop, args.ids, args.log_channel)
    except NothingSelected as e:
        raise EmptySelection(str(e)) from None
    except LogError as e:
        raise Usage(str(e)) from None


def _progress_printer(total: int, fast: bool):
    """A replay's progress on stderr about once a second: time, frames sent, timing error so far (a line
    rewritten in place on a terminal, one line each on a pipe); the final call ends the line."""
    tty = sys.stderr.isatty()
    state = {"next": time.monotonic() + 1.0, "t0": time.monotonic(), "shown": False}

    def show(stats, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now < state["next"]:
            return
        state["next"] = now + 1.0
        if final and not state["shown"]:
            return  # a replay shorter than a second: the summary says it all
        late = stats.lateness_s
        timing = "" if fast or not late else f", timing error so far max {max(late) * 1e6:.0f} us"
        line = f"jointctl replay: {now - state['t0']:6.1f} s, {stats.sent} of {total} frames sent{timing}"
        end = "\n" if final or not tty else ""
        print(("\r" if tty else "") + line, end=end, file=sys.stderr, flush=True)
        state["shown"] = True
    return show


def _replay_summary(doc: dict, args) -> str:
    t = doc["timing_error_us"]
    timing = ("timing not kept (--fast)" if args.fast else "no frame timed" if t["median"] is None else
              f"timing error median {t['median']:g} us, p99 {t['p99']:g} us, max {t['max']:g} us")
    loops = f" ({args.loop} loops)" if args.loop > 1 else ""
    return (f"sent {doc['sent']} frames{loops} of {doc['frames_selected']} selected ({doc['frames_read']} in the "
            f"log) at x{args.speed:g}, {doc['send_errors']} send errors; {timing}")


def cmd_replay_bus(args, cfg) -> int:
    from .replay import play
    bad = [f"{flag} {value:g}: expected {rule}" for flag, value, ok, rule in (
        ("--speed", args.speed, args.speed > 0, "a factor > 0"),
        ("--loop", args.loop, args.loop >= 1, "a count >= 1"),
        ("--skip-gaps", args.skip_gaps, args.skip_gaps is None or args.skip_gaps >= 0, "seconds >= 0"))
        if not ok]
    if bad:
        print(f"jointctl: {'; '.join(bad)}", file=sys.stderr)
        return EXIT_USAGE
    try:
        got, frames = _load_selected(args)
    except EmptySelection as e:
        print(f"jointctl: {e}", file=sys.stderr)
        return EXIT_USAGE
    except Usage as e:
        print(f"jointctl: {e}", file=sys.stderr)
        return EXIT_BAD_LOG
    try:
        bus = open_bus(cfg)
    except NoAnswer as e:
        print(f"jointctl: {e}\n{NO_BUS_HINT}", file=sys.stderr)
        return EXIT_NO_ANSWER
    total = len(frames) * args.loop
    show = _progress_printer(total, args.fast)
    try:
        stats = play(bus, frames, args.speed, args.loop, args.skip_gaps, args.fast, progress=show)
    except BUS_ERRORS as e:
        print(f"jointctl: the bus went away during the replay: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_BUS_LOST
    except KeyboardInterrupt:
        return 130
    finally:
        shutdown(bus)
    show(stats, final=True)
    doc = {"frames_read": len(got.frames), "frames_selected": len(frames), **stats.summary()}
    if got.note:
        doc["log_note"] = got.note
        print(f"jointctl: {got.note}", file=sys.stderr)
    if got.error:
        doc["error"] = got.error
    print(json.dumps(doc, indent=2) if args.json else _replay_summary(doc, args))
    if got.error:
        print(f"jointctl: {got.error}", file=sys.stderr)
        return EXIT_BAD_LOG
    return EXIT_OK


def cmd_replay_offline(args) -> int:
    """Hand over to `hil-sim rerun` (the simulator's side: a re-run needs its scenarios); this process
    becomes that one, with the same arguments, output and exit codes."""
    import os
    argv = [sys.executable, "-m", "hil_sim.cli", "rerun", str(args.log)]
    for flag, value in (("--scenario", args.scenario), ("--out", args.out), ("--start", args.start),
                        ("--stop", args.stop), ("--channel", args.log_channel)):
        if value is not None:
            argv += [flag, str(value)]
    if args.ids is not None:
        argv += ["--ids", ",".join(f"{i:X}" for i in sorted(args.ids))]
    for item in args.set:
        argv += ["--set", item]
    if args.json:
        argv.append("--json")
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, argv)


def _number(kind, what: str, ok, allowed: str):
    """An argparse type: `kind` (float or int) accepted by ok(value), else a message naming what is allowed."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{text}: expected {allowed}")
        return v
    return parse


_SECONDS = _number(float, "a number of seconds", lambda v: 0.0 < v < float("inf"), "a finite time > 0 s")
_TIMEOUT = _number(float, "a number of seconds", lambda v: 0.0 < v <= 60.0, "a timeout in (0, 60] s")
_RETRIES = _number(int, "a whole number", lambda v: 0 <= v <= 100, "a retry count in [0, 100]")
_COUNT = _number(int, "a whole number", lambda v: v >= 1, "a frame count >= 1")


def hex_ids(text: str) -> list[int]:
    try:
        ids = [int(x, 16) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated hex IDs, e.g. 111,112 or "
                                         f"0x111,0x112") from None
    if any(not 0 <= i <= 0x1FFFFFFF for i in ids):
        raise argparse.ArgumentTypeError(f"{text!r}: a CAN ID is 0 to 1FFFFFFF")
    return ids


def _bus_options(ap: argparse.ArgumentParser, defaults: bool = True) -> None:
    """The options that pick and tune the bus; without defaults, for the ones typed after the command."""
    d = (lambda v: v) if defaults else (lambda v: argparse.SUPPRESS)
    ap.add_argument("-i", "--interface", default=d(None), help="python-can interface (default: CAN_INTERFACE / "
                    "~/.canrc, else remote to a local hil-sim serve)")
    ap.add_argument("-c", "--channel", default=d(None), help=f"python-can channel (default for remote: "
                    f"{DEFAULT_REMOTE}; after `replay`, --channel is the log's channel, -c still the bus's)")
    ap.add_argument("-b", "--bitrate", type=int, default=d(None))
    ap.add_argument("--fd", action="store_true", default=d(False), help="CAN FD")
    ap.add_argument("--data-bitrate", type=int, default=d(None))
    ap.add_argument("--timeout", type=_TIMEOUT, default=d(0.5), help="seconds to wait for each answer (default 0.5)")
    ap.add_argument("--retries", type=_RETRIES, default=d(2), help="resends before giving up (default 2)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="jointctl", description="Host CLI for the joint controller: commands, "
                                 "parameters, status and a live monitor over any python-can interface. The bus "
                                 "options may come before or after the command.")
    _bus_options(ap)
    ap.add_argument("--json", action="store_true", help="machine-readable output (one-shot commands)")
    sub = ap.add_subparsers(dest="verb", metavar="COMMAND")
    sub.add_parser("status", help="state, fault, per-joint q, tau_J, residual against thresholds")
    for name, hlp in (("enable", "enable the drives"), ("disable", "disable the drives (brakes)"),
                      ("stop", "stop the current motion"), ("ack", "acknowledge a collision"),
                      ("reset", "reset a fault")):
        sub.add_parser(name, help=hlp)
    m = sub.add_parser("move", help="move to joint targets (point to point)")
    m.add_argument("targets", nargs="+", type=float, help="one target per joint of the controller (or one, with "
                   "--joint)")
    m.add_argument("--joint", type=int, default=None, metavar="J", help="move joint J only (the others hold)")
    m.add_argument("--no-wait", action="store_true", help="return once the move is accepted, unsupervised (by "
                   "default jointctl stays until the move ends, sending heartbeats: if it dies, the controller "
                   "stops the arm after heartbeat_timeout_ms; Ctrl-C stops it at once)")
    unit = m.add_mutually_exclusive_group()
    unit.add_argument("--deg", action="store_true", help="targets (and --speed) in degrees")
    unit.add_argument("--rad", action="store_true", help="targets in radians (default)")
    timing = m.add_mutually_exclusive_group()
    timing.add_argument("--duration", type=_SECONDS, help="seconds (default: as fast as the limits allow)")
    timing.add_argument("--speed", type=float, help="peak speed of the farthest joint (rad/s, or deg/s with --deg)")
    s = sub.add_parser("strategy", help="choose the reflex strategy")
    s.add_argument("name", choices=[x.name.lower() for x in Strategy])
    p = sub.add_parser("param", help="list, get or set firmware parameters")
    psub = p.add_subparsers(dest="param_verb", metavar="list|get|set|load|save", required=True)
    pl = psub.add_parser("list", help="the controller's parameters and values, those changed from the default "
                         "marked (--defaults: the table alone, no controller needed)")
    pl.add_argument("--defaults", action="store_true", help="the parameter table with its defaults; opens no bus")
    g = psub.add_parser("get")
    g.add_argument("name", help="parameter name or index (0x0130)")
    st = psub.add_parser("set")
    st.add_argument("name")
    st.add_argument("value")
    ld = psub.add_parser("load", help="write every parameter of a file (TOML name = value, as param save and "
                         "hil-sim tune write), each checked against the table before anything is sent")
    ld.add_argument("file")
    sv = psub.add_parser("save", help="the controller's writable parameters into a file that param load and "
                         "hil-sim run --params read")
    sv.add_argument("file")
    mon = sub.add_parser("monitor", help="live table: state, residual bars, frame rates, E2E errors")
    mon.add_argument("--duration", type=_SECONDS, default=None)
    snd = sub.add_parser("send", help="send one frame, can-utils cansend syntax (123#DEADBEEF); a protected frame "
                         "of the protocol gets a fresh E2E ALIVE counter and its CRC")
    snd.add_argument("frame")
    snd.add_argument("--raw", action="store_true", help="send the bytes exactly as typed (no E2E filled in: to see "
                     "the controller drop a frame whose CRC fails)")
    r = sub.add_parser("replay", help="play a captured log onto the bus, or re-run it offline through a fresh "
                       "firmware core (--offline)")
    r.add_argument("log", help="ASC, BLF, candump .log, TRC, CSV, .db, .gz variants, or MCAP")
    r.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    r.add_argument("--loop", type=int, default=1, metavar="N", help="play N times")
    r.add_argument("--skip-gaps", type=float, default=None, metavar="S", help="shorten gaps longer than S s to S")
    r.add_argument("--start", type=float, default=None, metavar="S", help="log time (s from its first frame) to "
                   "start at")
    r.add_argument("--stop", type=float, default=None, metavar="S", help="log time to stop at")
    r.add_argument("--ids", type=lambda x: set(hex_ids(x)), default=None,
                   help="comma-separated hex IDs to keep")
    r.add_argument("--channel", dest="log_channel", default=None, help="channel of a multi-channel log to use")
    r.add_argument("--fast", action="store_true", help="ignore the log's timing: as fast as possible")
    r.add_argument("--offline", action="store_true", help="drive a fresh firmware core with the log's inputs and "
                   "compare its outputs with the log's")
    r.add_argument("--scenario", default=None, help="for --offline: the scenario that configures the firmware "
                   "(default: the one recorded in an MCAP from hil-sim run, else hand_impact)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="for --offline: change a "
                   "firmware parameter or scenario number")
    r.add_argument("--out", default=None, metavar="FILE.mcap", help="for --offline: record the re-run")
    rec = sub.add_parser("record", help="record the bus to MCAP (raw frames plus decoded telemetry topics) or a "
                         "python-can format, until Ctrl-C/SIGTERM, --duration or --count")
    rec.add_argument("out", metavar="FILE", help="FILE.mcap, or .asc, .blf, .log (candump -L), .csv, .trc, .db, .mf4")
    rec.add_argument("--duration", type=_SECONDS, default=None, metavar="S")
    rec.add_argument("--count", type=_COUNT, default=None, metavar="N")
    rec.add_argument("--ids", type=lambda x: set(hex_ids(x)), default=None, help="comma-separated hex IDs to keep")
    rec.add_argument("--joints", type=int, default=None, metavar="N", help="MCAP: joints of the decoded topics "
                     "(default: counted from the controller's telemetry)")
    d = sub.add_parser("dump", help="print frames decoded with the DBC, like candump with names")
    d.add_argument("--count", type=_COUNT, default=None)
    d.add_argument("--duration", type=_SECONDS, default=None)
    d.add_argument("--ids", type=hex_ids, default=None,
                   help="comma-separated hex IDs to show")
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    json_anywhere = "--json" in argv  # accepted before or after the command, as users type it
    argv = [a for a in argv if a != "--json"]
    ap = build_parser()
    args, rest = ap.parse_known_args(argv)
    if rest:  # bus options typed after the command (`jointctl replay x.blf -i socketcan -c vcan0`)
        late = argparse.ArgumentParser(prog="jointctl", add_help=False)
        _bus_options(late, defaults=False)
        more, unknown = late.parse_known_args(rest)
        if unknown:
            ap.error(f"unrecognized arguments: {' '.join(unknown)}")
        vars(args).update(vars(more))
    args.json = args.json or json_anywhere
    try:
        return _main(args, ap)
    except BrokenPipeError:  # output piped into head & co.: stop quietly
        sys.stderr.close()
        return EXIT_OK
    except KeyboardInterrupt:  # Ctrl-C at any point, also while the bus is still being opened
        return 130


def _main(args, ap) -> int:
    if args.verb is None:
        ap.print_help()
        return EXIT_USAGE
    out = sys.stdout
    if args.verb == "param" and args.param_verb == "list" and args.defaults:
        _print_params(cmd_param(None, args), args.json)
        return EXIT_OK
    if args.verb == "replay" and args.offline:
        return cmd_replay_offline(args)
    try:
        cfg = bus_config(args)
    except Usage as e:
        print(f"jointctl: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        if args.verb == "replay":
            return cmd_replay_bus(args, cfg)
        if args.verb == "send":
            msg = parse_cansend(args.frame)  # check before opening anything
        if args.verb == "record":
            check_record_target(args.out)
            if args.joints is not None and not 1 <= args.joints <= protocol.MAX_JOINTS:
                raise Usage(f"--joints {args.joints}: expected 1 to {protocol.MAX_JOINTS}")
        if args.verb == "param" and args.param_verb == "load":  # the whole file is checked before the bus opens
            args.values = _load_file(args.file)
        if args.verb == "param" and args.param_verb == "save":
            check_save_target(args.file)
        if args.verb == "param" and args.param_verb in ("get", "set"):  # a name is checked before the bus opens
            p = _lookup_param(args.name)
        if args.verb == "param" and args.param_verb == "set":
            try:
                reason = _write_refusal(p, float(args.value))
            except ValueError:
                raise Usage(f"{args.value!r} is not a number") from None
            if reason:
                raise Usage(f"refused before sending: {reason}")
        bus = open_bus(cfg)
    except Usage as e:
        print(f"jointctl: {e}", file=sys.stderr)
        return EXIT_USAGE
    except NoAnswer as e:
        print(f"jointctl: {e}\n{NO_BUS_HINT}" + (
            "\n  the table alone, without a controller: jointctl param list --defaults"
            if args.verb == "param" and args.param_verb == "list" else ""), file=sys.stderr)
        return EXIT_NO_ANSWER
    client = HostClient(bus, args.timeout, args.retries)
    try:
        if args.verb == "send":
            return cmd_send(bus, msg, args)
        if args.verb == "param" and args.param_verb == "list":
            _print_params(cmd_param(client, args), args.json)
            return EXIT_OK
        if args.verb == "dump":
            return cmd_dump(bus, args)
        if args.verb == "record":
            return cmd_record(bus, args)
        if args.verb == "monitor":
            return cmd_monitor(client, args)
        if args.verb == "status":
            doc = cmd_status(client, args)
            print(json.dumps(doc, indent=2)) if args.json else print_status(doc)
            return EXIT_OK
        if args.verb == "move":
            doc = cmd_move(client, args)
        elif args.verb == "param":
            doc = cmd_param(client, args)
        elif args.verb == "strategy":
            value = int(Strategy[args.name.upper()])
            _command(client, lambda s: builders.set_strategy(s, value), f"strategy {args.name}")
            doc = {"strategy": args.name}
        else:
            build = {"enable": builders.enable, "disable": builders.disable, "stop": builders.stop,
                     "ack": builders.ack, "reset": builders.reset_fault}[args.verb]
            _command(client, build, args.verb)
            doc = {"command": args.verb, "status": "OK"}
        if args.json:
            print(json.dumps(doc, indent=2), file=out)
        else:
            print(_kv(doc), file=out)
        return EXIT_OK
    except Usage as e:
        print(f"jointctl: {e}", file=sys.stderr)
        return EXIT_USAGE
    except Rejected as e:
        print(f"jointctl: rejected by the firmware: {e}", file=sys.stderr)
        return EXIT_REJECTED
    except builders.ArgumentError as e:
        print(f"jointctl: refused before sending: {e}", file=sys.stderr)
        return EXIT_USAGE
    except NoAnswer:
        print(f"jointctl: no answer on {cfg.get('interface')} channel {cfg.get('channel')} within "
              f"{args.timeout:g} s x {args.retries + 1} tries\n  is a controller on that bus? start a simulated "
              f"one with: hil-sim serve", file=sys.stderr)
        return EXIT_NO_ANSWER
    except BusLost as e:
        print(f"jointctl: the bus went away: {e}", file=sys.stderr)
        return EXIT_BUS_LOST
    except BUS_ERRORS as e:  # from a send, or a receive in the host client
        print(f"jointctl: the bus went away: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_BUS_LOST
    except KeyboardInterrupt:
        return 130
    finally:
        shutdown(bus)


if __name__ == "__main__":
    raise SystemExit(main())
