"""`hil-sim run`: one lockstep run of a scenario, its recording and its summary.

The summary is built from what crossed the bus (TELEM_EVENT frames decoded
with the DBC) and from the plant's ground truth, never from firmware
internals. ISO/TS 15066 reading of a contact: the transient force is the peak
within the first 0.5 s after onset; the quasi-static force is the largest force
still present after that (0 when the contact ended sooner).
"""
from __future__ import annotations

import copy
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from host_tools.replay import log_epoch_s, log_writer
from joint_firmware import params as P
from joint_firmware import protocol

from .canbus import EF_FD, LG_FID, LG_N, CycleLoad, log_demand, log_messages, log_pick
from .canframe import frame_time_s
from .contacts import BodyRegionContact
from .faults import FaultInjector
from .loop import Loop
from .recorder import RecorderProcess
from .scene3d import Scene3D
from .scenario import Scenario

TRANSIENT_WINDOW_S = 0.5
_EVENT = protocol.choices("TELEM_EVENT", "EVENT")
_STATE = protocol.choices("TELEM_STATE", "STATE")
_FAULT = protocol.choices("TELEM_STATE", "FAULT_CODE")


class IdealBusMeter:
    """A tap that prices an ideal bus's frames at a real bus's bit rates (exact bit counts, no queuing):
    the load the same traffic would put on the wire, without its consequences."""

    model = "ideal"

    def __init__(self, bitrate: int, data_bitrate: int, cycle_s: float):
        self.bitrate, self.data_bitrate = bitrate, data_bitrate
        self.load = CycleLoad(cycle_s)
        self.count_by_id: dict[int, int] = defaultdict(int)
        self.frames = 0

    def __call__(self, msg: can.Message, sender: str) -> None:
        self.frames += 1
        self.count_by_id[msg.arbitration_id] += 1
        self.load.add_demand(msg.timestamp, frame_time_s(msg, self.bitrate, self.data_bitrate))

    def frame_rows(self, count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray) -> None:
        """A row-tap batch (IdealBus.add_row_tap), priced as the message tap prices each frame."""
        self.frames += count
        cbi = self.count_by_id
        for fid in lgi[:count, LG_FID].tolist():
            cbi[fid] += 1
        ld = self.load
        log_demand(count, lgi, lgt, lgd, float(self.bitrate), float(self.data_bitrate), ld.ring_v, ld.ring_k, ld.tot,
                   float(ld.cycle_s))

    def stats(self, duration_s: float) -> dict:
        return {"model": self.model, "bitrate": self.bitrate, "data_bitrate": self.data_bitrate,
                "load_mean": round(self.load.mean(duration_s), 4), "load_peak": round(self.load.peak(), 4),
                "frames": self.frames, "late_frames": 0, "error_frames": 0,
                "frames_per_s": {f"0x{k:03X}": round(v / duration_s, 1) for k, v in sorted(self.count_by_id.items())},
                "nodes": []}

    def window_stats(self, k0: int, k1: int) -> dict:
        mean, peak = self.load.window(k0, k1)
        return {"load": round(mean, 4), "load_peak": round(peak, 4), "frames": self.frames, "late_frames": 0,
                "error_frames": 0, "nodes": []}


@dataclass
class ContactReport:
    name: str
    link: int
    region: str | None
    onset_s: float | None = None
    release_s: float | None = None  # the last release; None while it still touches at the end
    peak_force_N: float = 0.0
    quasi_static_force_N: float = 0.0
    limit_transient_N: float | None = None
    limit_quasi_static_N: float | None = None
    transient_allowed: bool = True
    in_contact_at_end: bool = False
    force_at_end_N: float = 0.0
    # at onset: the contact point's speed toward the body, the robot's effective mass along the normal
    # there (link side: the springs decouple the rotors in the first milliseconds), and the speed
    # ISO/TS 15066 Annex A permits for that mass and body region
    speed_at_onset_m_s: float | None = None
    effective_mass_kg: float | None = None
    permissible_speed_m_s: float | None = None
    # the first time the true external torque passed a joint's collision threshold while it touched
    over_collision_threshold_s: float | None = None


