"""The firmware's compiled per-tick math: the double-encoder angles, the steady-state Kalman update,
the momentum observer on the firmware's own model (M, C^T q', g from arm_description/rbd.py in one
kinematics pass), and the motor-side PD with gravity compensation. The units around them (sensing.py,
estimator.py, observer.py, core.py) prepare the arrays once at configuration; these allocate nothing.
"""
from __future__ import annotations

import math

from arm_description import rbd
from arm_description.jit import njit

TWO_PI = 2.0 * math.pi


@njit
def link_angles(link_raw, link_scale, link_offset, centre, q_out):
    """q from single-turn link counts, mapped into the turn centred on each joint's range."""
    for j in range(q_out.shape[0]):
        q_turn = link_raw[j] * link_scale[j] - link_offset[j]
        # Python's modulo (result in [0, 2 pi)), as numpy's np.mod
        d = (q_turn - centre[j] + math.pi) % TWO_PI
        q_out[j] = centre[j] + d - math.pi


@njit
def estimator_step(F, K, x, z):
    """One steady-state Kalman tick for m angles: x = F x; x += K (z - x[0]). x (3, m), K (3, m)."""
    m = x.shape[1]
    for c in range(m):
        a0, a1, a2 = x[0, c], x[1, c], x[2, c]
        p0 = F[0, 0] * a0 + F[0, 1] * a1 + F[0, 2] * a2
        p1 = F[1, 0] * a0 + F[1, 1] * a1 + F[1, 2] * a2
        p2 = F[2, 0] * a0 + F[2, 1] * a1 + F[2, 2] * a2
        e = z[c] - p0
        x[0, c] = p0 + K[0, c] * e
        x[1, c] = p1 + K[1, c] * e
        x[2, c] = p2 + K[2, c] * e


@njit
def estimator_predict(F, x, out):
    """The predicted angles F x [0] (m,), without changing x."""
    for c in range(x.shape[1]):
        out[c] = F[0, 0] * x[0, c] + F[0, 1] * x[1, c] + F[0, 2] * x[2, c]


@njit
def observer_reset(mi, mf, q, dq, fr, vec, mat, M, st):
    """Start over at (q, q'): p0 = M q', the integral and r zero. st rows: p0, S, r, g."""
    n = q.shape[0]
    rbd.crba(mi, mf, q, fr, vec, mat, M)
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += M[i, k] * dq[k]
        st[0, i] = s
        st[1, i] = 0.0
        st[2, i] = 0.0


@njit
def observer_step(mi, mf, grav, k_obs, dt_s, q, dq, tau_J, fr, vec, mat, M, st, ctq):
    """r = K_O (M q' - p0 - S);  S += (tau_J - g + C^T q' + r) dt.  Updates st (p0, S, r, g) and M."""
    n = q.shape[0]
    rbd.kinematics(mi, mf, q, dq, fr, vec, mat)
    rbd.coriolis_t_terms(mi, vec, ctq)
    rbd.gravity_terms(mi, vec, mat, grav, st[3])
    rbd.crba_terms(mi, vec, mat, M)
    for i in range(n):
        p = 0.0
        for k in range(n):
            p += M[i, k] * dq[k]
        r = k_obs[i] * (p - st[0, i] - st[1, i])
        beta = st[3, i] - ctq[i]
        st[1, i] += (tau_J[i] - beta + r) * dt_s
        st[2, i] = r


@njit
def pd_gravity(mi, mf, grav, q_ref, dq_ref, theta, dtheta, K, kp, kd, fr, vec, mat, g, out):
    """Motor-side PD with gravity compensation: theta_ref = q_ref + K^-1 g(q_ref);
    out = g + kp (theta_ref - theta) + kd (dq_ref - theta')."""
    rbd.gravity(mi, mf, grav, q_ref, fr, vec, mat, g)
    for j in range(out.shape[0]):
        out[j] = g[j] + kp[j] * ((q_ref[j] + g[j] / K[j]) - theta[j]) + kd[j] * (dq_ref[j] - dtheta[j])
