"""`hil-sim`: run (lockstep, deterministic), serve (wall clock, shared bus), scenarios."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from host_tools.cli import hex_ids

from .errors import ConfigError

EXIT_OK, EXIT_USAGE, EXIT_CONFIG, EXIT_IO, EXIT_UNSAFE = 0, 2, 3, 4, 5  # 5: a safety check of the verdict failed


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} outside 0..65535 (0: any free port)")
    return port


SUMMARY_DETECTIONS = 6  # detections listed in the run summary table; --json has all


def log_suffixes() -> tuple[str, ...]:
    """The --log formats python-can can write here (.mf4 only with asammdf installed)."""
    import importlib.util
    base = (".log", ".asc", ".blf", ".csv", ".trc", ".db")
    return base + ((".mf4",) if importlib.util.find_spec("asammdf") is not None else ())


def _carries_fd(sc) -> bool:
    """Whether the scenario's bus carries CAN FD frames (its FD command frame, or controller frames on FD)."""
    return sc.command_frames == "fd"


def _rt_priority(text: str) -> int:
    try:
        prio = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a priority (1 to 99)") from None
    if not 1 <= prio <= 99:
        raise argparse.ArgumentTypeError(f"{prio}: SCHED_FIFO priorities are 1 to 99")
    return prio


