"""Point-to-point trajectory generator: synchronized trapezoidal velocity profiles.

All joints follow one normalised trapezoid s(t) in [0, 1] with acceleration time
ta and duration T, so they start and arrive together. Joint k moves d_k, with
peak speed d_k / (T - ta) and acceleration d_k / (ta (T - ta)); both limits hold
for every joint exactly when they hold for a virtual joint with
Dv = max d_k / v_max,k and Da = max d_k / a_max,k, which gives the minimum
duration in closed form:
    T_min = Dv + Da / Dv   if Dv^2 >= Da  (the speed limit is reached)
          = 2 sqrt(Da)     otherwise      (triangular profile)
For T >= T_min, ta is the smaller root of ta (T - ta) = Da (the shortest
accelerating phase, the longest constant-velocity one). `accelerating` tells the
detector which thresholds apply.
"""
from __future__ import annotations

import math

import numpy as np

from arm_description.jit import njit

# the profile's state, one float array (tr): running (1.0) or not, duration T, accelerating time ta, time t
TR_ACTIVE, TR_T, TR_TA, TR_TIME = range(4)


@njit
def sample_profile(tr, q0, q1, dt_s, q_out, dq_out, ddq_out):
    """Advance the profile tr by dt_s; q_ref, dq_ref, ddq_ref into the outputs; returns accelerating."""
    n = q0.shape[0]
    if tr[TR_ACTIVE] != 0.0:
        tr[TR_TIME] += dt_s
        if tr[TR_TIME] >= tr[TR_T]:
            tr[TR_ACTIVE] = 0.0
    if tr[TR_ACTIVE] == 0.0:
        for j in range(n):
            q_out[j], dq_out[j], ddq_out[j] = q1[j], 0.0, 0.0
        return False
    t, T, ta = tr[TR_TIME], tr[TR_T], tr[TR_TA]
    vpk = 1.0 / (T - ta)  # normalised peak speed
    apk = vpk / ta
    if t < ta:
        s, ds, dds = 0.5 * apk * t * t, apk * t, apk
    elif t <= T - ta:
        s, ds, dds = vpk * (t - 0.5 * ta), vpk, 0.0
    else:
        tr_ = T - t
        s, ds, dds = 1.0 - 0.5 * apk * tr_ * tr_, apk * tr_, -apk
    for j in range(n):
        d = q1[j] - q0[j]
        q_out[j], dq_out[j], ddq_out[j] = q0[j] + s * d, ds * d, dds * d
    return dds != 0.0


class _Field:
    """A profile value kept in the profile's array (sample_profile reads and writes it there)."""

    def __init__(self, col: int, kind=float):
        self.col, self.kind = col, kind

    def __get__(self, obj, cls=None):
        return self if obj is None else self.kind(obj.tr[self.col])

    def __set__(self, obj, value) -> None:
        obj.tr[self.col] = float(value)


class PointToPoint:
    active = _Field(TR_ACTIVE, bool)
    T = _Field(TR_T)
    ta = _Field(TR_TA)
    t = _Field(TR_TIME)

    def __init__(self, n: int):
        self.n = n
        self.tr = np.zeros(4)
        self.q0 = np.zeros(n)
        self.q1 = np.zeros(n)

    @staticmethod
    def _limits(q0, q1, v_max, a_max) -> tuple[float, float]:
        d = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
        return float(np.max(d / v_max)), float(np.max(d / a_max))

    @staticmethod
    def min_duration_s(q0, q1, v_max, a_max) -> float:
        Dv, Da = PointToPoint._limits(q0, q1, v_max, a_max)
        if Da <= 0.0:
            return 0.0
        return Dv + Da / Dv if Dv * Dv >= Da else 2.0 * math.sqrt(Da)

    def start(self, q0, q1, v_max, a_max, duration_s: float = 0.0) -> float:
        """Start a move; returns its duration T = max(duration_s, T_min)."""
        q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
        Dv, Da = self._limits(q0, q1, v_max, a_max)
        T = max(self.min_duration_s(q0, q1, v_max, a_max), float(duration_s))
        self.q0, self.q1, self.t = q0.copy(), q1.copy(), 0.0
        if T <= 0.0 or Da <= 0.0:
            self.active, self.T, self.ta = False, 0.0, 0.0
            return 0.0
        self.T = T
        # the smaller root of ta^2 - T ta + Da = 0 in the form that does not cancel: 0.5 (T - sqrt(.))
        # loses every digit when Da << T^2 (a 1e-12 rad move over 600 s gave ta = 0 and a division by it)
        self.ta = 2.0 * Da / (T + math.sqrt(max(T * T - 4.0 * Da, 0.0)))
        self.active = True
        return T

    def stop_at(self, q) -> None:
        self.active = False
        self.q0 = np.asarray(q, float).copy()
        self.q1 = self.q0.copy()

    def sample(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Advance by dt_s; return (q_ref, dq_ref, ddq_ref, accelerating) (sample_profile)."""
        q, dq, ddq = np.empty(self.n), np.empty(self.n), np.empty(self.n)
        acc = sample_profile(self.tr, self.q0, self.q1, float(dt_s), q, dq, ddq)
        return q, dq, ddq, bool(acc)
