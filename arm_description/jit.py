"""The one place that configures numba for the project's compiled kernels.

Every kernel module imports `njit` from here. Kernels are written in numba's
subset of Python, so `NUMBA_DISABLE_JIT=1` runs the same source as plain
Python (slow, but the reference the compiled code is checked against).

Cache: numba caches each compiled function next to a key of its own file's
timestamp, and does not see an edit in a function it calls from another
module (numba issue #1833). So the cache directory is keyed here by a hash of
every kernel module's source (any file of the three packages that imports this
module), the DBC, the numba/numpy/Python versions, the compile flags and the
checkout's location: an edit anywhere in the compiled path gives a new, empty
directory and a fresh compile, never stale code. The directory lives in the user's cache
(`$JCS_CACHE_DIR`, else `$XDG_CACHE_HOME` or `~/.cache`, then
`joint-collision-sim/`), never in the source tree.

`ensure_compiled(warm)` prints "compiling simulation kernels, first run only
..." on stderr when the current hash has no complete cache yet, runs `warm`
(which calls every kernel once with its configuration-time types) and marks
the directory complete.
"""
from __future__ import annotations

import atexit
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parent.parent
_PACKAGES = ("arm_description", "joint_firmware", "hil_sim")
_MARK = "from arm_description.jit import njit"
_KEEP_OLD = 4  # cache directories of earlier sources kept (another checkout may still use one)


def _kernel_sources() -> list[Path]:
    files = [Path(__file__).resolve()]
    for pkg in _PACKAGES:
        for p in sorted((_ROOT / pkg).rglob("*.py")):
            try:
                if _MARK in p.read_text(encoding="utf-8"):
                    files.append(p)
            except OSError:
                continue
    dbc = _ROOT / "joint_firmware" / "protocol.dbc"
    if dbc.exists():
        files.append(dbc)
    return files


def source_hash() -> str:
    """Hash of everything a compiled kernel's code depends on."""
    import numpy

    h = hashlib.sha256()
    # the checkout's own place too: numba's cache entries are stamped with each source file's path and
    # mtime, so another checkout of the same sources would find this directory "complete" and recompile
    # silently; each checkout has its own directory (and a fresh clone shows its one compile)
    h.update(str(_ROOT).encode())
    for p in _kernel_sources():
        h.update(str(p.relative_to(_ROOT)).encode())
        h.update(p.read_bytes())
    try:
        from importlib.metadata import version
        nb = version("numba")
    except Exception:  # not installed: the import below fails with its own message
        nb = "?"
    flags = ",".join(f"{k}={os.environ.get(k, '')}" for k in ("NUMBA_BOUNDSCHECK", "NUMBA_OPT", "NUMBA_FASTMATH"))
    h.update(f"{nb}|{numpy.__version__}|{platform.python_version()}|{platform.machine()}|{flags}".encode())
    return h.hexdigest()[:16]


def _cache_root() -> Path:
    base = os.environ.get("JCS_CACHE_DIR")
    if base:
        return Path(base)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "joint-collision-sim"


SOURCE_HASH = source_hash()
CACHE_DIR = _cache_root() / f"numba-{SOURCE_HASH}"
# before numba is imported: numba reads its configuration from the environment once
os.environ["NUMBA_CACHE_DIR"] = str(CACHE_DIR)
DISABLED = os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0")

import numba  # noqa: E402

numba.config.CACHE_DIR = str(CACHE_DIR)


def njit(fn=None, **kw):
    """numba.njit with the project's settings: cached, no fastmath (results must match plain Python
    to the last bit), error_model numpy (a division by zero gives inf/nan as in numpy, never raises)."""
    opts = dict(cache=True, fastmath=False, error_model="numpy", nogil=True)
    opts.update(kw)
    if fn is None:
        return lambda f: numba.njit(**opts)(f)
    return numba.njit(**opts)(fn)


def _prune_old() -> None:
    root = CACHE_DIR.parent
    try:
        old = sorted((p for p in root.glob("numba-*") if p != CACHE_DIR), key=lambda p: p.stat().st_mtime)
    except OSError:
        return
    for p in old[:-_KEEP_OLD] if len(old) > _KEEP_OLD else []:
        shutil.rmtree(p, ignore_errors=True)


def _compiled_in_this_process() -> bool:
    """Whether a kernel of the three packages was compiled here rather than loaded from the cache (numba
    counts each signature's cache misses; a slow load on a busy machine is no compile)."""
    from numba.core.dispatcher import Dispatcher

    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] in _PACKAGES and mod is not None:
            for v in list(vars(mod).values()):
                if isinstance(v, Dispatcher) and v.stats.cache_misses:
                    return True
    return False


def _say_if_compiled(stream) -> None:
    if _compiled_in_this_process():
        print("compiled simulation kernels again during this run (a source file's timestamp changed); the "
              "next run loads them from the cache", file=stream or sys.stderr, flush=True)


def ensure_compiled(warm, stream=None, split=None, preload: bool = True) -> float | None:
    """Compile (or load) every kernel before the first tick; say so when it is a compile.

    preload False, for runs that are not paced by a clock (`hil-sim run`, a re-run): on a complete cache
    nothing is loaded here, numba loads each kernel at its first call (a run calls 15 of the 46 signatures
    the warm-up loads: 0.35 to 0.45 s less at every start, measured 2026-12-22); a recompile that a source's
    changed timestamp makes numba do inside the run is said when the process ends.

    split: (warm_here, child_code) to compile on two cores: a child process runs child_code (warming the
    other part into the same cache) while this one runs warm_here; then warm() loads it all (and compiles
    whatever the child did not, if it failed). numba writes each cache file to a temporary name first, so
    two processes may write the same one. Returns the seconds the compile took, or None when the cache was
    complete (or the JIT is off).
    """
    if DISABLED:
        return None
    mark = CACHE_DIR / "complete"
    if mark.exists() and not preload:
        atexit.register(_say_if_compiled, stream)
        return None
    if mark.exists():
        t0 = time.perf_counter()
        warm()  # loads from the cache: well under a second
        dt = time.perf_counter() - t0
        if _compiled_in_this_process():  # numba found a source's timestamp changed (a checkout, a touch)
            print(f"compiled simulation kernels again (a source file's timestamp changed) in {dt:.0f} s",
                  file=stream or sys.stderr, flush=True)
            return dt
        return None
    stream = stream or sys.stderr
    print("compiling simulation kernels, first run only ...", end="", file=stream, flush=True)
    t0 = time.perf_counter()
    if split is not None and (os.cpu_count() or 1) > 1:
        warm_here, child_code = split
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(Path(__file__).resolve().parent.parent), *filter(None, [os.environ.get("PYTHONPATH")])]))
        child = subprocess.Popen([sys.executable, "-c", child_code], env=env, stdin=subprocess.DEVNULL,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            warm_here()
        finally:
            try:
                child.wait(timeout=600)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
    warm()
    dt = time.perf_counter() - t0
    print(f" done in {dt:.0f} s", file=stream, flush=True)
    try:
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        mark.write_text(f"{SOURCE_HASH}\n")
        _prune_old()
    except OSError:
        pass  # a read-only cache: compiles again next time, still correct
    return dt