def _seconds(text: str) -> float:
    try:
        s = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not s > 0.0 or s == float("inf"):
        raise argparse.ArgumentTypeError(f"{text} s: expected a finite duration > 0 s")
    return s


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil-sim", description="Virtual CAN HIL loop: joint firmware core and an "
                                 "elastic-joint arm plant exchanging real CAN frames.")
    sub = ap.add_subparsers(dest="verb", metavar="VERB")
    r = sub.add_parser("run", help="lockstep, deterministic, as fast as possible; prints a summary, writes MCAP")
    r.add_argument("scenario", nargs="?", default="hand_impact", help="scenario file or shipped name "
                   "(default: hand_impact; see `hil-sim scenarios`)")
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--duration", type=_seconds, default=None, metavar="S")
    r.add_argument("--out", default="run.mcap", metavar="FILE.mcap", help="MCAP recording (default run.mcap); "
                   "'' for none")
    r.add_argument("--log", default=None, metavar="FILE", help="raw frames via python-can's writers (.log, .asc, "
                   ".blf, .csv, .trc)")
    r.add_argument("--plot", default=None, metavar="FILE.png", help="residuals vs thresholds, state, contact force")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--no-verdict-exit", action="store_true", help="exit 0 also when a safety check of the verdict "
                   "fails (default: exit 5), for scripts that only want the data")
    r.add_argument("--params", default=None, metavar="FILE.toml", help="firmware parameters from a file (names as "
                   "in docs/PARAMETERS.md; hil-sim tune writes one); --set wins over it")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a firmware parameter (collision_nominal_Nm_j3=12) or any key of the scenario "
                   "file as a dotted path, entries of [[...]] counted from 1 (obstacle.1.region=face, "
                   "command.2.q_deg=[...]), checked as the file is")
    s = sub.add_parser("serve", help="the loop paced to the wall clock, its bus open to other processes")
    s.add_argument("scenario", nargs="?", default="hand_impact")
    s.add_argument("--host", default="127.0.0.1", help="address the python-can-remote server binds "
                   "(default 127.0.0.1; other interfaces only when named here)")
    s.add_argument("--port", type=_port, default=54701, help="TCP port (default 54701; 0: any free port)")
    s.add_argument("-i", "--interface", default=None, help="share this python-can interface instead of serving "
                   "python-can-remote (e.g. socketcan)")
    s.add_argument("-c", "--channel", default=None, help="channel for -i (e.g. vcan0)")
    s.add_argument("--rate-hz", type=float, default=None, help="control rate (default: the scenario's)")
    s.add_argument("--realtime-factor", type=float, default=1.0, help="simulated seconds per wall second")
    s.add_argument("--duration", type=_seconds, default=None, metavar="S", help="stop after S simulated seconds "
                   "(default: run until SIGINT/SIGTERM)")
    s.add_argument("--out", default=None, metavar="FILE.mcap")
    s.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None, metavar="[HOST:]PORT",
                   help="stream the recording's topics (3D included) to Foxglove over its WebSocket protocol "
                   "(default 127.0.0.1:8765; other interfaces only when named here)")
    s.add_argument("--no-script", action="store_true", help="ignore the scenario's host commands (an external "
                   "host such as jointctl drives the loop)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--json", action="store_true", help="print the tick statistics as JSON at the end")
    s.add_argument("--low-cpu", action="store_true", help="sleep between ticks instead of keeping the core busy "
                   "(less CPU, later and slower ticks)")
    s.add_argument("--rt-priority", type=_rt_priority, default=None, metavar="N",
                   help="run the loop's thread under SCHED_FIFO at priority N (1 to 99; Linux, as root or with "
                   "CAP_SYS_NICE or an rtprio limit): other processes on the machine (a viewer, can.logger, the "
                   "recorder) no longer take its core; implies --low-cpu's sleep between ticks, since the kernel "
                   "throttles a real-time thread that never sleeps")
    sub.add_parser("scenarios", help="list the shipped scenarios")
    rr = sub.add_parser("rerun", help="re-run a captured log offline through a fresh firmware core and compare its "
                        "outputs with the log's (also `jointctl replay LOG --offline`)")
    rr.add_argument("log", help="ASC, BLF, candump .log, TRC, CSV, .db, .gz variants, or MCAP")
    rr.add_argument("--scenario", default=None, help="the scenario that configures the firmware (default: the one "
                    "recorded in an MCAP from hil-sim run, else hand_impact)")
    rr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="change a firmware parameter or scenario number")
    rr.add_argument("--out", default=None, metavar="FILE.mcap", help="record the re-run")
    rr.add_argument("--start", type=float, default=None, metavar="S", help="log time (s from its first frame) to "
                    "start at")
    rr.add_argument("--stop", type=float, default=None, metavar="S", help="log time to stop at")
    rr.add_argument("--ids", type=lambda x: set(hex_ids(x)), default=None, help="comma-separated hex IDs to keep")
    rr.add_argument("--channel", dest="log_channel", default=None, help="channel of a multi-channel log to use")
    rr.add_argument("--json", action="store_true", help="the report as JSON")
    c = sub.add_parser("campaign", help="many runs of a scenario over grid and random axes (a spec TOML), on a "
                       "process pool or a Dask cluster; one row per run in DIR/results.parquet; resumes")
    c.add_argument("spec", help="campaign spec (TOML; shipped ones in hil_sim/campaigns/)")
    c.add_argument("--out", required=True, metavar="DIR", help="results folder (the same DIR resumes)")
    c.add_argument("--workers", type=whole_number, default=None, metavar="N", help="processes (default: one per "
                   "core; 0: in this process, one run after the other)")
    c.add_argument("--dask", action="store_true", help="a local Dask cluster (127.0.0.1) instead of the process pool")
    c.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786", help="an existing Dask cluster's "
                   "scheduler (its workers need this package)")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    rp = sub.add_parser("report", help="a campaign's results as an HTML page with its plots (and the PNGs)")
    rp.add_argument("dirs", nargs="+", metavar="DIR", help="campaign results folders (impacts, free motion, or both)")
    rp.add_argument("--out", default=None, metavar="DIR", help="where to write report.html and the PNGs (default: "
                    "the first DIR's report/)")
    t = sub.add_parser("tune", help="per-joint thresholds from a false-alarm campaign's free-motion residuals, what "
                       "they would do on an impact campaign, as a parameter file for run --params")
    t.add_argument("dir", help="a campaign's results folder with free-motion runs (hil_sim/campaigns/false_alarm.toml)")
    t.add_argument("--margin", type=positive_float, default=1.5, help="thresholds = margin x the largest free-motion "
                   "|r| per joint and phase (default 1.5)")
    t.add_argument("--floor", type=positive_float, default=0.5, metavar="NM", help="no contact threshold below this "
                   "(default 0.5 Nm: a joint the motion never loads is not tuned to its noise)")
    t.add_argument("--impacts", default=None, metavar="DIR", help="an impact campaign's results to evaluate them on "
                   "(besides DIR's own runs with a contact)")
    t.add_argument("--out", default="thresholds.toml", metavar="FILE.toml", help="the parameter file to write")
    t.add_argument("--json", action="store_true", help="print the thresholds and the evaluation as JSON")
    return ap


def _number_arg(cast, ok, allowed: str):
    """An argparse type: text cast to a number that `ok` accepts, else the error naming what is allowed."""
    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            v = None
        if v is None or not ok(v):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {allowed}")
        return v
    return parse


whole_number = _number_arg(int, lambda v: v >= 0, "a whole number >= 0")
positive_float = _number_arg(float, lambda v: 0 < v < float("inf"), "a number > 0")


