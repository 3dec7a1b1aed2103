"""Rigid-body dynamics of a kinematic tree of revolute joints, compiled: the one implementation that the
plant (ABA) and the firmware (M, C^T q', g) both run.

Model and data apart (as Pinocchio's `aba(model, data, ...)`): `FlatModel.from_pinocchio` takes the
constants once at configuration from a Pinocchio model (the loader and the test oracle of every kernel
here), `Work` holds the per-call arrays, allocated once; a kernel allocates nothing.

Everything is computed in world coordinates (spatial vectors about the world origin, Featherstone's
"fixed-frame" form), so no transform between body frames appears in the passes. A spatial motion is
[linear velocity of the body point at the origin; angular velocity], a spatial force [force; moment
about the origin] (Pinocchio's order). For joint i with world axis a through the point o, S_i = [o x a; a].

- `kinematics`   placements, S, v, the velocity-product acceleration c = v x S q', world inertias
- `aba`          q'' from tau and external spatial forces (Featherstone's articulated-body algorithm)
- `rnea`         tau from q'' (recursive Newton-Euler), with external forces
- `gravity`      g(q)
- `crba`         M(q) (composite rigid bodies)
- `coriolis_t`   C(q, q')^T q' in O(n), without forming C: it equals dT/dq (T the kinetic energy, at
                 fixed q'; the Christoffel terms of M' - C cancel), and in world coordinates the changes
                 of the bodies' velocities and inertias with q_i leave dT/dq_i = -S_i . (v_parent x* H_i),
                 H_i the momentum of the subtree moved by joint i
- `force_torques` J_p^T F of a world force F at a world point p on a body: S^T (F, p x F) on its support
"""
from __future__ import annotations

import math

import numpy as np

from arm_description.jit import njit

# columns of FlatModel.mf (one row per body = per joint)
R_ = 0  # joint placement in the parent joint's frame: rotation, row-major (9)
P_ = 9  # its translation (3)
AX = 12  # the joint axis in its own frame, unit (3)
MASS = 15
COM = 16  # centre of mass in the joint frame (3)
IC = 19  # rotational inertia about the CoM in the joint frame: xx, xy, xz, yy, yz, zz (6)
MF_COLS = 25

# rows of Work.vec (6-vectors per body)
S = 0  # motion subspace
V = 1  # velocity
C = 2  # velocity-product acceleration
F = 3  # bias / transmitted force
U = 4  # I^A S
A = 5  # acceleration
H = 6  # momentum I v
T = 7  # scratch
VEC_ROWS = 8


class FlatModel:
    """A tree of revolute joints as flat arrays (mi: parents, mf: constants per body, grav)."""

    def __init__(self, parent: np.ndarray, mf: np.ndarray, gravity_m_s2: np.ndarray, names: list[str]):
        self.mi = np.ascontiguousarray(parent, dtype=np.int64)
        self.mf = np.ascontiguousarray(mf, dtype=np.float64)
        self.grav = np.ascontiguousarray(gravity_m_s2, dtype=np.float64)
        self.names = names
        self.n = len(parent)

    @staticmethod
    def from_pinocchio(model) -> "FlatModel":
        """Constants of every joint of a Pinocchio model whose joints are all 1-DoF revolute (any axis).

        The axis is read from the joint's motion subspace at q = 0 (works for RX/RY/RZ and
        RevoluteUnaligned alike); a joint with a linear part (prismatic, helical) or nq != nv is refused.
        """
        import pinocchio as pin

        if model.nq != model.nv:
            raise ValueError(f"every joint must be 1-DoF revolute (nq = {model.nq}, nv = {model.nv})")
        n = model.nv
        data = model.createData()
        pin.computeJointJacobians(model, data, np.zeros(model.nq))
        parent = np.empty(n, dtype=np.int64)
        mf = np.zeros((n, MF_COLS))
        for jid in range(1, model.njoints):
            b = jid - 1
            if model.joints[jid].nv != 1 or model.joints[jid].idx_v != b:
                raise ValueError(f"joint {model.names[jid]!r}: expected a 1-DoF joint in depth-first order")
            parent[b] = model.parents[jid] - 1
            J = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.LOCAL).reshape(6, n)[:, b]
            if np.linalg.norm(J[:3]) > 1e-12 or abs(np.linalg.norm(J[3:]) - 1.0) > 1e-9:
                raise ValueError(f"joint {model.names[jid]!r} ({model.joints[jid].shortname()}): "
                                 "expected a revolute joint (a unit axis, no translation)")
            X = model.jointPlacements[jid]
            I = model.inertias[jid]
            mf[b, R_:R_ + 9] = X.rotation.reshape(9)
            mf[b, P_:P_ + 3] = X.translation
            mf[b, AX:AX + 3] = J[3:] / np.linalg.norm(J[3:])
            mf[b, MASS] = I.mass
            mf[b, COM:COM + 3] = I.lever
            Ic = I.inertia
            mf[b, IC:IC + 6] = (Ic[0, 0], Ic[0, 1], Ic[0, 2], Ic[1, 1], Ic[1, 2], Ic[2, 2])
        return FlatModel(parent, mf, np.array(model.gravity.linear, float), list(model.names[1:]))


