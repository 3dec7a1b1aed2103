"""Generalized-momentum observer (De Luca et al.), discrete time, on the firmware's own model.

    p_k = M(q_k) q'_k
    u   = tau_J - tau_f(q') - g(q) + C(q, q')^T q'          tau_f: the link friction model
    S_k = S_{k-1} + dt (u_{k-1} + u_k) / 2 + dt r_{k-1}       (trapezoid on u)
    r_k = K_d (p_k - p_0 - S_k),   K_d = (1 - exp(-K_O dt)) / dt

so that r' = K_O (tau_ext - r): each r_j follows tau_ext,j through K_O / (s + K_O), and with K_d the
discrete pole is exp(-K_O dt): a torque step starting on a sample gives exactly the sampled
A (1 - exp(-K_O t)) when the inputs are exact. The per-tick math is the compiled
`joint_firmware.kernels.observer_step` (M, C^T q' and g from one kinematics pass).
"""
from __future__ import annotations

import numpy as np

from arm_description import rbd
from . import kernels


class MomentumObserver:
    def __init__(self, model, k_obs_1_s: np.ndarray, dt_s: float, friction: np.ndarray | None = None):
        self.model = model
        self.flat = rbd.FlatModel.from_pinocchio(model)
        self.work = rbd.Work(model.nv)
        self.k = k_obs_1_s
        self.dt = float(dt_s)
        n = model.nv
        self.st = np.zeros((kernels.ST_ROWS, n))  # p0, S, r, g, u (written by the kernels, also from sense)
        self.ctq = np.zeros(n)
        # link friction model rows f_v, f_c, v_smooth (kernels.FR_*); None: no friction model
        self.fric = np.zeros((3, n))
        self.fric[kernels.FR_VS] = 0.01
        if friction is not None:
            self.fric[:] = friction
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
        return self.st[kernels.ST_P0]

    @property
    def S(self) -> np.ndarray:
        return self.st[kernels.ST_S]

    @property
    def r(self) -> np.ndarray:
        return self.st[kernels.ST_R].copy()

    @property
    def g(self) -> np.ndarray:
        return self.st[kernels.ST_G].copy()

    def reset(self, q: np.ndarray, dq: np.ndarray, tau_J_Nm: np.ndarray) -> None:
        """Start over at the current state: after a gap, nothing of the old integral is valid."""
        fm = self.flat
        kernels.observer_reset(fm.mi, fm.mf, fm.grav, np.ascontiguousarray(q, dtype=float),
                               np.ascontiguousarray(dq, dtype=float), np.ascontiguousarray(tau_J_Nm, dtype=float),
                               self.fric, *self.work.arrays[:3], self.M, self.st, self.ctq)
        self.initialized = True

    def step(self, q: np.ndarray, dq: np.ndarray, tau_J_Nm: np.ndarray) -> np.ndarray:
        """One tick; the first (or the first after reset()) starts the integral here: r = 0."""
        fm = self.flat
        if not self.initialized:
            self.reset(q, dq, tau_J_Nm)
            return self.st[kernels.ST_R].copy()
        kernels.observer_step(fm.mi, fm.mf, fm.grav, self._k, self.fric, self.dt,
                              np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(dq, dtype=float),
                              np.ascontiguousarray(tau_J_Nm, dtype=float), *self.work.arrays[:3], self.M, self.st,
                              self.ctq)
        return self.st[kernels.ST_R].copy()