def cmd_tune(args) -> int:
    from .tune import in_force, joints_of, propose, read_rows, would_declare, write_params
    rows = read_rows(Path(args.dir))
    values = propose(rows, args.margin, args.floor)
    free = [r for r in rows if r.get("error") is None and r.get("onset_s") is None]
    n = joints_of(free)
    report = {"free_runs": len(free), "margin": args.margin, "floor_Nm": args.floor, "thresholds": values}
    # the impacts to evaluate them on: this folder's own runs with a contact, and those of --impacts
    hits = [r for r in rows if r.get("error") is None and r.get("onset_s") is not None]
    if args.impacts:
        more = [r for r in read_rows(Path(args.impacts)) if r.get("error") is None and r.get("onset_s") is not None]
        if not more:
            raise ConfigError(str(args.impacts), "", None, "an impact campaign's results (runs with a contact)")
        hits += more
    if hits:
        report["impacts"] = {"runs": len(hits), "detected_now": sum(1 for r in hits if r["detected"]),
                             "declared_by_maxima_now": sum(1 for r in hits if would_declare(r, in_force(r, n), n)),
                             "declared_by_maxima_proposed": sum(1 for r in hits if would_declare(r, values, n))}
    header = (f"per-joint thresholds proposed by hil-sim tune from {args.dir}: {len(free)} free-motion runs,\n"
              f"contact = max({args.margin:g} x the largest free-motion |r| in that phase, {args.floor:g} Nm), "
              f"collision = 2 x contact")
    try:
        write_params(Path(args.out), values, header)
    except OSError as e:
        print(f"hil-sim: {args.out}: {e.strerror or e}", file=sys.stderr)
        return EXIT_IO
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{len(free)} free-motion runs, margin {args.margin:g}, floor {args.floor:g} Nm")
    print("joint  contact nominal/accel  collision nominal/accel  (Nm)")
    for j in range(1, n + 1):
        print(f"  {j}    {values[f'contact_nominal_Nm_j{j}']:7.3f} {values[f'contact_accel_Nm_j{j}']:7.3f}"
              f"        {values[f'collision_nominal_Nm_j{j}']:7.3f} {values[f'collision_accel_Nm_j{j}']:7.3f}")
    if "impacts" in report:
        i = report["impacts"]
        print(f"on {i['runs']} impacts: detected {i['detected_now']} with the thresholds they ran with; by the "
              f"recorded maxima {i['declared_by_maxima_now']} then and {i['declared_by_maxima_proposed']} with these")
    print(f"written: {args.out} (hil-sim run --params {args.out}, or a scenario's [firmware] table)")
    return 0


def cmd_campaign(args) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    from .campaign import load_spec, run_campaign
    spec = load_spec(args.spec)
    console = Console(stderr=True)
    bar = Progress(TextColumn("campaign"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[failed]} failed"), TimeRemainingColumn(), console=console)
    task = bar.add_task("runs", total=spec.total, failed=0)
    first = []

    def progress(done: int, total: int, failed: int) -> None:
        if not first:
            first.append(done)
            if done:
                console.print(f"hil-sim campaign: {done} of {total} done, resuming")
        bar.update(task, completed=done, failed=failed)
    with bar:
        summary = run_campaign(spec, Path(args.out), args.workers, args.scheduler, args.dask, progress)
    summary["results"] = str(Path(args.out) / "results.parquet")
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"campaign {spec.path.name}: {summary['total']} runs, {summary['done_before']} done before, "
              f"{summary['ran']} run now, {summary['failed']} failed; results in {summary['results']}")
    return 1 if summary["failed"] else 0