@dataclass
class RunResult:
    scenario: str
    seed: int
    duration_s: float
    ticks: int = 0
    frames: int = 0
    bus: dict = field(default_factory=dict)
    injected: list[dict] = field(default_factory=list)
    internal: dict = field(default_factory=dict)  # the firmware's own state at the end (not from the bus)
    contacts: list[ContactReport] = field(default_factory=list)
    detections: list[dict] = field(default_factory=list)
    reflex: list[list] = field(default_factory=list)
    faults: list[dict] = field(default_factory=list)
    series: dict[str, list] = field(default_factory=dict)
    log_epoch_s: int | None = None  # the --log's tick 0 in wall-clock seconds (None: no --log)

    @property
    def detection_delay_ms(self) -> float | None:
        onsets = [c.onset_s for c in self.contacts if c.onset_s is not None]
        collisions = [d["t_s"] for d in self.detections if d["kind"] == "collision"]
        if not onsets or not collisions:
            return None
        return round((min(collisions) - min(onsets)) * 1e3, 3)

    def verdict(self) -> dict:
        """The run's safety verdict: one check per body-region contact and ISO/TS 15066 limit (transient:
        the peak in the first TRANSIENT_WINDOW_S after onset; quasi-static: the largest force after it), one
        per contact whose true external torque passed a joint's collision threshold but that was never
        declared a collision, one per fault. ok: every check passed."""
        checks = []
        collisions = [d["t_s"] for d in self.detections if d["kind"] == "collision"]
        for c in self.contacts:
            if c.limit_transient_N is None or c.onset_s is None:
                continue
            checks.append({"check": f"contact '{c.name}' transient force", "ok": c.peak_force_N <= c.limit_transient_N,
                           "value": round(c.peak_force_N, 3), "limit": c.limit_transient_N, "unit": "N"})
            checks.append({"check": f"contact '{c.name}' quasi-static force",
                           "ok": c.quasi_static_force_N <= c.limit_quasi_static_N,
                           "value": round(c.quasi_static_force_N, 3), "limit": c.limit_quasi_static_N, "unit": "N"})
            if c.over_collision_threshold_s is not None:
                declared = [t for t in collisions if t >= c.onset_s]
                checks.append({"check": f"contact '{c.name}' over a collision threshold declared a collision",
                               "ok": bool(declared), "value": _us(declared[0]) if declared else None,
                               "limit": _us(c.over_collision_threshold_s), "unit": "s"})
        # the firmware's own faults (also one whose event never made it onto an overloaded bus)
        for f in self.internal.get("faults", self.faults):
            checks.append({"check": f"fault {f['code']} joint {f['joint']}", "ok": False, "value": _us(f["t_s"]),
                           "limit": None, "unit": "s"})
        return {"ok": all(ch["ok"] for ch in checks), "checks": checks}

    @property
    def bus_load(self) -> float:
        return self.bus.get("load_mean", 0.0)

    def to_json(self) -> dict:
        """The summary as JSON: times to the microsecond (the bus model's bit time at 1 Mbit/s), forces to the
        millinewton, so no float noise of the tick arithmetic (0.7210000000000005) reaches a reader."""
        return {
            "scenario": self.scenario, "seed": self.seed, "duration_s": self.duration_s, "ticks": self.ticks,
            "frames": self.frames,
            "contacts": [{"link": c.link, "region": c.region, "onset_s": _us(c.onset_s), "release_s": _us(c.release_s),
                          "peak_force_N": round(c.peak_force_N, 3),
                          "quasi_static_force_N": round(c.quasi_static_force_N, 3),
                          "limit_transient_N": c.limit_transient_N, "limit_quasi_static_N": c.limit_quasi_static_N,
                          "in_contact_at_end": c.in_contact_at_end, "name": c.name,
                          "speed_at_onset_m_s": _round(c.speed_at_onset_m_s, 4),
                          "effective_mass_kg": _round(c.effective_mass_kg, 4),
                          "permissible_speed_m_s": _round(c.permissible_speed_m_s, 4),
                          "over_collision_threshold_s": _us(c.over_collision_threshold_s)} for c in self.contacts],
            "detections": [dict(d, t_s=_us(d["t_s"])) for d in self.detections],
            "detection_delay_ms": self.detection_delay_ms,
            "reflex": [[_us(t), state] for t, state in self.reflex],
            "faults": [dict(f, t_s=_us(f["t_s"])) for f in self.faults],
            "injected_faults": self.injected,
            "firmware_internal": self.internal,
            "bus_load": round(self.bus_load, 4),
            "bus": self.bus,
            "verdict": self.verdict(),
            **({"log_epoch_s": self.log_epoch_s} if self.log_epoch_s is not None else {}),
        }


