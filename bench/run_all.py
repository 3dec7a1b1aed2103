"""`make bench`: every bench/bench_*.py in turn, their output gathered into docs/BENCHMARKS.md.

Run: .venv/bin/python bench/run_all.py > docs/BENCHMARKS.md
Each section is one script: the first paragraph of its docstring (what it measures, against what) and
what it printed, as it printed it. A script that fails is reported as failed, with its last error line.
"""
from __future__ import annotations

import ast
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def describe(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    return doc.split("\n\n", 1)[0].replace("\n", " ")


def main() -> int:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip() or "unknown"
    print("# Benchmarks")
    print()
    print(f"Written by `make bench` on {time.strftime('%Y-%m-%d %H:%M')} UTC at commit {commit}, on "
          f"{platform.machine()} with {os.cpu_count()} cores, Python {platform.python_version()}. "
          "Every figure is from this one run; comparisons are ratios measured interleaved in it (this "
          "shared VM's speed drifts by up to 2x over minutes). Each section names its script: run it "
          "alone to see more, its docstring says what is measured and against which target.")
    failed = 0
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"\n## {script.stem}\n\n{describe(script)}\n")
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=HERE.parent)
        took = time.perf_counter() - t0
        if p.returncode != 0:
            failed += 1
            last = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
            print(f"FAILED (exit {p.returncode}): {last}")
            continue
        print("```")
        print(p.stdout.rstrip())
        print("```")
        print(f"\n({took:.0f} s)")
        sys.stdout.flush()
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