def _print_summary(res, sc, console) -> None:
    from rich.table import Table
    t = Table(title=f"hil-sim run: {res.scenario} (seed {res.seed}, {res.duration_s:g} s, {res.ticks} ticks)",
              show_header=True)
    t.add_column("item")
    t.add_column("value")
    for c in res.contacts:
        name = f"contact '{c.name}'" + (f" ({c.region})" if c.region else "")
        if c.onset_s is None:
            t.add_row(name, f"no contact (link {c.link})")
            continue
        end = (f"in contact at the end ({c.force_at_end_N:.1f} N)" if c.in_contact_at_end else
               f"release {'-' if c.release_s is None else f'{c.release_s:.4f} s'}")
        t.add_row(name, f"link {c.link}, onset {c.onset_s:.4f} s, {end}")
        if c.limit_transient_N is not None:
            lim_t = f"{c.limit_transient_N:g} N" + ("" if c.transient_allowed else " (no transient contact allowed)")
            ok_t = "OK" if c.peak_force_N <= c.limit_transient_N else "EXCEEDED"
            ok_q = "OK" if c.quasi_static_force_N <= c.limit_quasi_static_N else "EXCEEDED"
            t.add_row("  transient force", f"{c.peak_force_N:.1f} N vs ISO/TS 15066 {lim_t}: {ok_t}")
            t.add_row("  quasi-static force", f"{c.quasi_static_force_N:.1f} N vs {c.limit_quasi_static_N:g} N: {ok_q}")
            if c.speed_at_onset_m_s is not None:
                over = "over" if c.speed_at_onset_m_s > c.permissible_speed_m_s else "within"
                t.add_row("  speed at onset", f"{c.speed_at_onset_m_s:.3f} m/s toward the body, {over} the "
                          f"{c.permissible_speed_m_s:.3f} m/s ISO/TS 15066 permits for {c.effective_mass_kg:.2f} kg "
                          f"effective robot mass")
        else:
            t.add_row("  peak force", f"{c.peak_force_N:.1f} N")
    if not res.detections:
        t.add_row("detection", "none")
    shown = SUMMARY_DETECTIONS
    for d in res.detections[:shown]:
        t.add_row(f"{d['kind']} detected", f"{d['t_s']:.4f} s, joint {d['joint']}, isolated: link >= "
                  f"{d['isolated_link']}")
    if len(res.detections) > shown:
        t.add_row("", f"... and {len(res.detections) - shown} more (all of them: --json)")
    delay = res.detection_delay_ms
    t.add_row("detection delay", "-" if delay is None else f"{delay:.1f} ms (first collision - first onset)")
    true_links = sorted({c.link for c in res.contacts if c.onset_s is not None})
    iso = [d["isolated_link"] for d in res.detections if d["kind"] == "collision"]
    if iso and true_links:
        t.add_row("isolation", f"link >= {max(iso)}; true link {', '.join(map(str, true_links))}")
    for d in [d for d in res.detections if "identified_link" in d][:shown]:
        p, f = d["contact_point_m"], d["force_N"]
        t.add_row("identified", f"link {d['identified_link']} (candidates {', '.join(map(str, d['candidate_links'])) or 'none'}), "
                  f"point [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}] m in its frame, force {d['force_norm_N']:.1f} N "
                  f"[{f[0]:.1f}, {f[1]:.1f}, {f[2]:.1f}] at {d['identified_at_s']:.4f} s, fit {d['misfit_Nm']:.2f} Nm")
    t.add_row("reflex states", " -> ".join(f"{s}@{ts:.3f}" for ts, s in res.reflex) or "-")
    t.add_row("faults", ", ".join(f"{f['code']} j{f['joint']}@{f['t_s']:.3f}" for f in res.faults) or "none")
    v = res.verdict()
    failed = [ch["check"] for ch in v["checks"] if not ch["ok"]]
    t.add_row("verdict", f"OK ({len(v['checks'])} safety checks)" if v["ok"] else
              f"[red]FAILED[/red]: {'; '.join(failed)} (exit 5)")
    dropped = res.internal.get("host_dropped", {})
    if any(dropped.values()):  # requests the firmware did not act on: a host that thinks it commanded should know
        t.add_row("host requests dropped", f"{sum(dropped.values())} of {res.internal['host_requests']} (E2E: "
                  + ", ".join(f"{v} {k}" for k, v in dropped.items() if v) + "), unanswered")
    internal = res.internal
    if internal.get("faults_not_seen_on_bus"):
        t.add_row("firmware (internal)", f"{internal['state']}, {internal['fault_code']} j{internal['fault_joint']}: "
                  f"{internal['faults_not_seen_on_bus']} fault event(s) never made it onto the bus")
    for f in res.injected:
        end = "" if f["end_s"] is None else f" to {f['end_s']:.3f} s"
        extra = f", p={f['probability']:g}, {f['frames_hit']} frames hit" if "frames_hit" in f else ""
        t.add_row(f"injected {f['kind']}", f"{f['target']} from {f['t_s']:.3f} s{end}{extra}")
    b = res.bus
    rate = f"{b['bitrate'] / 1e6:g} Mbit/s" + (f", FD data {b['data_bitrate'] / 1e6:g} Mbit/s"
                                              if sc.command_frames == "fd" else "")
    t.add_row("frames", f"{res.frames} ({res.frames / res.duration_s:.0f}/s)")
    if b["model"] == "ideal":
        t.add_row("bus load", f"{100 * b['load_mean']:.1f} % mean at {rate} (ideal bus: bit-exact frame times, "
                  "no arbitration or queuing)")
    else:
        t.add_row("bus load", f"{100 * b['load_mean']:.1f} % mean, {100 * b['load_peak']:.0f} % peak cycle at {rate}")
        late, errs = b["late_frames"], b["error_frames"]
        t.add_row("late / error frames", f"{late} sensor frame{'' if late == 1 else 's'} after the deadline, "
                  f"{errs} error frame{'' if errs == 1 else 's'}")
        if b["unsent_frames"]:
            top = sorted(b["unsent_by_id"].items(), key=lambda kv: -kv[1])[:4]
            t.add_row("frames never sent", f"{b['unsent_frames']} (replaced in their queue by the next one): "
                      + ", ".join(f"{i} x{n}" for i, n in top))
        worst = max(b["latency_max_us"].items(), key=lambda kv: kv[1], default=None)
        if worst:
            t.add_row("worst latency", f"{worst[1]:.0f} us (ID {worst[0]}, queued to received)")
        for node in b["nodes"]:
            if node["state"] != "error active" or node["tec"] or node["rec"] or node["lost"]:
                t.add_row(f"node {node['name']}", f"{node['state']}, TEC {node['tec']}, REC {node['rec']}, "
                          f"{node['tx_errors']} tx errors, {node['lost']} frames lost")
    console.print(t)
    if b["model"] == "timed":
        console.print(_bus_table(b))