def _round(x: float | None, digits: int) -> float | None:
    return None if x is None else round(x, digits)


def _us(t_s: float | None) -> float | None:
    """A time in seconds rounded to the microsecond (None stays None)."""
    return None if t_s is None else round(t_s, 6)


class RunCollector:
    """A bus tap that keeps what the summary and the plot need."""

    def __init__(self, sc: Scenario, result: RunResult):
        self.sc, self.res = sc, result
        self.ev_id = protocol.codec("TELEM_EVENT").frame_id
        self.ct_id, self.cf_id = protocol.codec("TELEM_CONTACT").frame_id, protocol.codec("TELEM_CONTACT_FORCE").frame_id
        self._contact: dict | None = None  # TELEM_CONTACT waiting for its TELEM_CONTACT_FORCE
        self._contact_sent_s = 0.0  # when that TELEM_CONTACT was sent
        self.tj = {protocol.joint_frame("TELEM_JOINT", j).frame_id: j - 1 for j in range(1, sc.robot.n + 1)}
        self.ts_id = protocol.codec("TELEM_STATE").frame_id
        result.series = {"t_r": [], "r": [], "t_state": [], "state": [], "t_f": [], "force": [], "accel": []}
        self._row: dict[int, float] = {}
        self._accel = False
        self._n = sc.robot.n
        self._want = np.zeros(2048, dtype=np.uint8)  # the IDs it reads, a flag each (canbus.log_pick)
        self._want[list(self.ids)] = 1
        self._picked = np.zeros(0, dtype=np.int64)

    @property
    def ids(self) -> frozenset[int]:
        """The frames it reads (the bus calls it for these only; the frame count comes from the bus)."""
        return frozenset((self.ev_id, self.ts_id, self.ct_id, self.cf_id, *self.tj))

    def frame_rows(self, count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray) -> None:
        """A row-tap batch (TimedBus.add_row_tap, IdealBus.add_row_tap): the frames it reads, as the message tap gets
        them (a row tap makes no event for the bus's compiled runs to stop at)."""
        if self._picked.shape[0] < count:
            self._picked = np.zeros(lgi.shape[0], dtype=np.int64)
        m = log_pick(count, lgi, self._want, self._picked)
        for k in self._picked[:m].tolist():
            fid, flags, _, n = lgi[k, :LG_N + 1].tolist()  # LG_FID, LG_FLAGS, LG_DLC, LG_N
            self(protocol.message(fid, lgd[k, :n].tobytes(), float(lgt[k]), bool(flags & EF_FD)), "")

    def __call__(self, msg: can.Message, sender: str) -> None:
        res = self.res
        if msg.is_error_frame:
            return
        fid = msg.arbitration_id
        try:
            if fid == self.ev_id:
                v = protocol.codec_for_id(fid).decode(msg.data)
                kind = _EVENT.get(v["EVENT"])
                t = round(v["TICK"] * self.sc.dt_s, 6)  # when it happened (the frame may arrive later)
                if kind in ("CONTACT", "COLLISION"):
                    res.detections.append({"t_s": t, "kind": kind.lower(), "joint": v["JOINT"],
                                           "isolated_link": v["ISOLATED_LINK"]})
                elif kind == "ISOLATION" and res.detections:
                    res.detections[-1]["isolated_link"] = max(res.detections[-1]["isolated_link"], v["ISOLATED_LINK"])
                elif kind == "STATE_CHANGE":
                    res.reflex.append([t, _STATE.get(v["STATE"], str(v["STATE"]))])
                elif kind == "FAULT":
                    res.faults.append({"t_s": t, "code": _FAULT.get(v["CODE"], str(v["CODE"])), "joint": v["JOINT"]})
            elif fid == self.ct_id:
                v = protocol.codec_for_id(fid).decode(msg.data)
                if v["REPEAT"]:
                    return  # the episode's identification again, for late listeners
                tick = int(msg.timestamp / self.sc.dt_s + 1e-9)  # sent in the tick it was made
                self._contact = {"identified_link": v["LINK"],
                                 "candidate_links": [k + 1 for k in range(7) if v["CANDIDATES"] >> k & 1],
                                 "contact_point_m": [round(v[f"POINT_{a}"], 4) for a in "XYZ"],
                                 # the instant its force describes (docs/FIRMWARE.md); sent in tick `tick`
                                 "identified_at_s": round((tick - v["AGE"]) * self.sc.dt_s, 6)}
                self._contact_sent_s = tick * self.sc.dt_s
            elif fid == self.cf_id and self._contact is not None:
                v = protocol.codec_for_id(fid).decode(msg.data)
                force = [round(v[f"FORCE_{a}"], 1) for a in "XYZ"]
                ident = dict(self._contact, force_N=force, force_norm_N=round(float(np.linalg.norm(force)), 1),
                             misfit_Nm=round(v["MISFIT"], 2))
                self._contact = None
                # the episode's first detection: the first after the last one identified, before the fit was sent
                done = max((i for i, d in enumerate(res.detections) if "identified_link" in d), default=-1)
                for d in res.detections[done + 1:]:
                    if d["t_s"] <= self._contact_sent_s:
                        d.update(ident)
                        break
            elif fid in self.tj:
                self._row[self.tj[fid]] = protocol.codec_for_id(fid).decode(msg.data)["RESIDUAL"]
                if len(self._row) == self._n:
                    res.series["t_r"].append(msg.timestamp)
                    res.series["r"].append([self._row[j] for j in range(self._n)])
                    res.series["accel"].append(self._accel)
                    self._row = {}
            elif fid == self.ts_id:
                v = protocol.codec_for_id(fid).decode(msg.data)
                self._accel = bool(v["PHASE_ACCEL"])
                res.series["t_state"].append(msg.timestamp)
                res.series["state"].append(v["STATE"])
        except protocol.ProtocolError:
            pass


