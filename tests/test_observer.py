"""Momentum observer: r = K_O / (s + K_O) tau_ext, decoupled per joint (synthetic exact inputs)."""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from arm_description import load_builtin
from joint_firmware.observer import MomentumObserver

K_O = 100.0
DT = 0.001
SUB = 10  # rigid-body simulation at 0.1 ms between the 1 kHz observer samples


TAU_LAG_S = 0.001


def _simulate(joint: int, step_Nm: float, t_step: float, seconds: float, model_for_observer=None):
    """A moving 7-DoF arm under PD + gravity; tau_ext steps on one joint. Returns times and residuals.

    The joint torque changes continuously, as an elastic joint's spring torque does (the PD's command
    reaches it through a TAU_LAG_S first-order lag); the observer is fed its value at the samples."""
    robot = load_builtin("lwr7")
    model = robot.model
    data = model.createData()
    obs = MomentumObserver(model_for_observer or model, np.full(7, K_O), DT)
    q = np.deg2rad([0, -45, 0, -135, 0, 90, 45])
    dq = np.zeros(7)
    # gains scaled to each joint's inertia (30 rad/s, damping ratio 0.7): stable as a 1 kHz discrete law
    Mjj = np.diag(pin.crba(model, data, q))
    kp, kd = Mjj * 30.0 ** 2, Mjj * 2 * 0.7 * 30.0
    q0 = q.copy()
    tau_J = pin.computeGeneralizedGravity(model, data, q)
    ts, rs = [], []
    for k in range(int(seconds / DT)):
        t = k * DT
        # a brisk reference on joints 1, 2 and 4 so that M(q), C(q, q') and g(q) all change
        ref = q0 + 0.3 * np.sin(2 * math.pi * 1.0 * t) * np.array([1, 0.5, 0, 0.7, 0, 0, 0])
        tau_cmd = pin.computeGeneralizedGravity(model, data, q) + kp * (ref - q) - kd * dq  # held over the tick
        ts.append(t)
        rs.append(obs.step(q, dq, tau_J).copy())
        tau_ext = np.zeros(7)
        for s in range(SUB):
            h = DT / SUB
            tau_start = tau_J
            tau_J = tau_cmd + (tau_J - tau_cmd) * math.exp(-h / TAU_LAG_S)
            tau_mid = 0.5 * (tau_start + tau_J)  # over the substep
            tt = t + s * DT / SUB
            tau_ext[:] = 0.0
            if tt >= t_step:
                tau_ext[joint - 1] = step_Nm

            def f(q_, dq_):
                return pin.aba(model, data, q_, dq_, tau_mid + tau_ext)
            a1 = f(q, dq)
            a2 = f(q + 0.5 * h * dq, dq + 0.5 * h * a1)
            a3 = f(q + 0.5 * h * (dq + 0.5 * h * a1), dq + 0.5 * h * a2)
            a4 = f(q + h * (dq + 0.5 * h * a2), dq + h * a3)
            q = q + h * dq + h * h / 6 * (a1 + a2 + a3)
            dq = dq + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
    return np.array(ts), np.array(rs)


@pytest.mark.parametrize("joint", [1, 3, 6])
def test_residual_follows_a_torque_step_through_a_first_order_lag(joint):
    step = 10.0
    t_step = 0.2
    ts, rs = _simulate(joint, step, t_step, 0.45)
    j = joint - 1
    k_step = int(round(t_step / DT))
    before = rs[:k_step]
    assert np.max(np.abs(before)) < 0.05  # exact model, exact inputs: nothing before the step
    # at t = t_step + 1/K_O: 63.2 % for the continuous lag (the discrete observer's pole is exp(-K_O dt))
    k_tau = k_step + int(round(1.0 / K_O / DT))
    assert rs[k_tau, j] / step == pytest.approx(1 - math.exp(-1), rel=0.05)
    # settles within 1 %
    assert np.max(np.abs(rs[k_step + int(0.1 / DT):, j] - step)) < 0.01 * step
    # decoupled: the other joints stay near zero
    others = np.delete(rs[k_step:], j, axis=1)
    assert np.max(np.abs(others)) < 0.02 * step


@pytest.mark.parametrize("joint", [1, 3, 6])
def test_the_step_response_is_the_sampled_first_order_lag_tick_by_tick(joint):
    # GIVEN exact inputs and a step that starts on a sample
    step, k_step = 10.0, 200
    _, rs = _simulate(joint, step, k_step * DT, 0.45)
    t = np.arange(250) * DT
    # THEN r_k is A (1 - exp(-K_O k dt)) within 0.5 % of the step on every tick (the discrete pole is
    # exp(-K_O dt); with the pole at 1 - K_O dt instead the gap would reach 1.9 % at t = 1/K_O)
    err = rs[k_step:k_step + 250, joint - 1] - step * (1 - np.exp(-K_O * t))
    assert np.max(np.abs(err)) < 0.005 * step


def test_a_model_error_shows_up_in_the_residual_but_no_external_torque_does():
    robot = load_builtin("lwr7")
    heavier = robot.with_mass_scale(1.05).model
    _, rs = _simulate(3, 0.0, 10.0, 0.3, model_for_observer=heavier)
    assert np.max(np.abs(rs)) > 0.2  # 5 % mass error is visible (mostly gravity on joints 2 and 4)
    _, rs_exact = _simulate(3, 0.0, 10.0, 0.3)
    assert np.max(np.abs(rs_exact)) < 0.05


def test_the_observer_keeps_its_residual_of_the_last_ticks_for_the_force_estimate():
    """st's history rows (kernels.ST_HIST): after each step, row h holds r of h + 1 ticks before, which the
    identification's lag-free force estimate looks back on (kernels.contact_force); a reset clears them."""
    from joint_firmware import kernels
    model = load_builtin("lwr7").model
    obs = MomentumObserver(model, np.full(7, K_O), DT)
    rng = np.random.default_rng(5)
    q = np.deg2rad([0, -45, 0, -135, 0, 90, 45])
    seen = [obs.step(q, np.zeros(7), np.zeros(7))]
    for _ in range(kernels.HIST_TICKS + 3):
        q = q + rng.normal(0.0, 1e-3, 7)
        seen.append(obs.step(q, rng.normal(0.0, 0.1, 7), rng.normal(0.0, 5.0, 7)))
        assert np.abs(seen[-1]).max() > 0.0
        for h in range(min(kernels.HIST_TICKS, len(seen) - 1)):
            np.testing.assert_array_equal(obs.st[kernels.ST_HIST + h], seen[-2 - h])
    obs.reset(q, np.zeros(7), np.zeros(7))
    assert not obs.st[kernels.ST_HIST:].any()
