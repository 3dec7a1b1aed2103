"""Campaigns: many lockstep runs of one scenario over grid and random axes, on a local process pool or a
Dask cluster, one result row per run.

A spec (TOML) names a base scenario and axes over its `--set` keys:

    scenario = "hand_impact"   # a shipped name or a path (relative to the spec)
    runs = 40                  # random draws per grid point (with [grid] only: omit it, or the grid's size)
    seed = 1                   # the campaign's seed for the draws
    [grid]                     # every combination
    "obstacle.1.region" = ["hand", "chest", "face"]
    [random]                   # one draw per run: uniform = [lo, hi], normal = [mean, sigma], choice = [...]
    "v_max_rad_s_j1" = { uniform = [0.5, 2.0] }

Run i takes grid point i // runs and draw i % runs; its draws come from a generator seeded with
(seed, i), so each run is the same whatever executes it and in whatever order. Every run's scenario is
loaded (and so checked as a file is) before the first one starts.

Results: each completed run is appended to DIR/runs.jsonl (one JSON row a line, flushed: a kill loses
at most the runs in flight) and DIR/results.parquet is rewritten from it, atomically, as rows come in
and at the end. The same command on the same DIR resumes where it stopped.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arm_description import ConfigError
from joint_firmware import params as fw_params

from . import scenario as scn

SPEC_KEYS = {"scenario", "description", "runs", "seed", "set", "grid", "random"}
DISTRIBUTIONS = ("uniform", "normal", "choice")
FREE_AFTER_RELEASE_S = 0.2  # a residual this long after a release still belongs to the contact
THRESHOLDS = ("contact_nominal_Nm", "collision_nominal_Nm", "contact_accel_Nm", "collision_accel_Nm")


@dataclass(frozen=True)
class Spec:
    path: Path
    scenario: str
    runs: int  # draws per grid point
    seed: int
    grid: dict  # key -> list of values
    random: dict  # key -> (distribution, parameters)
    digest: str  # of the spec's text: a results folder belongs to one spec
    fixed: dict = None  # key -> value, the same in every run ([set])

    @property
    def grid_points(self) -> list[dict]:
        keys = list(self.grid)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(self.grid[k] for k in keys))]

    @property
    def total(self) -> int:
        return len(self.grid_points) * self.runs

    def axes(self) -> list[str]:
        return list(self.grid) + [k for k in self.random if k not in self.grid]

    def overrides(self, i: int) -> dict[str, str]:
        """Run i's --set values ([set], grid point i // runs, draw i % runs)."""
        values = dict(self.fixed or {})
        values.update(self.grid_points[i // self.runs])
        rng = np.random.default_rng([self.seed, i])
        for key, (dist, p) in self.random.items():
            if dist == "uniform":
                values[key] = float(rng.uniform(p[0], p[1]))
            elif dist == "normal":
                values[key] = float(rng.normal(p[0], p[1]))
            else:
                values[key] = p[int(rng.integers(len(p)))]
        return {k: _as_set(v) for k, v in values.items()}

    def base_path(self) -> str:
        p = Path(self.scenario)
        if p.suffix == ".toml" and not p.is_absolute():
            p = self.path.parent / p
        return str(p) if p.suffix == ".toml" else self.scenario


def _as_set(v) -> str:
    """A spec value as --set text (a TOML value; strings bare, as --set reads them)."""
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_as_set(x) if not isinstance(x, str) else json.dumps(x) for x in v) + "]"
    return repr(v)


def load_spec(path: Path | str) -> Spec:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(path, "", None, f"a readable campaign spec ({e.strerror})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "", None, f"valid TOML ({e})") from None
    for k in doc:
        if k not in SPEC_KEYS:
            raise ConfigError(path, k, doc[k], f"one of the keys {', '.join(sorted(SPEC_KEYS))}")
    base = doc.get("scenario")
    if not isinstance(base, str) or not base:
        raise ConfigError(path, "scenario", base, "a shipped scenario's name or a scenario file (this key is required)")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 32:
        raise ConfigError(path, "seed", seed, "an integer in [0, 4294967295]")
    fixed = doc.get("set", {})
    if not isinstance(fixed, dict):
        raise ConfigError(path, "set", fixed, "a table of KEY = value set in every run")
    grid = doc.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError(path, "grid", grid, "a table of KEY = [values]")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(path, f"grid.{k}", v, "a non-empty list of values")
        if k in fixed:
            raise ConfigError(path, f"grid.{k}", v, "a key that is not also in [set]")
    rnd = {}
    table = doc.get("random", {})
    if not isinstance(table, dict):
        raise ConfigError(path, "random", table, "a table of KEY = { uniform = [lo, hi] } (or normal, choice)")
    for k, v in table.items():
        if k in grid or k in fixed:
            raise ConfigError(path, f"random.{k}", v, "a key that is not also a grid axis or in [set]")
        if not isinstance(v, dict) or len(v) != 1 or next(iter(v)) not in DISTRIBUTIONS:
            raise ConfigError(path, f"random.{k}", v, "one of { uniform = [lo, hi] }, { normal = [mean, sigma] }, "
                                                      "{ choice = [values] }")
        (dist, p), = v.items()
        numeric = isinstance(p, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)
        if dist == "uniform" and not (numeric and len(p) == 2 and p[0] <= p[1]):
            raise ConfigError(path, f"random.{k}.uniform", p, "[lo, hi] with lo <= hi")
        if dist == "normal" and not (numeric and len(p) == 2 and p[1] >= 0):
            raise ConfigError(path, f"random.{k}.normal", p, "[mean, sigma] with sigma >= 0")
        if dist == "choice" and not (isinstance(p, list) and p):
            raise ConfigError(path, f"random.{k}.choice", p, "a non-empty list of values")
        rnd[k] = (dist, p)
    points = math.prod(len(v) for v in grid.values())
    runs = doc.get("runs")
    if rnd:
        if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
            raise ConfigError(path, "runs", runs, "a whole number >= 1 of random draws per grid point")
    else:
        if runs is not None and runs != points:
            raise ConfigError(path, "runs", runs, f"omitted, or the grid's size ({points}) when there is no [random]")
        runs = 1
    return Spec(path, base, runs, seed, grid, rnd, hashlib.sha256(text.encode()).hexdigest()[:16], fixed)


def check(spec: Spec) -> None:
    """Every run's scenario loads: an unknown key or a bad value is refused before any run."""
    for i in range(spec.total):
        over = spec.overrides(i)
        try:
            scn.load(spec.base_path(), over)
        except ConfigError as e:
            where = f"run {i} ({', '.join(f'{k}={v}' for k, v in over.items())})"
            if e.path == "--set":
                section = "grid" if e.key in spec.grid else ("random" if e.key in spec.random else "set")
                raise ConfigError(spec.path, f"{section}.{e.key}", e.value, f"{e.allowed} [{where}]") from None
            raise ConfigError(spec.path, "scenario", spec.scenario, f"a scenario that loads: {e} [{where}]") from None


# ---- one run (in a worker process)

def run_one(spec: Spec, i: int) -> dict:
    """Run i of the campaign, as a result row. Never raises: a failure is a row with its error."""
    over = spec.overrides(i)
    row = {"run": i, **{k: _cell(v) for k, v in over.items() if k not in (spec.fixed or {})}, "error": None}
    try:
        sc = scn.load(spec.base_path(), over)
        row["seed"] = sc.seed
        row.update(_measure(sc))
    except Exception as e:  # a failed run is data, never a lost campaign
        row["error"] = f"{type(e).__name__}: {e}"
    return row


def _cell(v: str):
    """A --set value back to a table cell (a number where it is one)."""
    try:
        return float(v) if ("." in v or "e" in v.lower()) else int(v)
    except ValueError:
        return v


def _measure(sc) -> dict:
    from .run import run_scenario
    n = sc.robot.n
    free = np.zeros((2, n))  # nothing touching: constant velocity or standstill (0), accelerating (1)
    touching = np.zeros(n)
    dt = sc.dt_s
    state = {"last_touch": -math.inf, "flags": [], "worst": (0.0, 0, None, None)}
    values = fw_params.defaults(n)
    values.update(sc.firmware_params)
    contact_thr = np.array([fw_params.per_joint(values, name, n) for name in ("contact_nominal_Nm", "contact_accel_Nm")])

    def on_tick(loop, k):
        t = (k + 1) * dt
        if any(tr.in_contact for tr in loop.plant.truth.values()):
            state["last_touch"] = t
            np.maximum(touching, np.abs(loop.fw.r), out=touching)
            state["flags"].append(True)
        elif t - state["last_touch"] > FREE_AFTER_RELEASE_S:
            phase = 1 if loop.fw.accelerating else 0
            r = np.abs(loop.fw.r)
            np.maximum(free[phase], r, out=free[phase])
            ratio = r / contact_thr[phase]
            j = int(np.argmax(ratio))
            if ratio[j] > state["worst"][0]:  # the closest free motion came to a contact: where and when
                state["worst"] = (float(ratio[j]), j + 1, t, loop.plant.q.copy())
            state["flags"].append(False)
        else:
            state["flags"].append(True)

    res = run_scenario(sc, on_tick=on_tick)
    flags = state["flags"]
    false_alarms = 0
    for d in res.detections:
        if d["kind"] in ("contact", "collision"):
            k = min(len(flags) - 1, max(0, int(round(d["t_s"] / dt)) - 1))
            false_alarms += not flags[k]
    body = [c for c in res.contacts if c.region is not None]
    c = body[0] if body else None
    collisions = [d for d in res.detections if d["kind"] == "collision"]
    after = [d for d in collisions if c is not None and c.onset_s is not None and d["t_s"] >= c.onset_s]
    row = {
        "verdict_ok": bool(res.verdict()["ok"]),
        "contact_link": c.link if c else None, "contact_region": c.region if c else None,
        "onset_s": round(c.onset_s, 6) if c and c.onset_s is not None else None,
        "speed_at_onset_m_s": c.speed_at_onset_m_s if c else None,
        "peak_force_N": c.peak_force_N if c else None, "limit_transient_N": c.limit_transient_N if c else None,
        "quasi_static_force_N": c.quasi_static_force_N if c else None,
        "limit_quasi_static_N": c.limit_quasi_static_N if c else None,
        "detected": bool(after),
        "delay_ms": round((after[0]["t_s"] - c.onset_s) * 1e3, 3) if after else None,
        "isolated_link": after[0]["isolated_link"] if after else None,
        "false_alarms": int(false_alarms),
        "faults": len(res.faults),
        "sim_s": float(sc.duration_s),
        "free_s": float(dt * (len(flags) - sum(flags))),  # simulated time with nothing touching
    }
    row.update(_identification(sc, res, c))
    ratio, joint, t_worst, q_worst = state["worst"]
    row.update(worst_free_ratio=ratio, worst_free_joint=joint or None,
               worst_free_t_s=round(t_worst, 6) if t_worst is not None else None,
               worst_free_q_deg=[round(float(x), 3) for x in np.rad2deg(q_worst)] if q_worst is not None else None)
    for j in range(n):
        row[f"max_r_free_Nm_j{j + 1}"] = float(free[:, j].max())
        row[f"max_r_free_nominal_Nm_j{j + 1}"] = float(free[0, j])  # the phases the thresholds distinguish
        row[f"max_r_free_accel_Nm_j{j + 1}"] = float(free[1, j])
        row[f"max_r_contact_Nm_j{j + 1}"] = float(touching[j]) if c is not None and c.onset_s is not None else None
        for name in THRESHOLDS:
            row[f"{name}_j{j + 1}"] = float(values[f"{name}_j{j + 1}"])
    return row


def _identification(sc, res, c) -> dict:
    """The firmware's identification of the body contact against the truth: the link, whether the candidate set
    holds the true link, the contact point's distance from the true one (in the link's frame, when the link is
    right) and the force magnitude against the true force at the instant the firmware says its force
    describes (identified_at_s: TELEM_CONTACT's AGE, docs/FIRMWARE.md)."""
    out = dict.fromkeys(("identified_link", "identified_ok", "candidates_ok", "candidate_links", "point_error_m",
                         "force_id_N", "force_true_N", "force_error_rel"))
    ident = [d for d in res.detections if "identified_link" in d and c is not None and c.onset_s is not None
             and d["t_s"] >= c.onset_s]
    if not ident:
        return out
    d = ident[0]
    out.update(identified_link=d["identified_link"], identified_ok=d["identified_link"] == c.link,
               candidates_ok=c.link in d["candidate_links"], candidate_links=list(d["candidate_links"]),
               force_id_N=d["force_norm_N"])
    obs = next((o for o in sc.obstacles if o.name == c.name), None)
    if out["identified_ok"] and obs is not None:
        out["point_error_m"] = float(np.linalg.norm(np.asarray(d["contact_point_m"]) - np.asarray(obs.point.offset_m)))
    forces = res.series.get("force", {}).get(c.name)
    k = int(round(d["identified_at_s"] / sc.dt_s)) - 1  # the plant's force after tick k is at (k + 1) dt
    if forces and 0 <= k < len(forces):
        out["force_true_N"] = float(forces[k])
        if forces[k] > 0:
            out["force_error_rel"] = abs(d["force_norm_N"] - forces[k]) / forces[k]
    return out


# ---- the campaign

class Journal:
    """DIR/runs.jsonl, one row a line, and DIR/campaign.json naming the spec the folder belongs to."""

    def __init__(self, out: Path, spec: Spec):
        self.out = Path(out)
        self.path = self.out / "runs.jsonl"
        self.meta = self.out / "campaign.json"
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            if self.meta.exists():
                got = json.loads(self.meta.read_text(encoding="utf-8"))
                if got.get("spec_digest") != spec.digest:
                    raise ConfigError("--out", str(out), None,
                                      f"an empty folder or one of this campaign's (it holds the results of "
                                      f"{got.get('spec', 'another spec')})")
            else:
                self.meta.write_text(json.dumps({"spec": str(spec.path), "spec_digest": spec.digest,
                                                 "scenario": spec.base_path(), "axes": spec.axes(),
                                                 "set": {k: _as_set(v) for k, v in (spec.fixed or {}).items()},
                                                 "runs": spec.total}, indent=1), encoding="utf-8")
        except (OSError, ValueError) as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError("--out", str(out), None, f"a folder that can be written ({e})") from None

    def rows(self) -> list[dict]:
        """The rows written so far; a line cut off by a kill is skipped (that run runs again)."""
        rows = {}
        try:
            lines = self.path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            return []
        for line in lines:
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if isinstance(row, dict) and isinstance(row.get("run"), int):
                rows[row["run"]] = row
        return [rows[k] for k in sorted(rows)]

    def append(self, row: dict) -> None:
        with open(self.path, "a+b") as f:  # appends go to the end whatever is read
            if f.seek(0, os.SEEK_END):
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    f.write(b"\n")  # a line a kill cut off stays on its own line, skipped
            f.write((json.dumps(row, default=float) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())


def write_parquet(rows: list[dict], columns: list[str], path: Path) -> None:
    """results.parquet from the rows, replaced atomically (a reader sees the old table or the new)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    cols = columns + sorted({k for r in rows for k in r} - set(columns))
    arrays = {}
    for c in cols:
        values = [r.get(c) for r in rows]
        try:
            arrays[c] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # an axis of mixed kinds (choice = [3, "x"]): as text
            arrays[c] = pa.array([None if v is None else str(v) for v in values])
    table = pa.table(arrays)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def columns(spec: Spec) -> list[str]:
    return ["run", *spec.axes(), "seed", "error", "verdict_ok", "contact_link", "contact_region", "onset_s",
            "speed_at_onset_m_s", "peak_force_N", "limit_transient_N", "quasi_static_force_N", "limit_quasi_static_N",
            "detected", "delay_ms", "isolated_link", "identified_link", "identified_ok", "candidates_ok",
            "candidate_links", "point_error_m", "force_id_N", "force_true_N", "force_error_rel", "false_alarms",
            "faults", "sim_s", "free_s", "worst_free_ratio", "worst_free_joint", "worst_free_t_s", "worst_free_q_deg"]


def run_campaign(spec: Spec, out: Path, workers: int | None = None, scheduler: str | None = None,
                 local_dask: bool = False, progress=None) -> dict:
    """Run every run not yet in DIR (workers: processes, default one per core; 0: in this process);
    returns {"total", "done_before", "ran", "failed"}."""
    check(spec)
    journal = Journal(out, spec)
    done = {r["run"] for r in journal.rows()}
    todo = [i for i in range(spec.total) if i not in done]
    parquet = Path(out) / "results.parquet"
    cols = columns(spec)
    summary = {"total": spec.total, "done_before": len(done), "ran": 0, "failed": 0}
    if progress is not None:
        progress(len(done), spec.total, 0)
    last_write = 0.0
    failed = sum(1 for r in journal.rows() if r.get("error"))

    def completed(row: dict) -> None:
        nonlocal last_write, failed
        journal.append(row)
        summary["ran"] += 1
        if row.get("error"):
            summary["failed"] += 1
            failed += 1
        if progress is not None:
            progress(len(done) + summary["ran"], spec.total, failed)
        if time.monotonic() - last_write > 2.0:
            write_parquet(journal.rows(), cols, parquet)
            last_write = time.monotonic()

    try:
        if todo:
            if scheduler or local_dask:
                _run_dask(spec, todo, completed, workers, scheduler)
            elif workers == 0:  # in this process, one after the other (debugging, profiling)
                for i in todo:
                    completed(run_one(spec, i))
            else:
                _run_pool(spec, todo, completed, workers)
    finally:
        write_parquet(journal.rows(), cols, parquet)
    return summary


def _run_pool(spec: Spec, todo: list[int], completed, workers: int | None) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    n = workers or os.cpu_count() or 1
    # spawn: a worker starts clean (no threads of this process, kernels loaded from the cache); it ignores
    # Ctrl-C, which is this process's to handle (the runs in flight are dropped, the journal stays whole)
    pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_start)
    pending = set()
    it = iter(todo)
    try:
        for i in itertools.islice(it, 2 * n):
            pending.add(pool.submit(run_one, spec, i))
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                completed(f.result())
                nxt = next(it, None)
                if nxt is not None:
                    pending.add(pool.submit(run_one, spec, nxt))
    except BaseException:
        in_flight = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in in_flight:  # the runs in flight are not waited for
            proc.terminate()
        raise
    pool.shutdown()


def _worker_start() -> None:
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_dask(spec: Spec, todo: list[int], completed, workers: int | None, scheduler: str | None) -> None:
    from distributed import Client, LocalCluster, as_completed
    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, ValueError) as e:  # unreachable, or not an address
            raise ConfigError("--scheduler", scheduler, None, f"a reachable Dask scheduler, tcp://HOST:PORT ({e})") from None
    else:  # a local cluster on this machine only
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None)
        client = Client(cluster)
    try:
        futures = [client.submit(run_one, spec, i, pure=False) for i in todo]
        for f in as_completed(futures):
            completed(f.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
