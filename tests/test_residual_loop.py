"""The residual in the closed loop: a joint-torque step on the 7-DoF arm, timed bus, default encoder noise.

Each case is a pair of runs with the same seed, with and without the step (thresholds raised so that
nothing reacts); the step's effect on r is the difference of the two, compared tick by tick with the
sampled first-order response A (1 - exp(-K_O t)) (the firmware samples at k dt, the step starts on a
sample). Beside the firmware runs an observer of the same class, model, gain and friction model fed
the plant's true q, q' and joint torque at the sampling instants: what the observer does with exact
inputs. docs/FIRMWARE.md has the figures.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from arm_description import override_drives
from hil_sim import scenario
from hil_sim.contacts import ForceProfile
from hil_sim.loop import Loop
from hil_sim.scenario import HostCommand
from joint_firmware import kernels
from joint_firmware.observer import MomentumObserver

STEPS = [(2, 10.0), (4, 10.0), (6, 5.0)]
WINDOW_S = 0.2
THRESHOLDS = ("contact_accel_Nm", "contact_nominal_Nm", "collision_accel_Nm", "collision_nominal_Nm")


def _t0(mode: str) -> float:
    return 1.0 if mode == "moving" else 0.5  # moving: in the middle of free_motion's first move


@functools.lru_cache(maxsize=None)
def _run(mode: str, joint: int, amp: float, noise: float, step: bool, link_bits: int = 20):
    """(firmware r, true-input r) per tick, the step's first tick and K_O of the stepped joint."""
    t0 = _t0(mode)
    over = {"sensors.encoder_noise_counts": str(noise), "duration_s": str(t0 + WINDOW_S + 0.01), "bus.model": "timed"}
    over.update({f"{name}_j{j}": "300" for name in THRESHOLDS for j in range(1, 8)})
    sc = scenario.load("free_motion", over)
    if mode == "brake":
        sc.commands = []  # never enabled: the brakes hold the rotors
    elif mode == "hold":
        sc.commands = [c for c in sc.commands if c.cmd == "enable"]  # the PD holds the start pose
    if step:
        sc.forces = [ForceProfile("step", "step", start_s=t0, amplitude=amp, joint=joint)]
    if link_bits != 20:
        sc.robot = override_drives(sc.robot, dict(link_encoder_bits=link_bits))
    loop = Loop(sc)
    assert loop.bus.model == "timed"
    fw, pl = loop.fw, loop.plant
    K, D = sc.robot.array("stiffness_Nm_rad"), sc.robot.array("damping_Nms_rad")
    side = MomentumObserver(fw.cfg.model, fw.observer.k.copy(), fw.dt, friction=fw.observer.fric.copy())
    sampled = [pl.q.copy(), pl.dq.copy(), K * (pl.theta - pl.q) + D * (pl.dtheta - pl.dq)]
    r_fw, r_true = [], []

    def on(lp):
        r_fw.append(lp.fw.r.copy())
        r_true.append(side.step(*sampled))  # the state this tick's SYNC sampled (before the plant's step)
        p = lp.plant
        sampled[:] = [p.q.copy(), p.dq.copy(), K * (p.theta - p.q) + D * (p.dtheta - p.dq)]
    loop.run(on_tick=on)
    assert not any(kind in ("contact", "collision") for _, kind, _, _ in fw.events)
    return np.array(r_fw), np.array(r_true), int(round(t0 / fw.dt)), float(fw.observer.k[joint - 1]), fw.dt


def _response(mode: str, joint: int, amp: float, noise: float, which: int, link_bits: int = 20) -> dict:
    """Max error against A (1 - exp(-K_O t)) and leakage (fractions of A), the 63.2 % time (s), the mean
    over the window's last 50 ms (fraction of A)."""
    a = _run(mode, joint, amp, noise, True, link_bits)
    b = _run(mode, 0, 0.0, noise, False, link_bits)  # the run without a step is the same for every joint
    k0, k_o, dt = a[2], a[3], a[4]
    n = int(round(WINDOW_S / dt)) + 1
    d = a[which][k0:k0 + n] - b[which][k0:k0 + n]
    t = np.arange(n) * dt
    y = d[:, joint - 1] / amp
    err = float(np.max(np.abs(y - (1 - np.exp(-k_o * t)))))
    leak = float(np.max(np.abs(np.delete(d, joint - 1, axis=1)))) / amp
    i = int(np.argmax(y >= 1 - math.exp(-1)))
    tau = t[i - 1] + (1 - math.exp(-1) - y[i - 1]) / (y[i] - y[i - 1]) * dt
    return dict(err=err, leak=leak, tau_s=tau, tau_model_s=1.0 / k_o, end=float(np.mean(y[-50:])))


