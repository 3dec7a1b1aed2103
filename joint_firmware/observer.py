"""Generalized-momentum observer (De Luca et al.), discrete time, on the firmware's own model.

    p_k = M(q_k) q'_k
    r_k = K_O ( p_k - p_0 - sum_{i<k} (tau_J,i - beta(q_i, q'_i) + r_i) dt )
    beta(q, q') = g(q) - C(q, q')^T q'

so that r' = K_O (tau_ext - r): each r_j follows tau_ext,j through K_O / (s + K_O). The per-tick math
is the compiled `joint_firmware.kernels.observer_step` (M, C^T q' and g from one kinematics pass).
"""
from __future__ import annotations

import numpy as np

from arm_description import rbd
from . import kernels


class MomentumObserver:
    def __init__(self, model, k_obs_1_s: np.ndarray, dt_s: float):
        self.model = model
        self.flat = rbd.FlatModel.from_pinocchio(model)
        self.work = rbd.Work(model.nv)
        self.k = k_obs_1_s
        self.dt = float(dt_s)
        n = model.nv
        self.st = np.zeros((4, n))  # p0, S, r, g (written by the kernels, also from the core's sense step)
        self.ctq = np.zeros(n)
        self.M = np.eye(n)
        self.initialized = False

    @property
    def k(self) -> np.ndarray:
        """K_O per joint, 1/s."""
        return self._k

    @k.setter
    def k(self, k_obs_1_s) -> None:
        self._k = np.ascontiguousarray(k_obs_1_s, dtype=float)

    @property
    def p0(self) -> np.ndarray:
        return self.st[0]

    @property
    def S(self) -> np.ndarray:
        return self.st[1]

    @property
    def r(self) -> np.ndarray:
        return self.st[2].copy()

    @property
    def g(self) -> np.ndarray:
        return self.st[3].copy()

    def reset(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Start over at the current state: after a gap, nothing of the old integral is valid."""
        fm = self.flat
        kernels.observer_reset(fm.mi, fm.mf, np.ascontiguousarray(q, dtype=float),
                               np.ascontiguousarray(dq, dtype=float), *self.work.arrays[:3], self.M, self.st)
        self.initialized = True

    def step(self, q: np.ndarray, dq: np.ndarray, tau_J_Nm: np.ndarray) -> np.ndarray:
        if not self.initialized:
            self.reset(q, dq)
        fm = self.flat
        kernels.observer_step(fm.mi, fm.mf, fm.grav, self._k, self.dt, np.ascontiguousarray(q, dtype=float),
                              np.ascontiguousarray(dq, dtype=float), np.ascontiguousarray(tau_J_Nm, dtype=float),
                              *self.work.arrays[:3], self.M, self.st, self.ctq)
        return self.st[2].copy()
