"""Generalized-momentum observer (De Luca et al.), discrete time, on the firmware's own model.

    p_k = M(q_k) q'_k
    r_k = K_O ( p_k - p_0 - sum_{i<k} (tau_J,i - beta(q_i, q'_i) + r_i) dt )
    beta(q, q') = g(q) - C(q, q')^T q'

so that r' = K_O (tau_ext - r): each r_j follows tau_ext,j through K_O / (s + K_O).
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin


class MomentumObserver:
    def __init__(self, model: pin.Model, k_obs_1_s: np.ndarray, dt_s: float):
        self.model = model
        self.data = model.createData()
        self.k = np.asarray(k_obs_1_s, float)
        self.dt = dt_s
        n = model.nv
        self.p0 = np.zeros(n)
        self.S = np.zeros(n)
        self.r = np.zeros(n)
        self.initialized = False
        self.g = np.zeros(n)
        self.M = np.eye(n)

    def reset(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Start over at the current state: after a gap, nothing of the old integral is valid."""
        self.p0 = pin.crba(self.model, self.data, q) @ dq
        self.S[:] = 0.0
        self.r[:] = 0.0
        self.initialized = True

    def step(self, q: np.ndarray, dq: np.ndarray, tau_J_Nm: np.ndarray) -> np.ndarray:
        if not self.initialized:
            self.reset(q, dq)
        model, data = self.model, self.data
        M = pin.crba(model, data, q)
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g = pin.computeGeneralizedGravity(model, data, q)
        self.M, self.g = M, g
        beta = g - C.T @ dq
        r = self.k * (M @ dq - self.p0 - self.S)
        self.S += (tau_J_Nm - beta + r) * self.dt
        self.r = r
        return r
