"""Firmware against the plant through the lockstep loop: free motion, model error, isolation, a collision."""
from __future__ import annotations

import copy

import numpy as np
import pinocchio as pin
import pytest

from arm_description import override_drives
from hil_sim import scenario
from hil_sim.contacts import ForceProfile, LinkPoint
from hil_sim.loop import Loop
from joint_firmware import params as P
from joint_firmware.observer import MomentumObserver

NOMINAL = np.array(P.per_joint(P.defaults(), "collision_nominal_Nm", 7))
ACCEL = np.array(P.per_joint(P.defaults(), "collision_accel_Nm", 7))


def _worst_ratio(sc) -> tuple[np.ndarray, Loop]:
    loop = Loop(sc)
    worst = np.zeros(7)

    def on(lp):
        nonlocal worst
        if lp.t_s > 0.1:
            worst = np.maximum(worst, np.abs(lp.fw.r) / (ACCEL if lp.fw.accelerating else NOMINAL))
    loop.run(on_tick=on)
    return worst, loop


def test_free_motion_with_an_exact_model_and_ideal_angle_sensors_keeps_r_below_5_percent():
    # GIVEN the fast point-to-point motions of free_motion driven by the firmware, and beside it the firmware's
    # own estimator (same steady-state gains) and observer (same model, same K_O) fed the plant's true angles,
    # sampled each tick: ideal sensors, no noise and no quantization; tau_J from the firmware's sensing
    sc = scenario.load("free_motion", {"sensors.encoder_noise_counts": "0"})
    sc.robot = override_drives(sc.robot, dict(friction_viscous_link_Nms_rad=0.0, friction_coulomb_link_Nm=0.0))
    loop = Loop(sc)
    fw = loop.fw
    est = copy.deepcopy(fw.estimator)
    obs = MomentumObserver(fw.cfg.model, fw.observer.k.copy(), fw.dt)
    worst = np.zeros(7)
    moved = np.zeros(7)

    started = False

    def on(lp):
        nonlocal worst, started
        q, th = lp.plant.q.copy(), lp.plant.theta.copy()
        if not started:  # as the firmware does with its first valid reading
            est.reset(np.concatenate([q, th]))
            started = True
            return
        est.step(np.concatenate([q, th]))
        r = obs.step(q, est.x[1, :7].copy(), fw.sensing.K * (th - q))
        if lp.t_s > 0.1:
            worst = np.maximum(worst, np.abs(r) / (ACCEL if fw.accelerating else NOMINAL))
            np.maximum(moved, np.abs(lp.plant.dq), out=moved)
    loop.run(on_tick=on)
    # THEN the motion itself leaves |r| below 5 % of the active collision threshold on every joint
    assert np.all(worst < 0.05), worst
    assert np.all(moved[:6] > 0.5), moved  # and the motion was fast: every moved joint above 0.5 rad/s


@pytest.mark.xfail(strict=True, reason="measured 9.6 % of the collision threshold on joint 2 (2026-12-17, with the "
                   "observer's trapezoid, exact pole, damping and friction terms; 10.1 % before them): the 20-bit "
                   "link encoder's quantization in the velocity estimate, times K_O M; with ideal angles the test "
                   "above passes; see docs/FIRMWARE.md")
def test_free_motion_with_an_exact_model_and_noise_free_20_bit_encoders_keeps_r_below_5_percent():
    sc = scenario.load("free_motion", {"sensors.encoder_noise_counts": "0"})
    sc.robot = override_drives(sc.robot, dict(friction_viscous_link_Nms_rad=0.0, friction_coulomb_link_Nm=0.0))
    worst, _ = _worst_ratio(sc)
    assert np.all(worst < 0.05), worst


def test_free_motion_with_an_exact_model_and_24_bit_link_encoders_keeps_r_below_5_percent():
    # GIVEN free_motion as shipped (0.3-count noise, the plant's link friction) with 24-bit link encoders
    sc = scenario.load("free_motion")
    sc.robot = override_drives(sc.robot, dict(link_encoder_bits=24))
    worst, _ = _worst_ratio(sc)
    # THEN the motion leaves |r| below 5 % of the active collision threshold on every joint (measured
    # 2026-12-17: at most 2.7 %, joint 2; 14.5 % with the default 20 bits)
    assert np.all(worst < 0.05), worst


def test_free_motion_with_5_percent_mass_error_stays_below_the_thresholds_at_default_settings():
    worst, loop = _worst_ratio(scenario.load("model_error"))
    assert np.all(worst < 1.0), worst
    assert not any(kind in ("contact", "collision") for _, kind, _, _ in loop.fw.events)
    assert np.max(worst) > 0.05  # the model error is really there


