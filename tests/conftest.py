"""Suite-wide settings: compiled kernels run with bounds checking (an index error raises instead of
reading past an array), set before numba is first imported; subprocesses inherit it.

The kernels are compiled (or loaded) once before any test, by the main pytest process: on two cores
when the cache is empty (hil_sim.warmup.ensure), so no test pays the compile and, under pytest-xdist
(`-n 2`, the Makefile's `make test`), the workers find a complete cache instead of compiling it twice."""
import os

os.environ.setdefault("NUMBA_BOUNDSCHECK", "1")


def pytest_configure(config):
    if os.environ.get("PYTEST_XDIST_WORKER"):
        return  # a worker: the controller has compiled before starting it
    from hil_sim.warmup import ensure
    ensure()