def run_metadata(sc: Scenario) -> dict[str, str]:
    """What an offline re-run needs to rebuild this run's firmware: the scenario and what was changed."""
    import json
    return {"scenario": str(sc.path) if sc.path else sc.name, "scenario_name": sc.name, "seed": str(sc.seed),
            "overrides": json.dumps(sc.overrides, sort_keys=True), "dt_s": repr(sc.dt_s)}


class ContactWatch:
    """What the verdict needs of each body-region contact beyond its forces: at onset, the contact point's
    speed toward the body and the robot's effective mass along the normal, 1 / (u^T J M^-1 J^T u) with the
    link-side M(q) (ISO/TS 15066 Annex A: in the first milliseconds the joint springs decouple the rotors);
    while it touches, whether the true external torque passed a joint's collision threshold (the
    accelerating phase's, the larger, so that a pass is one whatever the phase was)."""

    def __init__(self, loop: Loop, sc: Scenario):
        import pinocchio as pin
        self._pin = pin
        self.plant = loop.plant
        self.fw = loop.fw
        self.n = sc.robot.n
        self.data = self.plant.model.createData()
        self.items = [(obs, loop.plant.truth[obs.name]) for obs in sc.obstacles if isinstance(obs, BodyRegionContact)]
        self.onset: dict[str, tuple[float, float, float]] = {}
        self.over: dict[str, float] = {}

    def after_tick(self, t_s: float) -> None:
        for obs, tr in self.items:
            if not tr.in_contact:
                continue
            if obs.name not in self.onset:
                self.onset[obs.name] = self._at_onset(obs)
            if obs.name not in self.over:
                thr = P.per_joint(self.fw.pv, "collision_accel_Nm", self.n)
                if any(abs(float(x)) > th for x, th in zip(self.plant.tau_ext_Nm, thr)):
                    self.over[obs.name] = t_s

    def _at_onset(self, obs: BodyRegionContact) -> tuple[float, float, float]:
        pin, model, data = self._pin, self.plant.model, self.data
        q, dq = np.ascontiguousarray(self.plant.q), np.ascontiguousarray(self.plant.dq)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        # eigenpy hands a 6x1 Jacobian (a 1-DoF arm) back as a vector: shape it
        J = np.asarray(pin.getFrameJacobian(model, data, obs.point.frame_id, pin.LOCAL_WORLD_ALIGNED)).reshape(
            6, model.nv)[:3]
        M = np.asarray(pin.crba(model, data, q)).reshape(model.nv, model.nv)
        M = np.triu(M) + np.triu(M, 1).T
        u = obs.normal  # toward the robot: the point approaches the body along -u
        mass = 1.0 / float(u @ J @ np.linalg.solve(M, J.T @ u))
        speed = float(-(J @ dq) @ u)
        return speed, mass, obs.region.permissible_speed_m_s(mass)


