"""The firmware's quiet tick takes its fixed arrays in one bag.

kernels.quiet_tick reads some 80 arrays and scalars that stay the same objects from the first tick on
(layouts, monitors, receive and estimator state, the observer's model and scratch, the encoders' rows) and
some 25 that change from tick to tick or may (Firmware.quiet_varying). A compiled call costs mostly its
entry, numba unboxing every argument, so the fixed ones go into one numba StructRef, a `QuietBag`, made at
the core's first quiet tick (Firmware.quiet_bag); none of them is ever replaced afterwards (tests/
test_hil_loop.py checks it through a whole episode). hil_sim's lockstep bag carries the same QuietBag.

The constructor is a cached compiled function of our own (the one numba's define_proxy makes is compiled
again in every process); with NUMBA_DISABLE_JIT=1 the bag is a plain namespace with the same field names,
which the same kernel source reads as plain Python.
"""
from __future__ import annotations

import inspect
from types import SimpleNamespace

from numba import types
from numba.experimental import structref

from arm_description import jit
from arm_description.jit import njit


class BagType(types.StructRef):
    """A bag's StructRef type (this one's and hil_sim.lockstep's): its fields take their values' types,
    never literal ones (a scalar field's literal type would make a new type, and a compile, per value)."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


def bag(constructor, names: tuple, values: tuple):
    """constructor(*values), a bag; with NUMBA_DISABLE_JIT=1 a namespace of the names and values."""
    if jit.DISABLED:
        return SimpleNamespace(**dict(zip(names, values, strict=True)))
    return constructor(*values)


@structref.register
class QuietBagType(BagType):
    pass


class QuietBag(structref.StructRefProxy):
    """kernels.quiet_tick's fixed arrays (fields: FIELDS)."""


@njit
def _make(stream_of, g, sens_li, sens_lf, aux_li, aux_lf, crc, mon, ji, jf, fs, ff, codes, e2e_codes, q, dq, theta,
          dtheta, phys, q_meas, theta_meas, causes, F, Kss, x, z, pred, stiffness, damping, est, mi, mf, grav, fric,
          dt_s, fr, vec, mat, M, obs_st, ctq, det, det_out, tr, cfr, cvec, cmat, cg, alive, fd, li, lf, length, ccrc,
          cphys, cout, ids, tx_ids, tx_len, tx_fd, tx_data, flags, ts_li, ts_lf, ts_length, ts_protected, ts_crc,
          ts_phys, ts_out, ts_ids, tl_li, tl_lf, tl_length, tl_protected, tl_crc, tl_phys, tl_out, tl_ids, sy_li,
          sy_lf, sy_length, sy_protected, sy_crc, sy_phys, sy_out):
    return QuietBag(stream_of, g, sens_li, sens_lf, aux_li, aux_lf, crc, mon, ji, jf, fs, ff, codes, e2e_codes, q, dq,
                    theta, dtheta, phys, q_meas, theta_meas, causes, F, Kss, x, z, pred, stiffness, damping, est, mi,
                    mf, grav, fric, dt_s, fr, vec, mat, M, obs_st, ctq, det, det_out, tr, cfr, cvec, cmat, cg, alive, fd,
                    li, lf, length, ccrc, cphys, cout, ids, tx_ids, tx_len, tx_fd, tx_data, flags, ts_li, ts_lf,
                    ts_length, ts_protected, ts_crc, ts_phys, ts_out, ts_ids, tl_li, tl_lf, tl_length, tl_protected,
                    tl_crc, tl_phys, tl_out, tl_ids, sy_li, sy_lf, sy_length, sy_protected, sy_crc, sy_phys, sy_out)


# the bag's fields, in the constructor's order: the receive (kernels.front_rows), the estimator and observer
# (sense; obs_st: the observer's state rows, since define_proxy's constructor has a local named st), the
# detection, the trajectory and the control law's scratch, the command encoder and the tick's frame rows
# (command_tick), the state telemetry (ts_) and the joints' (tl_: telemetry_frames), the SYNC (sy_: pack_sync)
FIELDS = tuple(inspect.signature(getattr(_make, "py_func", _make)).parameters)
structref.define_proxy(QuietBag, QuietBagType, list(FIELDS))


def make(fields: dict):
    """A QuietBag of `fields` (every name of FIELDS; a namespace of them with NUMBA_DISABLE_JIT=1)."""
    if set(fields) != set(FIELDS):
        raise KeyError(f"quiet bag fields differ: {sorted(set(fields) ^ set(FIELDS))}")
    return bag(_make, FIELDS, tuple(fields[f] for f in FIELDS))
