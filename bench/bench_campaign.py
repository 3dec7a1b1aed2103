"""Campaign throughput (issue 18): runs per minute of the shipped impact grid with 1 and 2 workers, and the
Dask executor's overhead per run against the process pool.

Run: .venv/bin/python bench/bench_campaign.py
A sample of hil_sim/campaigns/impact_grid.toml (every 20th of its 1080 runs: 54 runs spread over its links,
regions, speeds and seeds, each a 3.5 s hand_impact-based run) and its first 2 runs are executed by the
campaign's own executors (`_run_pool` with 1 and 2 spawned workers; a local Dask cluster of 2 worker
processes on 127.0.0.1), in two interleaved rounds; each figure is the best round. Each executor's start
(spawning, loading the kernel cache, the cluster's start) is in its wall time, as a user pays it; the
per-run figure is (wall of 54 - wall of 2) / 52, the start what remains of the 2-run wall. The Dask
overhead per run is the difference of the per-run figures at 2 workers.
"""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path

from hil_sim import campaign

SPEC = Path(__file__).resolve().parents[1] / "hil_sim" / "campaigns" / "impact_grid.toml"
STRIDE = 20


def timed(executor, spec, todo, workers: int) -> float:
    rows = []
    t0 = time.perf_counter()
    executor(spec, todo, rows.append, workers, *(() if executor is campaign._run_pool else (None,)))
    took = time.perf_counter() - t0
    failed = [r for r in rows if r.get("error")]
    assert len(rows) == len(todo) and not failed, failed[:1]
    return took


def main() -> None:
    spec = campaign.load_spec(SPEC)
    todo = list(range(0, spec.total, STRIDE))
    small = todo[:2]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{len(todo)} of the impact grid's {spec.total} runs")
    best = {}
    for _ in range(2):
        for name, executor, workers in (("pool, 1 worker", campaign._run_pool, 1),
                                        ("pool, 2 workers", campaign._run_pool, 2),
                                        ("dask local, 2 workers", campaign._run_dask, 2)):
            for size, runs in (("small", small), ("big", todo)):
                took = timed(executor, spec, runs, workers)
                best[name, size] = min(best.get((name, size), float("inf")), took)
    per_run = {}
    for name in ("pool, 1 worker", "pool, 2 workers", "dask local, 2 workers"):
        big, small_t = best[name, "big"], best[name, "small"]
        per_run[name] = (big - small_t) / (len(todo) - len(small))
        start = small_t - len(small) * per_run[name]
        print(f"{name:24s} {len(todo)} runs {big:6.1f} s wall, {60 / per_run[name]:6.1f} runs/min after a start of "
              f"{start:4.1f} s")
    print(f"scaling, 2 workers over 1 (runs/min): {per_run['pool, 1 worker'] / per_run['pool, 2 workers']:.2f}x")
    over = per_run["dask local, 2 workers"] - per_run["pool, 2 workers"]
    print(f"Dask overhead per run against the pool (2 workers): {over * 1e3:+.0f} ms")
    print(f"the whole grid ({spec.total} runs) at the 2-worker pool's rate: {spec.total * per_run['pool, 2 workers'] / 60:.1f} min")


if __name__ == "__main__":
    main()