class Work:
    """Per-call arrays of the kernels for an n-body model, allocated once."""

    def __init__(self, n: int):
        self.fr = np.zeros((n, 12))  # world placement of each joint frame: rotation row-major (9), origin (3)
        self.vec = np.zeros((n, VEC_ROWS, 6))
        self.mat = np.zeros((n, 2, 6, 6))  # [0] world inertia about the origin, [1] articulated/composite
        self.sc = np.zeros((n, 4))  # D, u, scratch

    @property
    def arrays(self):
        return self.fr, self.vec, self.mat, self.sc


# ---- 6-vector helpers (explicit components: a kernel must not allocate)
@njit(inline="always")
def cross_motion(v, m, out):
    """out = v x m (motion cross motion); out may be m."""
    lx, ly, lz, wx, wy, wz = v[0], v[1], v[2], v[3], v[4], v[5]
    mx, my, mz, ax, ay, az = m[0], m[1], m[2], m[3], m[4], m[5]
    out[0] = wy * mz - wz * my + ly * az - lz * ay
    out[1] = wz * mx - wx * mz + lz * ax - lx * az
    out[2] = wx * my - wy * mx + lx * ay - ly * ax
    out[3] = wy * az - wz * ay
    out[4] = wz * ax - wx * az
    out[5] = wx * ay - wy * ax


@njit(inline="always")
def cross_force(v, f, out):
    """out = v x* f (motion cross force); out may be f."""
    lx, ly, lz, wx, wy, wz = v[0], v[1], v[2], v[3], v[4], v[5]
    fx, fy, fz, nx, ny, nz = f[0], f[1], f[2], f[3], f[4], f[5]
    out[0] = wy * fz - wz * fy
    out[1] = wz * fx - wx * fz
    out[2] = wx * fy - wy * fx
    out[3] = wy * nz - wz * ny + ly * fz - lz * fy
    out[4] = wz * nx - wx * nz + lz * fx - lx * fz
    out[5] = wx * ny - wy * nx + lx * fy - ly * fx


@njit(inline="always")
def dot6(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5]


@njit(inline="always")
def matvec6(M, x, out):
    for r in range(6):
        s = 0.0
        for k in range(6):
            s += M[r, k] * x[k]
        out[r] = s