@pytest.mark.parametrize("link", range(1, 8))
def test_isolation_names_the_link_in_contact(link):
    # GIVEN the arm holding still and a force ramping up on one link, pointing where it turns that link's joint
    sc = scenario.load("free_motion", {"duration_s": "0.9"})
    sc.commands = [c for c in sc.commands if c.cmd == "enable"]
    sc.robot = override_drives(sc.robot, dict(friction_coulomb_link_Nm=0.0))
    q = sc.q0_rad
    model = sc.robot.model.copy()
    offset = np.array([0.1, 0.1, 0.1])  # a point with a real lever about its own joint (tool-sized)
    point = LinkPoint(link, offset)
    frame = model.addFrame(pin.Frame("probe", link, 0, pin.SE3(np.eye(3), offset), pin.FrameType.OP_FRAME))
    Jt = pin.computeFrameJacobian(model, model.createData(), q, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3].T
    # the force that loads its own joint at 1.5x that joint's threshold while loading the proximal joints as
    # little as the geometry allows (least squares on their threshold-scaled torques)
    A, b = Jt[: link - 1] / NOMINAL[: link - 1, None], Jt[link - 1]
    G = A.T @ A + 1e-9 * np.eye(3)
    F = np.linalg.solve(G, b)
    F *= 1.5 * NOMINAL[link - 1] / (b @ F)
    sc.forces = [ForceProfile("push", "ramp", start_s=0.5, amplitude=float(np.linalg.norm(F)), duration_s=0.2,
                              point=point, direction=F / np.linalg.norm(F))]
    loop = Loop(sc)
    loop.run()
    detections = [(kind, joint, iso) for _, kind, joint, iso in loop.fw.events if kind in ("contact", "collision")]
    assert any(kind == "collision" for kind, _, _ in detections), f"must be detected: {detections}"
    # THEN isolation names exactly that link: no joint beyond it can carry a residual, and its own joint
    # becomes significant while the force lasts (a proximal joint with a longer lever may trip first,
    # when the bound is still lower; it only tightens)
    bounds = [iso for _, kind, _, iso in loop.fw.events if kind in ("contact", "collision", "isolation")]
    assert max(bounds) == link, loop.fw.events
    assert all(iso <= link for iso in bounds)


def test_the_default_scenario_detects_the_hand_and_reacts():
    loop = Loop(scenario.load("hand_impact"))
    loop.run()
    truth = loop.plant.truth["hand"]
    collisions = [(t, j, iso) for t, kind, j, iso in loop.fw.events if kind == "collision"]
    assert truth.onset_s is not None and collisions
    delay_ms = (collisions[0][0] * loop.dt - truth.onset_s) * 1e3
    assert 0 < delay_ms < 20
    assert collisions[0][2] <= truth.link  # isolation is a lower bound on the link in contact
    states = [s.name for _, s in loop.fw.sm.history]
    assert states[:5] == ["INIT", "DISABLED", "OPERATIONAL", "CONTACT", "REACTION"]
    assert states[-2:] == ["HOLD", "OPERATIONAL"]  # held, then acknowledged by the host


ESCALATION = """
robot = "lwr7"
duration_s = 2.0
seed = 2
command_frames = "fd"
[initial]
q_deg = [0, -45, 0, -135, 0, 90, 45]
[sensors]
encoder_noise_counts = 0.3
[[force]]
name = "press"
shape = "step"
start_s = 1.2
amplitude = 7.5    # Nm on joint 1: between its contact (3.5 Nm) and collision (10 Nm) thresholds
joint = 1
[[command]]
t_s = 0.05
cmd = "enable"
[[command]]
t_s = 0.2
cmd = "move"
q_deg = [{target}, -45, 0, -135, 0, 90, 45]
duration_s = 2.5
"""


def test_a_contact_that_persists_while_the_arm_moves_into_it_escalates_to_a_collision_reaction():
    """GIVEN a steady 7.5 Nm external torque on joint 1 (contact level: above its 3.5 Nm contact threshold,
    below the 10 Nm collision threshold) that starts in the middle of a slow move WHEN the move keeps driving
    the arm into it THEN the contact is declared, and after contact_escalation_s (0.25 s by default, to the
    tick) a collision on joint 1 follows with the strategy's reaction; with escalation off the arm presses on
    in CONTACT; and when the arm stands still (a move to where it is) the contact stays a contact."""
    from hil_sim.run import run_scenario
    res = run_scenario(scenario.parse(ESCALATION.format(target=60)))
    kinds = [(d["kind"], d["joint"]) for d in res.detections]
    assert kinds[:2] == [("contact", 1), ("collision", 1)], res.detections
    contact_t, collision_t = res.detections[0]["t_s"], res.detections[1]["t_s"]
    assert 1.2 < contact_t < 1.25 and collision_t - contact_t == pytest.approx(0.25, abs=1e-9)
    assert [s for _, s in res.reflex][-2:] == ["REACTION", "HOLD"]
    assert res.internal["contact_escalations"] == 1
    off = run_scenario(scenario.parse(ESCALATION.format(target=60), overrides={"contact_escalation_s": "0"}))
    assert "collision" not in [d["kind"] for d in off.detections] and "REACTION" not in [s for _, s in off.reflex]
    still = run_scenario(scenario.parse(ESCALATION.format(target=0)))
    assert [d["kind"] for d in still.detections] == ["contact"] and still.reflex[-1][1] == "CONTACT"