CASES = [(mode, joint, amp) for mode in ("brake", "hold", "moving") for joint, amp in STEPS]


@pytest.mark.parametrize("mode,joint,amp", CASES)
def test_fed_the_true_state_the_observer_in_the_loop_is_the_sampled_first_order_lag(mode, joint, amp):
    # GIVEN the observer's class, model, gain and friction model fed the plant's true state in the loop
    res = _response(mode, joint, amp, 0.3, which=1)
    # THEN the step's effect is A (1 - exp(-K_O t)) within 3 % of the step tick by tick, its 63.2 % point
    # within 3 % of 1/K_O, and no other joint moves by 3 % of the step
    assert res["err"] < 0.03, res
    assert res["tau_s"] == pytest.approx(res["tau_model_s"], rel=0.03), res
    assert res["leak"] < 0.03, res


@pytest.mark.parametrize("mode,joint,amp", CASES)
def test_the_firmware_residual_settles_on_the_step_without_a_friction_or_damping_bias(mode, joint, amp):
    # GIVEN the firmware's own residual on its sensing (20-bit link encoders, 0.3-count noise)
    res = _response(mode, joint, amp, 0.3, which=0)
    # THEN over the last 50 ms of the window it sits on the step within 1 % (without the friction model a
    # held arm's r settled at 0.974-0.978 of the step)
    assert res["end"] == pytest.approx(1.0, abs=0.01), res


@pytest.mark.xfail(strict=True, reason="measured 2026-12-17, 0.3-count noise: max error 7.3-10.9 % of the step, "
                   "leakage 4.0-22.4 %, 63.2 % point 8.1-11.4 ms; noise-free encoders: 6.1-12.9 %, 4.3-29.5 %, "
                   "8.5-11.3 ms. The link velocity estimated from the 20-bit link encoder (its quantization and "
                   "noise, against the estimator's lag) is the rest: the same observer fed the true state meets 1 % "
                   "(the test above), and so does the firmware with 24-bit link encoders (the tests below); docs/FIRMWARE.md")
@pytest.mark.parametrize("mode", ["hold", "moving"])
@pytest.mark.parametrize("noise, limit", [(0.3, 0.05), (0.0, 0.03)])
def test_the_firmware_residual_meets_the_targets_on_real_sensing(mode, noise, limit):
    for joint, amp in STEPS:
        res = _response(mode, joint, amp, noise, which=0)
        assert res["err"] < limit and res["leak"] < limit, (joint, res)
        assert res["tau_s"] == pytest.approx(res["tau_model_s"], rel=limit), (joint, res)


FINE_LINK_BITS = 24  # the LINK_COUNTS signal's width: absolute link encoders of 24 bits and more are sold


@pytest.mark.parametrize("mode", ["brake", "hold", "moving"])
def test_with_24_bit_link_encoders_the_firmware_residual_meets_the_targets_at_default_noise(mode):
    # GIVEN the same arm and firmware with 24-bit link encoders (16 times finer than the default's 20 bits),
    # 0.3-count noise
    for joint, amp in STEPS:
        res = _response(mode, joint, amp, 0.3, which=0, link_bits=FINE_LINK_BITS)
        # THEN the firmware's residual is the sampled first-order lag within 5 % of the step, its 63.2 % point
        # within 5 % of 1/K_O, and no other joint moves by 5 % of the step (measured 2026-12-17: 1.5-2.4 %,
        # 9.70-10.13 ms, 1.0-4.2 %)
        assert res["err"] < 0.05 and res["leak"] < 0.05, (joint, res)
        assert res["tau_s"] == pytest.approx(res["tau_model_s"], rel=0.05), (joint, res)


@pytest.mark.parametrize("mode", ["brake", "hold", pytest.param("moving", marks=pytest.mark.xfail(
    strict=True, reason="measured 2026-12-17: noise-free 24-bit encoders in motion: leakage 1.7-5.6 %, 63.2 % "
    "point 9.62-10.07 ms (3 % asked); with 0.3-count noise the same cases meet 5 % (the test above): the noise "
    "dithers the quantization the estimator differentiates"))])