def _bus_table(b: dict):
    """Per frame family, as a bus analyser shows it: rate, worst latency (queued to received), late, and
    never sent (replaced in its queue by a newer one, or still queued at the end)."""
    from rich.table import Table
    from joint_firmware import protocol
    fams: dict[str, dict] = {}
    keys = sorted(set(b["frames_per_s"]) | set(b["unsent_by_id"]) | set(b["late_by_id"]) | set(b["queued_at_end_by_id"]),
                  key=lambda k: int(k, 16))
    for key in keys:  # a frame that never got the bus is listed too
        rate = b["frames_per_s"].get(key, 0.0)
        fid = int(key, 16)
        c = protocol.CODECS_BY_ID.get(fid)
        name = "other" if c is None else (c.name.rsplit("_", 1)[0] + "_j" if c.name[-1].isdigit() else c.name)
        f = fams.setdefault(name, {"ids": [], "rate": 0.0, "lat": (0.0, key), "late": 0, "unsent": 0})
        f["ids"].append(fid)
        f["rate"] += rate
        lat = b["latency_max_us"].get(key, 0.0)
        if lat > f["lat"][0]:
            f["lat"] = (lat, key)
        f["late"] += b["late_by_id"].get(key, 0)
        f["unsent"] += b["unsent_by_id"].get(key, 0) + b["queued_at_end_by_id"].get(key, 0)
    t = Table(title="bus by frame (timed bus)", show_header=True)
    for col in ("frame", "IDs", "per s", "max latency us", "late", "never sent"):
        t.add_column(col, justify="left" if col in ("frame", "IDs") else "right", no_wrap=True)
    for name, f in sorted(fams.items(), key=lambda kv: min(kv[1]["ids"])):
        ids = f["ids"]
        span = f"0x{ids[0]:03X}" if len(ids) == 1 else f"0x{min(ids):03X}-0x{max(ids):03X}"
        worst = f"{f['lat'][0]:.0f}" if f["lat"][0] else "-"
        t.add_row(name, span, f"{f['rate']:.0f}", worst, str(f["late"]), str(f["unsent"]))
    return t