def test_a_driven_press_ends_when_the_residuals_stay_quiet_and_a_later_contact_at_standstill_stays_a_contact():
    """GIVEN a 0.1 s push of 7.5 Nm on joint 1 in the middle of a slow move (a driven contact, too short to
    escalate) and, after the move has ended, a steady 7.5 Nm push on the standing arm WHEN the residuals
    were below the contact thresholds for longer than contact_escalation_s between the two THEN the first
    episode is over: the second push is a contact that nobody drove into and it is never escalated; and
    WHEN a steady push starts in the move's last 0.15 s THEN it escalates 0.25 s after its contact, when the
    move is over (the press outlasts the move that drove into it)."""
    from hil_sim.run import run_scenario
    text = ESCALATION.format(target=60).replace("duration_s = 2.0", "duration_s = 3.6").replace(
        'shape = "step"\nstart_s = 1.2', 'shape = "pulse"\nstart_s = 1.2\nduration_s = 0.1')
    later = text + '[[force]]\nname = "lean"\nshape = "step"\nstart_s = 3.0\namplitude = 7.5\njoint = 1\n'
    res = run_scenario(scenario.parse(later))
    assert [d["kind"] for d in res.detections] == ["contact", "contact"], res.detections
    assert 1.2 < res.detections[0]["t_s"] < 1.25 and 3.0 < res.detections[1]["t_s"] < 3.05
    assert res.internal["contact_escalations"] == 0 and res.reflex[-1][1] == "CONTACT"
    # a push that starts in the move's last 0.15 s: driven, and escalated after the move has ended
    end = text.replace('shape = "pulse"\nstart_s = 1.2\nduration_s = 0.1', 'shape = "step"\nstart_s = 2.55')
    res = run_scenario(scenario.parse(end))
    # the contact flickers while the move decelerates (its thresholds step up); one press all the same
    contact_t = res.detections[0]["t_s"]
    (collision_t,) = [d["t_s"] for d in res.detections if d["kind"] == "collision"]
    assert 2.55 < contact_t < 2.6 and collision_t - contact_t == pytest.approx(0.25, abs=1e-9)
    assert collision_t > 2.7 + 0.01 and res.internal["contact_escalations"] == 1  # the move ended at 2.7 s


CARTESIAN = {"cart_contact_force_N": "12", "cart_collision_force_N": "24", "cart_contact_moment_Nm": "2",
             "cart_collision_moment_Nm": "4"}


def test_cartesian_thresholds_on_the_flange_wrench_estimate_detect_what_the_joint_thresholds_let_pass():
    """GIVEN a 40 N push on the 7-DoF arm's flange (a [[force]] at link 7's frame origin, sideways) with the
    joint collision thresholds raised out of reach WHEN the Cartesian thresholds are off THEN nothing is
    declared a collision; WHEN they are set (12/24 N, 2/4 Nm) THEN a collision follows within a few ticks of
    the push, and the firmware's flange force estimate is the push within 25 % (measured 31.7 N for 40 N: the
    residual's own error on real sensing, issue 19; from the true external torque the kernel gives 40 N
    exactly, test_rbd). Free motion with a 5 % model error still raises nothing with them set."""
    from hil_sim.run import run_scenario
    push = """
robot = "lwr7"
duration_s = 0.9
seed = 2
command_frames = "fd"
[initial]
q_deg = [0, -45, 0, -135, 0, 90, 45]
[[force]]
name = "push"
shape = "step"
start_s = 0.5
amplitude = 40.0
link = 7
offset_m = [0.0, 0.0, 0.0]
direction = [0.0, 1.0, 0.0]
[[command]]
t_s = 0.05
cmd = "enable"
"""
    high = {f"collision_{p}_Nm_j{j}": "300" for p in ("accel", "nominal") for j in range(1, 8)}
    high.update({f"contact_{p}_Nm_j{j}": "300" for p in ("accel", "nominal") for j in range(1, 8)})
    off = run_scenario(scenario.parse(push, overrides=high))
    assert off.detections == []
    from hil_sim.loop import Loop
    loop = Loop(scenario.parse(push, overrides=dict(high, **CARTESIAN)))
    for _ in range(800):
        loop.tick()
    from arm_description import rbd
    from joint_firmware import kernels
    fm, exact = loop.fw.observer.flat, np.zeros(8)  # the kernel on the true external torque: the push itself
    kernels.flange_wrench(fm.mi, fm.mf, np.ascontiguousarray(loop.plant.q), np.ascontiguousarray(loop.plant.tau_ext_Nm),
                          *rbd.Work(7).arrays[:3], np.zeros((6, 7)), np.zeros((6, 7)), exact)
    assert np.allclose(exact[:6], [0, 40, 0, 0, 0, 0], atol=1e-6), exact
    assert abs(loop.fw.wrench[6] - 40.0) < 10.0 and abs(loop.fw.wrench[1]) > 0.9 * loop.fw.wrench[6], loop.fw.wrench
    on = run_scenario(scenario.parse(push, overrides=dict(high, **CARTESIAN)))
    collisions = [d["t_s"] for d in on.detections if d["kind"] == "collision"]
    assert collisions and 0.5 < collisions[0] < 0.52, on.detections
    quiet = run_scenario(scenario.load("model_error", CARTESIAN))
    assert quiet.detections == []