def _stamped(msg: can.Message, epoch_s: float) -> can.Message:
    m = copy.copy(msg)
    m.timestamp = epoch_s + msg.timestamp
    return m


def log_rows_to(writer, epoch_s: float):
    """A row tap that writes every frame of the bus's frame log to a python-can writer, stamped epoch_s plus
    its bus time: what a tap of messages writes (canbus.log_messages makes the same messages)."""
    def tap(count: int, lgi: np.ndarray, lgt: np.ndarray, lgd: np.ndarray) -> None:
        for m in log_messages(count, lgi, lgt, lgd):
            m.timestamp = epoch_s + m.timestamp
            writer.on_message_received(m)
    return tap


def run_scenario(sc: Scenario, out: Path | None = None, log: Path | None = None,
                 progress=None, on_tick=None) -> RunResult:
    """Run lockstep to the end; write the MCAP (and a python-can log) and return the summary.
    on_tick(loop, k), if given, after each tick k (campaigns take their per-tick maxima there)."""
    loop = Loop(sc)
    res = RunResult(sc.name, sc.seed, sc.duration_s)
    collector = RunCollector(sc, res)
    rows = hasattr(loop.bus, "add_row_tap")  # either bus: no message nor event per frame, the tick stays rows
    if rows:
        loop.bus.add_row_tap(collector.frame_rows)
    else:
        loop.bus.add_tap(collector, collector.ids)
    meter = loop.bus
    if loop.bus.model == "ideal":
        meter = IdealBusMeter(sc.bus.bitrate, sc.bus.data_bitrate, sc.dt_s)
        if rows:
            loop.bus.add_row_tap(meter.frame_rows)
        else:
            loop.bus.add_tap(meter)
    injector = FaultInjector(loop, sc.faults)
    stats_every = max(1, int(round(sc.bus.stats_period_ms * 1e-3 / sc.dt_s)))
    rec = None
    writer = None
    logged = 0
    try:
        if out is not None:
            rec = RecorderProcess(out, sc.robot.n, sc.firmware_params, metadata=run_metadata(sc),
                                  scene=Scene3D(sc.robot, sc.obstacles, sc.forces))
            if rows:
                loop.bus.add_row_tap(rec.frame_rows)  # no python-can message per frame in this process
            else:
                loop.bus.add_tap(lambda m, s: rec.frame(m))
        if log is not None:
            # stamped from the wall clock, as a capture is (can-utils' log2asc and friends expect epochs)
            res.log_epoch_s = log_epoch_s()
            writer = log_writer(log, res.log_epoch_s)
            if rows:  # a row tap: the loop stays on its row path; the messages are made here, for the writer
                loop.bus.add_row_tap(log_rows_to(writer, res.log_epoch_s))
            else:
                loop.bus.add_tap(lambda m, s: writer.on_message_received(_stamped(m, res.log_epoch_s)))
        ticks = int(math.floor(sc.duration_s / sc.dt_s + 1e-9))
        watch = ContactWatch(loop, sc)
        truths = list(loop.plant.truth.values())
        forces = {c.name: [] for c in truths}
        for k in range(ticks):
            injector.before_tick(k * sc.dt_s)
            loop.tick()
            t = loop.t_s
            for c in truths:
                forces[c.name].append(c.force_mag_N)
            watch.after_tick(t)
            if on_tick is not None:
                on_tick(loop, k)
            if rec is not None:
                rec.truth(t, loop.plant.tau_ext_Nm, truths, loop.plant.q)
                while logged < len(injector.log):
                    rec.injected_fault(injector.log[logged])
                    logged += 1
                if (k + 1) % stats_every == 0:
                    rec.bus_stats(t, dict(model=loop.bus.model, **meter.window_stats(k + 1 - stats_every, k + 1)))
            if progress is not None and k % 100 == 0:
                progress(k, ticks)
        res.ticks = ticks
        res.frames = loop.bus.delivered
        res.series["t_f"] = [(k + 1) * sc.dt_s for k in range(ticks)]
        res.series["force"] = forces
    finally:
        if rec is not None:
            rec.close()
        if writer is not None:
            writer.stop()
    res.bus = meter.stats(sc.duration_s)
    res.injected = injector.summary()
    fw = loop.fw
    seen = {(f["code"], f["joint"]) for f in res.faults}
    res.internal = {
        "state": fw.state.name, "fault_code": fw.fault_code.name, "fault_joint": fw.fault_joint,
        "faults": [{"t_s": round(t * sc.dt_s, 6), "code": label.split(":", 1)[1], "joint": j}
                   for t, label, j, _ in fw.events if label.startswith("fault:")],
        "frames_late": fw.counters["frames_late"],
        # host requests the firmware served, and those it dropped unanswered (E2E: CRC, exact repeat; length)
        "contact_escalations": fw.counters["contact_escalations"],  # contacts declared collisions by their duration
        "host_requests": fw.counters["host_requests"],
        "host_dropped": {"crc": fw.counters["host_e2e_crc"], "repeated": fw.counters["host_e2e_repeated"],
                         "malformed": fw.counters["host_malformed"]},
        "brakes_engaged": [bool(m.brake) for m in loop.elec.mods]}  # the modules' drivers (ground truth)
    res.internal["faults_not_seen_on_bus"] = sum(1 for f in res.internal["faults"] if (f["code"], f["joint"]) not in seen)
    for obs in sc.obstacles + sc.forces:
        tr = loop.plant.truth[obs.name]
        region = getattr(obs, "region", None)
        # a contact that still touches when the run ends was not released, whatever bounces came before
        rep = ContactReport(obs.name, tr.link, region.key if region else None, tr.onset_s,
                            None if tr.in_contact else tr.release_s, tr.peak_force_N,
                            in_contact_at_end=tr.in_contact, force_at_end_N=tr.force_mag_N)
        if tr.onset_s is not None:
            f = np.array(forces[obs.name])
            t = np.array(res.series["t_f"])
            late = f[t >= tr.onset_s + TRANSIENT_WINDOW_S]
            rep.quasi_static_force_N = float(late.max()) if late.size else 0.0
            early = f[(t >= tr.onset_s) & (t < tr.onset_s + TRANSIENT_WINDOW_S)]
            rep.peak_force_N = float(early.max()) if early.size else tr.peak_force_N
        if isinstance(obs, BodyRegionContact):
            rep.limit_transient_N = region.force_transient_N
            rep.limit_quasi_static_N = region.force_qs_N
            rep.transient_allowed = region.transient_allowed
            if obs.name in watch.onset:
                rep.speed_at_onset_m_s, rep.effective_mass_kg, rep.permissible_speed_m_s = watch.onset[obs.name]
            rep.over_collision_threshold_s = watch.over.get(obs.name)
        res.contacts.append(rep)
    return res
