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


class PointToPoint:
    def __init__(self, n: int):
        self.n = n
        self.active = False
        self.q0 = np.zeros(n)
        self.q1 = np.zeros(n)
        self.T = 0.0
        self.ta = 0.0
        self.t = 0.0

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
        """Advance by dt_s; return (q_ref, dq_ref, ddq_ref, accelerating)."""
        if not self.active:
            z = np.zeros(self.n)
            return self.q1, z, z, False
        self.t += dt_s
        if self.t >= self.T:
            self.active = False
            z = np.zeros(self.n)
            return self.q1, z, z, False
        t, T, ta = self.t, self.T, self.ta
        vpk = 1.0 / (T - ta)  # normalised peak speed
        apk = vpk / ta
        if t < ta:
            s, ds, dds = 0.5 * apk * t * t, apk * t, apk
        elif t <= T - ta:
            s, ds, dds = vpk * (t - 0.5 * ta), vpk, 0.0
        else:
            tr = T - t
            s, ds, dds = 1.0 - 0.5 * apk * tr * tr, apk * tr, -apk
        d = self.q1 - self.q0
        return self.q0 + s * d, ds * d, dds * d, dds != 0.0