# ---- placements and world inertias
@njit
def placements(mi, mf, q, fr, vec, mat):
    """World placement, motion subspace S and world spatial inertia of every body at q."""
    n = q.shape[0]
    for i in range(n):
        p = mi[i]
        ax, ay, az = mf[i, AX], mf[i, AX + 1], mf[i, AX + 2]
        c, s = math.cos(q[i]), math.sin(q[i])
        t = 1.0 - c
        # joint rotation about its axis (Rodrigues)
        l00, l01, l02 = t * ax * ax + c, t * ax * ay - s * az, t * ax * az + s * ay
        l10, l11, l12 = t * ax * ay + s * az, t * ay * ay + c, t * ay * az - s * ax
        l20, l21, l22 = t * ax * az - s * ay, t * ay * az + s * ax, t * az * az + c
        # parent placement then the joint placement: W = R_parent X_R, o = o_parent + R_parent X_p
        for r in range(3):
            if p >= 0:
                pr0, pr1, pr2 = fr[p, 3 * r], fr[p, 3 * r + 1], fr[p, 3 * r + 2]
                po = fr[p, 9 + r]
            else:
                pr0, pr1, pr2 = (1.0 if r == 0 else 0.0), (1.0 if r == 1 else 0.0), (1.0 if r == 2 else 0.0)
                po = 0.0
            w0 = pr0 * mf[i, R_] + pr1 * mf[i, R_ + 3] + pr2 * mf[i, R_ + 6]
            w1 = pr0 * mf[i, R_ + 1] + pr1 * mf[i, R_ + 4] + pr2 * mf[i, R_ + 7]
            w2 = pr0 * mf[i, R_ + 2] + pr1 * mf[i, R_ + 5] + pr2 * mf[i, R_ + 8]
            fr[i, 9 + r] = po + pr0 * mf[i, P_] + pr1 * mf[i, P_ + 1] + pr2 * mf[i, P_ + 2]
            fr[i, 3 * r] = w0 * l00 + w1 * l10 + w2 * l20
            fr[i, 3 * r + 1] = w0 * l01 + w1 * l11 + w2 * l21
            fr[i, 3 * r + 2] = w0 * l02 + w1 * l12 + w2 * l22
        R = fr[i]
        ox, oy, oz = R[9], R[10], R[11]
        # world axis a = R axis (the joint rotation leaves its own axis unchanged)
        wx = R[0] * ax + R[1] * ay + R[2] * az
        wy = R[3] * ax + R[4] * ay + R[5] * az
        wz = R[6] * ax + R[7] * ay + R[8] * az
        Si = vec[i, S]
        Si[0], Si[1], Si[2] = oy * wz - oz * wy, oz * wx - ox * wz, ox * wy - oy * wx
        Si[3], Si[4], Si[5] = wx, wy, wz
        # world inertia about the origin: [[m 1, -m [c]x], [m [c]x, Ic_w + m (|c|^2 1 - c c^T)]]
        m = mf[i, MASS]
        lcx, lcy, lcz = mf[i, COM], mf[i, COM + 1], mf[i, COM + 2]
        cx = ox + R[0] * lcx + R[1] * lcy + R[2] * lcz
        cy = oy + R[3] * lcx + R[4] * lcy + R[5] * lcz
        cz = oz + R[6] * lcx + R[7] * lcy + R[8] * lcz
        i00, i01, i02 = mf[i, IC], mf[i, IC + 1], mf[i, IC + 2]
        i11, i12, i22 = mf[i, IC + 3], mf[i, IC + 4], mf[i, IC + 5]
        I = mat[i, 0]
        # Ic_w = R Ic R^T, row by row into the lower-right block
        for r in range(3):
            a0 = R[3 * r] * i00 + R[3 * r + 1] * i01 + R[3 * r + 2] * i02
            a1 = R[3 * r] * i01 + R[3 * r + 1] * i11 + R[3 * r + 2] * i12
            a2 = R[3 * r] * i02 + R[3 * r + 1] * i12 + R[3 * r + 2] * i22
            for k in range(3):
                I[3 + r, 3 + k] = a0 * R[3 * k] + a1 * R[3 * k + 1] + a2 * R[3 * k + 2]
        cc = cx * cx + cy * cy + cz * cz
        I[3, 3] += m * (cc - cx * cx)
        I[4, 4] += m * (cc - cy * cy)
        I[5, 5] += m * (cc - cz * cz)
        I[3, 4] -= m * cx * cy
        I[4, 3] -= m * cx * cy
        I[3, 5] -= m * cx * cz
        I[5, 3] -= m * cx * cz
        I[4, 5] -= m * cy * cz
        I[5, 4] -= m * cy * cz
        for r in range(3):
            for k in range(3):
                I[r, k] = m if r == k else 0.0
        mcx, mcy, mcz = m * cx, m * cy, m * cz
        # m [c]x = [[0, -mcz, mcy], [mcz, 0, -mcx], [-mcy, mcx, 0]]
        I[3, 0], I[3, 1], I[3, 2] = 0.0, -mcz, mcy
        I[4, 0], I[4, 1], I[4, 2] = mcz, 0.0, -mcx
        I[5, 0], I[5, 1], I[5, 2] = -mcy, mcx, 0.0
        I[0, 3], I[0, 4], I[0, 5] = 0.0, mcz, -mcy
        I[1, 3], I[1, 4], I[1, 5] = -mcz, 0.0, mcx
        I[2, 3], I[2, 4], I[2, 5] = mcy, -mcx, 0.0


@njit(inline="always")
def velocities(mi, dq, vec, mat):
    """v_i = v_parent + S_i q'_i, c_i = v_i x S_i q'_i, h_i = I_i v_i (after `placements`)."""
    n = dq.shape[0]
    for i in range(n):
        p = mi[i]
        Si, vi, ci = vec[i, S], vec[i, V], vec[i, C]
        for k in range(6):
            vi[k] = Si[k] * dq[i] + (vec[p, V, k] if p >= 0 else 0.0)
            ci[k] = Si[k] * dq[i]
        cross_motion(vi, ci, ci)
        matvec6(mat[i, 0], vi, vec[i, H])


