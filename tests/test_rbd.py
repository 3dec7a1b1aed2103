"""The compiled rigid-body kernels against Pinocchio, the oracle, on 1000 random states per robot.

Robots: the shipped lwr7 and sea1, tests/data/tree_arm.urdf (a tree with two branches, joints about
X, Y, Z and unaligned axes, rotated placements, a fixed tool link), and example-robot-data's Panda (its
fingers locked) and UR5. External forces are random spatial
forces on every body, given to Pinocchio in each joint's frame and to the kernels in world coordinates.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from arm_description import load_builtin, load_urdf_robot
from arm_description import rbd

DATA = Path(__file__).with_name("data")
STATES = 1000
REL = 1e-9


def _robots():
    from hil_sim.scenario import _package_path
    ex = DATA.parent.parent / "examples"
    erd = "package://example-robot-data/robots/"
    return {
        "lwr7": load_builtin("lwr7").model,
        "sea1": load_builtin("sea1").model,
        "tree_arm": load_urdf_robot(DATA / "tree_arm.urdf", DATA / "tree_arm_joints.toml").model,
        # example-robot-data's Panda (fingers locked: welded to the hand) and UR5 (axes about Y and Z)
        "panda": load_urdf_robot(_package_path(erd + "panda_description/urdf/panda.urdf", None, "urdf"),
                                 ex / "panda" / "panda_joints.toml",
                                 ["panda_finger_joint1", "panda_finger_joint2"]).model,
        "ur5": load_urdf_robot(_package_path(erd + "ur_description/urdf/ur5_robot.urdf", None, "urdf"),
                               ex / "ur5" / "ur5_joints.toml").model,
    }


ROBOTS = _robots()


def close(got, ref):
    ref = np.asarray(ref)
    err = float(np.max(np.abs(np.asarray(got) - ref)))
    return err <= REL * float(np.max(np.abs(ref))) + 1e-12, err


def states(model, seed):
    rng = np.random.default_rng(seed)
    n = model.nv
    for _ in range(STATES):
        q = rng.uniform(-np.pi, np.pi, n)
        dq = rng.uniform(-3.0, 3.0, n)
        tau = rng.uniform(-50.0, 50.0, n)
        ddq = rng.uniform(-10.0, 10.0, n)
        f_local = rng.uniform(-20.0, 20.0, (n, 6))
        yield q, dq, tau, ddq, f_local


def world_forces(model, data, q, f_local):
    pin.forwardKinematics(model, data, q)
    fw = np.empty_like(f_local)
    fext = pin.StdVec_Force()
    fext.append(pin.Force.Zero())
    for i in range(model.nv):
        f = pin.Force(f_local[i])
        fext.append(f)
        fw[i] = data.oMi[i + 1].act(f).vector
    return fext, fw


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_every_kernel_agrees_with_pinocchio_on_random_states(name):
    model = ROBOTS[name]
    data = model.createData()
    fm = rbd.FlatModel.from_pinocchio(model)
    w = rbd.Work(model.nv)
    n = model.nv
    out, M, J = np.zeros(n), np.zeros((n, n)), np.zeros((3, n))
    worst = {}
    for k, (q, dq, tau, ddq, f_local) in enumerate(states(model, seed=len(name))):
        fext, fw = world_forces(model, data, q, f_local)
        checks = {}
        rbd.aba(fm.mi, fm.mf, fm.grav, q, dq, tau, fw, *w.arrays, out)
        checks["aba"] = (out.copy(), pin.aba(model, data, q, dq, tau, fext))
        rbd.rnea(fm.mi, fm.mf, fm.grav, q, dq, ddq, fw, *w.arrays[:3], out)
        checks["rnea"] = (out.copy(), pin.rnea(model, data, q, dq, ddq, fext))
        rbd.gravity(fm.mi, fm.mf, fm.grav, q, *w.arrays[:3], out)
        checks["g"] = (out.copy(), pin.computeGeneralizedGravity(model, data, q))
        rbd.coriolis_t(fm.mi, fm.mf, q, dq, *w.arrays[:3], out)
        checks["C^T dq"] = (out.copy(), pin.computeCoriolisMatrix(model, data, q, dq).T @ dq)
        rbd.crba(fm.mi, fm.mf, q, *w.arrays[:3], M)
        Mp = pin.crba(model, data, q)
        checks["crba"] = (M.copy(), np.triu(Mp) + np.triu(Mp, 1).T)
        # a point on the last body, offset in its joint frame
        body = n - 1 - (k % n)
        off = np.array([0.05, -0.02, 0.1])
        rbd.placements(fm.mi, fm.mf, q, *w.arrays[:3])
        R = w.fr[body, :9].reshape(3, 3)
        p = w.fr[body, 9:] + R @ off
        rbd.point_jacobian(fm.mi, w.vec, body, p[0], p[1], p[2], J)
        pin.computeJointJacobians(model, data, q)
        Jj = pin.getJointJacobian(model, data, body + 1, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).reshape(6, n)
        Jp = Jj[:3] - pin.skew(p - data.oMi[body + 1].translation) @ Jj[3:]  # v_p = v_o + w x (p - o)
        checks["point jacobian"] = (J.copy(), Jp)
        tau_f = np.zeros(n)
        F = f_local[0, :3]
        rbd.force_torques(fm.mi, w.vec, body, p[0], p[1], p[2], F[0], F[1], F[2], tau_f)
        checks["J^T F"] = (tau_f, Jp.T @ F)
        # the flange wrench estimate (joint_firmware.kernels.flange_wrench): the damped least squares of
        # J^T w = r with Pinocchio's Jacobian of the last body's origin and numpy's solve as the oracle. The
        # damping (1e-9) makes J J^T + eps I as ill-conditioned as 1e9 for arms of fewer than 6 joints and
        # near singular postures (random q has some), so the two solutions agree to 1e-6 and explain r to 1e-4.
        from joint_firmware import kernels as fk
        J6 = pin.getJointJacobian(model, data, n, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).reshape(6, n)
        r = J6.T @ np.concatenate([f_local[0, :3], f_local[0, 3:] * 0.1])
        got = np.zeros(8)
        fk.flange_wrench(fm.mi, fm.mf, q, r, *w.arrays[:3], np.zeros((6, n)), np.zeros((6, 7)), got)
        ref = np.linalg.solve(J6 @ J6.T + 1e-9 * np.eye(6), J6 @ r)
        assert np.max(np.abs(got[:6] - ref)) <= 1e-6 * np.max(np.abs(ref)), (name, k, got, ref)
        assert np.allclose(got[6:], [np.linalg.norm(got[:3]), np.linalg.norm(got[3:6])], rtol=1e-12)
        assert np.max(np.abs(J6.T @ got[:6] - r)) <= 1e-4 * np.max(np.abs(r)), (name, k)  # it explains r
        for what, (got, ref) in checks.items():
            ok, err = close(got, ref)
            assert ok, f"{name} state {k}: {what} differs from Pinocchio by {err:.3g}"
            worst[what] = max(worst.get(what, 0.0), err)
    assert set(worst) == {"aba", "rnea", "g", "C^T dq", "crba", "point jacobian", "J^T F"}


def test_the_flat_model_refuses_a_prismatic_joint():
    model = pin.Model()
    model.addJoint(0, pin.JointModelPZ(), pin.SE3.Identity(), "slider")
    with pytest.raises(ValueError, match="slider.*revolute"):
        rbd.FlatModel.from_pinocchio(model)


def test_tree_arm_has_a_branch_and_unaligned_axes():
    """The test robot is what it claims to be (else the agreement above would prove less)."""
    model = ROBOTS["tree_arm"]
    fm = rbd.FlatModel.from_pinocchio(model)
    assert list(fm.mi) == [-1, 0, 1, 0, 3]  # j2 and j4 both hang on link 1
    axes = fm.mf[:, rbd.AX:rbd.AX + 3]
    unaligned = [a for a in axes if np.count_nonzero(np.abs(a) > 1e-12) > 1]
    assert len(unaligned) == 2
    assert {int(np.argmax(np.abs(a))) for a in axes if np.count_nonzero(np.abs(a) > 1e-12) == 1} == {0, 1, 2}


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_the_speed_limiters_scale_agrees_with_pinocchio_on_random_states(name):
    """kernels.pfl_scale (power and force limiting: M's Cholesky factor, each joint origin's Jacobian, the
    effective mass along the point's motion and ISO/TS 15066's permissible speed) against the same
    quantity from Pinocchio's CRBA and joint Jacobians with numpy's inverse, on random states; for each
    region of the standard."""
    from joint_firmware import kernels as fk
    from joint_firmware.iso15066 import REGIONS
    model = ROBOTS[name]
    data = model.createData()
    fm = rbd.FlatModel.from_pinocchio(model)
    n = model.nv
    work, M, L, J, y = rbd.Work(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros((3, n)), np.zeros(n)
    checked = 0
    for (q, dq, *_), region in zip(states(model, 11), list(REGIONS.values()) * STATES):
        Mp = pin.crba(model, data, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        pin.computeJointJacobians(model, data, q)
        m_inv, ref = np.linalg.inv(Mp), 1.0
        for b in range(1, n + 1):
            Jb = np.reshape(pin.getJointJacobian(model, data, b, pin.LOCAL_WORLD_ALIGNED), (6, n))[:3]
            v = Jb @ dq
            speed = float(np.linalg.norm(v))
            if speed < 1e-9:
                continue
            ju = Jb.T @ (v / speed)
            ref = min(ref, region.permissible_speed_m_s(1.0 / float(ju @ m_inv @ ju)) / speed)
        got = fk.pfl_scale(fm.mi, fm.mf, q, dq, *work.arrays[:3], M, L, J, y, region.force_transient_N,
                           region.stiffness_N_m, region.mass_kg)
        assert got == pytest.approx(ref, rel=REL, abs=1e-12), (q, dq, region.key)
        checked += ref < 1.0
    # the limit binds in many states, not only the cap at 1 (sea1's one frame origin lies on its axis: 1 always)
    assert checked >= 100 if n > 1 else checked == 0