def cmd_run(args) -> int:
    from rich.console import Console
    from . import scenario as scn
    from .run import run_scenario
    console = Console(stderr=args.json)
    over = {}
    if args.params:
        from .tune import read_params
        over.update(read_params(args.params))
    over.update(scn.parse_set(args.set))
    if args.seed is not None:
        over["seed"] = str(args.seed)
    if args.duration is not None:
        over["duration_s"] = str(args.duration)
    sc = scn.load(args.scenario, over)
    out = Path(args.out) if args.out else None
    log = Path(args.log) if args.log else None
    for p, allowed in ((out, (".mcap",)), (log, log_suffixes()),
                       (Path(args.plot) if args.plot else None, (".png", ".pdf", ".svg"))):
        if p is not None and p.suffix.lower() not in allowed:
            hint = " (.mf4 needs asammdf: pip install 'python-can[mf4]')" if p.suffix.lower() == ".mf4" else ""
            raise ConfigError(str(p), "", None, f"a file ending in {', '.join(allowed)}{hint}")
    for p in (out, log, Path(args.plot) if args.plot else None):
        _check_writable(p)  # before the run: a bad path found after it would lose the run's summary
    if log is not None and log.suffix.lower() == ".trc" and _carries_fd(sc):
        # python-can's TRC writer logs no FD frame (one warning per frame, then a log of the classic ones)
        raise ConfigError(str(log), "", None, "a format that carries CAN FD frames (.log, .asc, .blf, .csv, .db) "
                                              "for this scenario's FD frames; .trc is classic CAN only here")
    from .warmup import ensure
    ensure(preload=False)  # compiles on the first run after an install, saying so; lockstep: loads lazily
    progress = None
    show_bar = sys.stderr.isatty() and not args.json and sc.duration_s > 1.0
    trace = None
    if args.plot:
        from .plot import TickTrace
        trace = TickTrace(sc.robot.n, int(math.floor(sc.duration_s / sc.dt_s + 1e-9)), sc.dt_s)
    started = time.perf_counter()
    if show_bar:
        from rich.progress import Progress
        with Progress(console=Console(stderr=True), transient=True) as bar:
            task = bar.add_task(f"{sc.name}", total=int(sc.duration_s / sc.dt_s))
            res = run_scenario(sc, out, log, lambda k, n: bar.update(task, completed=k), on_tick=trace)
    else:
        res = run_scenario(sc, out, log, progress, on_tick=trace)
    wall = time.perf_counter() - started
    if args.plot:
        from .plot import plot_run
        plot_run(res, sc, trace, Path(args.plot))
    if args.json:
        doc = res.to_json()
        doc["wall_s"] = round(wall, 3)
        print(json.dumps(doc, indent=2))
    else:
        _print_summary(res, sc, console)
        extra = f", recording {out}" if out else ""
        extra += f", log {log}" if log else ""
        extra += f", plot {args.plot}" if args.plot else ""
        console.print(f"{sc.duration_s:g} s simulated in {wall:.2f} s wall ({sc.duration_s / wall:.1f}x real "
                      f"time){extra}")
    if not res.verdict()["ok"] and not args.no_verdict_exit:
        return EXIT_UNSAFE
    return EXIT_OK


def _check_writable(p: Path | None) -> None:
    """A file the run will write: its folder exists and takes files, and it is not a folder itself."""
    if p is None:
        return
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise ConfigError(str(p), "", None, f"a file in an existing folder (there is no folder {folder})")
    if p.is_dir():
        raise ConfigError(str(p), "", None, "a file name, not a folder")
    if not os.access(folder, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ConfigError(str(p), "", None, f"a file this user may write (no write permission in {folder})")


def cmd_scenarios(args) -> int:
    from . import scenario as scn
    names = scn.shipped_names()
    w = max(map(len, names), default=0)
    for name in names:
        try:
            sc = scn.load(name)
            print(f"{name:<{w}}  {sc.robot.name:<6} {sc.duration_s:>5g} s  {sc.bus.model:<5}  {sc.description}")
        except ConfigError as e:
            print(f"{name:<{w}}  (broken: {e})")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.verb is None:
        ap.print_help()
        return EXIT_USAGE
    try:
        if args.verb == "run":
            return cmd_run(args)
        if args.verb == "serve":
            from .serve import cmd_serve
            return cmd_serve(args)
        if args.verb == "rerun":
            from .rerun import cmd_rerun
            return cmd_rerun(args)
        if args.verb == "campaign":
            return cmd_campaign(args)
        if args.verb == "tune":
            return cmd_tune(args)
        if args.verb == "report":
            from .report import build
            out = Path(args.out) if args.out else Path(args.dirs[0]) / "report"
            print(f"written: {build([Path(d) for d in args.dirs], out)}")
            return 0
        return cmd_scenarios(args)
    except ConfigError as e:
        print(f"hil-sim: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except ValueError as e:  # e.g. a robot the chosen substeps cannot integrate
        print(f"hil-sim: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except OSError as e:
        print(f"hil-sim: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:
        print("hil-sim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