def test_with_noise_free_24_bit_link_encoders_the_firmware_residual_meets_3_percent(mode):
    for joint, amp in STEPS:
        res = _response(mode, joint, amp, 0.0, which=0, link_bits=FINE_LINK_BITS)
        assert res["err"] < 0.03 and res["leak"] < 0.03, (joint, res)
        assert res["tau_s"] == pytest.approx(res["tau_model_s"], rel=0.03), (joint, res)


def _friction_run(joint: int, v_rad_s: float, delta_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The firmware without a friction model moves one joint out by delta_rad and back at v_rad_s:
    its estimated velocity and residual on that joint over the constant-velocity ticks."""
    over = {"sensors.encoder_noise_counts": "0.3", "bus.model": "timed", f"v_max_rad_s_j{joint}": str(v_rad_s)}
    over.update({f"friction_{name}_j{j}": "0" for name in ("viscous_Nms_rad", "coulomb_Nm") for j in range(1, 8)})
    leg_s = delta_rad / v_rad_s + v_rad_s / 4.0 + 0.3  # cruise, the two ramps at 4 rad/s^2, a pause
    over["duration_s"] = str(0.2 + 2 * leg_s)
    sc = scenario.load("free_motion", over)
    out = sc.q0_rad.copy()
    out[joint - 1] += delta_rad
    sc.commands = [HostCommand(0.05, "enable"), HostCommand(0.2, "move", list(out)),
                   HostCommand(0.2 + leg_s, "move", list(sc.q0_rad))]
    loop = Loop(sc)
    v, r = [], []

    def on(lp):
        fw = lp.fw
        if not fw.accelerating and abs(fw.dq_ref[joint - 1]) > 0.99 * v_rad_s:
            v.append(fw.dq[joint - 1])
            r.append(fw.r[joint - 1])
    loop.run(on_tick=on)
    return np.array(v), np.array(r)


@pytest.mark.parametrize("joint", [1, 4, 6])
def test_link_friction_identified_from_constant_velocity_moves_is_the_arm_descriptions(joint):
    # GIVEN the firmware with its friction model off, moving one joint out and back at 0.25 and 1 rad/s:
    # at constant velocity the residual is minus the link friction (the exact model leaves nothing else)
    vs, rs = zip(*(_friction_run(joint, v, 0.6) for v in (0.25, 1.0)))
    v, r = np.concatenate(vs), np.concatenate(rs)
    assert len(v) > 500 and (v > 0).any() and (v < 0).any()
    # WHEN tau_f = f_v q' + f_c sign(q') is fitted to -r by least squares
    (f_v, f_c), *_ = np.linalg.lstsq(np.column_stack([v, np.sign(v)]), -r, rcond=None)
    # THEN it is the arm description's link friction, which the firmware takes as its model (within 10 %)
    robot = scenario.load("free_motion").robot
    assert f_v == pytest.approx(robot.array("friction_viscous_link_Nms_rad")[joint - 1], rel=0.10)
    assert f_c == pytest.approx(robot.array("friction_coulomb_link_Nm")[joint - 1], rel=0.10)


def _held_residual(over: dict) -> tuple[np.ndarray, np.ndarray]:
    """The PD holding the ready pose for 2.5 s: mean r and the double-encoder torque over the last 0.5 s."""
    sc = scenario.load("free_motion", {"duration_s": "2.5", "bus.model": "timed", **over})
    sc.commands = [c for c in sc.commands if c.cmd == "enable"]
    loop = Loop(sc)
    rs, tau = [], []

    def on(lp):
        rs.append(lp.fw.r.copy())
        tau.append(lp.fw._est[kernels.EST_TAU_ENC].copy())
    loop.run(on_tick=on)
    return np.mean(rs[-500:], axis=0), np.mean(tau[-500:], axis=0)


def test_the_strain_gauge_fusion_takes_a_stiffness_calibration_error_out_of_the_residual():
    # GIVEN joint stiffnesses calibrated 3 % high: the double-encoder torque is 3 % high, and a held arm's r
    # carries minus that share of each joint's load (joint 4 holds about 19 Nm)
    r_off, tau = _held_residual({"sensors.stiffness_cal_error": "0.03"})
    assert r_off[3] == pytest.approx(-0.03 / 1.03 * tau[3], rel=0.1) and abs(r_off[3]) > 0.4
    # WHEN the strain-gauge fusion corrects the torque (0.2 s time constant)
    r_on, _ = _held_residual({"sensors.stiffness_cal_error": "0.03", "sg_fusion_s": "0.2"})
    # THEN that bias is gone from every joint, to within the gauge's own drift (its gain follows the
    # module's temperature) and noise
    assert np.all(np.abs(r_on) < 0.05), r_on
