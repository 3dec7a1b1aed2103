"""Suite-wide settings: compiled kernels run with bounds checking (an index error raises instead of
reading past an array), set before numba is first imported; subprocesses inherit it."""
import os

os.environ.setdefault("NUMBA_BOUNDSCHECK", "1")
