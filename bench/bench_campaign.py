"""Campaign throughput (issue 18): runs per minute of the shipped impact grid with 1 and 2 workers, and the
Dask executor's overhead per run against the process pool.

Run: .venv/bin/python bench/bench_campaign.py
A sample of hil_sim/campaigns/impact_grid.toml (every 45th of its 1080 runs: 24 runs spread over its links,
regions, speeds and seeds, each a 3.5 s hand_impact-based run) is executed by the campaign's own executors
(`_run_pool` with 1 and 2 spawned workers; a local Dask cluster of 2 worker processes on 127.0.0.1), in two
interleaved rounds; each figure is the best round. The executors' start (spawning, loading the kernel
cache, the cluster's start) is inside the wall time, as a user pays it; the Dask overhead per run is
(Dask wall - pool wall) / runs at 2 workers.
"""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path

from hil_sim import campaign

SPEC = Path(__file__).resolve().parents[1] / "hil_sim" / "campaigns" / "impact_grid.toml"
STRIDE = 45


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
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
          f"{len(todo)} of the impact grid's {spec.total} runs")
    best = {}
    for _ in range(2):
        for name, executor, workers in (("pool, 1 worker", campaign._run_pool, 1),
                                        ("pool, 2 workers", campaign._run_pool, 2),
                                        ("dask local, 2 workers", campaign._run_dask, 2)):
            took = timed(executor, spec, todo, workers)
            best[name] = min(best.get(name, float("inf")), took)
    for name, took in best.items():
        print(f"{name:24s} {took:6.1f} s wall   {len(todo) / took * 60:6.1f} runs/min")
    print(f"scaling, 2 workers over 1: {best['pool, 1 worker'] / best['pool, 2 workers']:.2f}x")
    over = (best["dask local, 2 workers"] - best["pool, 2 workers"]) / len(todo)
    print(f"Dask overhead per run against the pool (2 workers): {over * 1e3:+.0f} ms")
    print(f"the whole grid at the 2-worker pool's rate: {spec.total / (len(todo) / best['pool, 2 workers']) / 60:.1f} "
          f"min")


if __name__ == "__main__":
    main()