@njit
def kinematics(mi, mf, q, dq, fr, vec, mat):
    placements(mi, mf, q, fr, vec, mat)
    velocities(mi, dq, vec, mat)


# ---- algorithms
@njit
def aba(mi, mf, grav, q, dq, tau, fext, fr, vec, mat, sc, ddq):
    """ddq from tau (n,) and external spatial forces fext (n, 6) in world coordinates about the origin."""
    kinematics(mi, mf, q, dq, fr, vec, mat)
    aba_terms(mi, grav, tau, fext, vec, mat, sc, ddq)


@njit
def aba_terms(mi, grav, tau, fext, vec, mat, sc, ddq):
    """The articulated-body passes after `kinematics` (a caller that needs the kinematics itself, for
    contact points, computes them once)."""
    n = tau.shape[0]
    for i in range(n):
        IA = mat[i, 1]
        for r in range(6):
            for k in range(6):
                IA[r, k] = mat[i, 0, r, k]
        pA = vec[i, F]
        cross_force(vec[i, V], vec[i, H], pA)  # v x* I v
        for k in range(6):
            pA[k] -= fext[i, k]
    for i in range(n - 1, -1, -1):
        IA, pA, Si, Ui = mat[i, 1], vec[i, F], vec[i, S], vec[i, U]
        matvec6(IA, Si, Ui)
        D = dot6(Si, Ui)
        u = tau[i] - dot6(Si, pA)
        sc[i, 0], sc[i, 1] = D, u
        p = mi[i]
        if p >= 0:
            # one pass adds Ia = IA - U U^T / D and pa = pA + Ia c + U u / D to the parent
            inv_D = 1.0 / D
            ci, IP, FP = vec[i, C], mat[p, 1], vec[p, F]
            for r in range(6):
                ur = Ui[r] * inv_D
                s = 0.0
                for k in range(6):
                    a = IA[r, k] - ur * Ui[k]
                    IP[r, k] += a
                    s += a * ci[k]
                FP[r] += pA[r] + s + ur * u
    for i in range(n):
        p = mi[i]
        ai, ci, Ui = vec[i, A], vec[i, C], vec[i, U]
        for k in range(6):
            # the base accelerates up against gravity: a_0 = [-g; 0]
            base = vec[p, A, k] if p >= 0 else (-grav[k] if k < 3 else 0.0)
            ai[k] = base + ci[k]
        ddq[i] = (sc[i, 1] - dot6(Ui, ai)) / sc[i, 0]
        for k in range(6):
            ai[k] += vec[i, S, k] * ddq[i]


@njit
def rnea(mi, mf, grav, q, dq, ddq, fext, fr, vec, mat, tau):
    """tau = M q'' + C q' + g - J^T f_ext, fext (n, 6) world spatial forces about the origin."""
    n = q.shape[0]
    kinematics(mi, mf, q, dq, fr, vec, mat)
    for i in range(n):
        p = mi[i]
        ai, fi = vec[i, A], vec[i, F]
        for k in range(6):
            base = vec[p, A, k] if p >= 0 else (-grav[k] if k < 3 else 0.0)
            ai[k] = base + vec[i, C, k] + vec[i, S, k] * ddq[i]
        matvec6(mat[i, 0], ai, fi)
        cross_force(vec[i, V], vec[i, H], vec[i, T])
        for k in range(6):
            fi[k] += vec[i, T, k] - fext[i, k]
    for i in range(n - 1, -1, -1):
        tau[i] = dot6(vec[i, S], vec[i, F])
        p = mi[i]
        if p >= 0:
            for k in range(6):
                vec[p, F, k] += vec[i, F, k]


@njit
def gravity_terms(mi, vec, mat, grav, g):
    """g(q) after `placements`: tau_i = S_i . (sum over the subtree of I_b a_0), a_0 = [-g; 0]."""
    n = mi.shape[0]
    for i in range(n):
        fi = vec[i, F]
        for r in range(6):
            fi[r] = -(mat[i, 0, r, 0] * grav[0] + mat[i, 0, r, 1] * grav[1] + mat[i, 0, r, 2] * grav[2])
    for i in range(n - 1, -1, -1):
        g[i] = dot6(vec[i, S], vec[i, F])
        p = mi[i]
        if p >= 0:
            for k in range(6):
                vec[p, F, k] += vec[i, F, k]


@njit
def gravity(mi, mf, grav, q, fr, vec, mat, g):
    placements(mi, mf, q, fr, vec, mat)
    gravity_terms(mi, vec, mat, grav, g)


@njit
def crba_terms(mi, vec, mat, M):
    """M(q) after `placements`: composite inertias accumulated to the root, M_ij = S_j . (I^c_i S_i)."""
    n = mi.shape[0]
    for i in range(n):
        for r in range(6):
            for k in range(6):
                mat[i, 1, r, k] = mat[i, 0, r, k]
        for k in range(n):
            M[i, k] = 0.0  # bodies on other branches than i's support couple with it by 0
    for i in range(n - 1, -1, -1):
        p = mi[i]
        Fi = vec[i, T]
        matvec6(mat[i, 1], vec[i, S], Fi)
        M[i, i] = dot6(vec[i, S], Fi)
        j = p
        while j >= 0:
            M[i, j] = dot6(vec[j, S], Fi)
            M[j, i] = M[i, j]
            j = mi[j]
        if p >= 0:
            for r in range(6):
                for k2 in range(6):
                    mat[p, 1, r, k2] += mat[i, 1, r, k2]


@njit
def crba(mi, mf, q, fr, vec, mat, M):
    placements(mi, mf, q, fr, vec, mat)
    crba_terms(mi, vec, mat, M)


@njit
def coriolis_t_terms(mi, vec, out):
    """C^T q' after `kinematics`: out_i = -S_i . (v_parent(i) x* H_i), H_i the subtree's momentum."""
    n = mi.shape[0]
    for i in range(n):
        for k in range(6):
            vec[i, U, k] = vec[i, H, k]  # U accumulates H (world coordinates: a plain sum)
    for i in range(n - 1, -1, -1):
        p = mi[i]
        if p >= 0:
            cross_force(vec[p, V], vec[i, U], vec[i, T])
            out[i] = -dot6(vec[i, S], vec[i, T])
            for k in range(6):
                vec[p, U, k] += vec[i, U, k]
        else:
            out[i] = 0.0  # a joint on the fixed base: the base does not move


@njit
def coriolis_t(mi, mf, q, dq, fr, vec, mat, out):
    kinematics(mi, mf, q, dq, fr, vec, mat)
    coriolis_t_terms(mi, vec, out)


@njit
def force_torques(mi, vec, body, px, py, pz, fx, fy, fz, tau):
    """tau += J_p^T F for a world force F at world point p on `body` (0-based), after `placements`."""
    mx, my, mz = py * fz - pz * fy, pz * fx - px * fz, px * fy - py * fx
    j = body
    while j >= 0:
        Sj = vec[j, S]
        tau[j] += Sj[0] * fx + Sj[1] * fy + Sj[2] * fz + Sj[3] * mx + Sj[4] * my + Sj[5] * mz
        j = mi[j]


@njit
def point_jacobian(mi, vec, body, px, py, pz, J):
    """J (3, n): the linear velocity of world point p on `body` per joint rate, after `placements`."""
    for c in range(J.shape[1]):
        J[0, c] = 0.0
        J[1, c] = 0.0
        J[2, c] = 0.0
    j = body
    while j >= 0:
        Sj = vec[j, S]
        # S_lin + a x p
        J[0, j] = Sj[0] + Sj[4] * pz - Sj[5] * py
        J[1, j] = Sj[1] + Sj[5] * px - Sj[3] * pz
        J[2, j] = Sj[2] + Sj[3] * py - Sj[4] * px
        j = mi[j]


@njit(inline="always")
def point_state(fr, vec, body, off, out):
    """World position and velocity (6,) of a point fixed at `off` (3,) in body's joint frame."""
    R = fr[body]
    px = R[9] + R[0] * off[0] + R[1] * off[1] + R[2] * off[2]
    py = R[10] + R[3] * off[0] + R[4] * off[1] + R[5] * off[2]
    pz = R[11] + R[6] * off[0] + R[7] * off[1] + R[8] * off[2]
    v = vec[body, V]
    out[0], out[1], out[2] = px, py, pz
    # the body's spatial velocity at p: v_lin + w x p
    out[3] = v[0] + v[4] * pz - v[5] * py
    out[4] = v[1] + v[5] * px - v[3] * pz
    out[5] = v[2] + v[3] * py - v[4] * px
