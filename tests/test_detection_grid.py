"""A small impact grid: a hand met by the 7-DoF arm's base rotation at a given link and speed, and free
motion with and without model error. Each hand is placed where its link point is at q1 = 30 deg, facing the
point's motion, and the base speed limit set so that the point meets it at the speed asked."""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from arm_description import load_builtin
from hil_sim import scenario
from hil_sim.run import run_scenario

_ROBOT = load_builtin("lwr7")
PLACE_Q_DEG = [30, -45, 0, -135, 0, 90, 45]


def hand_impact(link: int, offset_m: list[float], speed_m_s: float, seed: int = 1, point_force_N: float | None = None):
    """hand_impact with the hand on `link` at `offset_m` (that joint's frame), met at about `speed_m_s`."""
    model, data = _ROBOT.model, _ROBOT.model.createData()
    pin.forwardKinematics(model, data, np.deg2rad(PLACE_Q_DEG))
    placement = data.oMi[link]
    p = placement.translation + placement.rotation @ np.asarray(offset_m, float)
    r = math.hypot(p[0], p[1])  # the point's distance from the base axis
    normal = np.array([p[1], -p[0], 0.0]) / r  # against its motion for a positive base rotation
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    for old, new in (("link = 7\n", f"link = {link}\n"), ("offset_m = [0.04, 0.0, 0.1]", f"offset_m = {offset_m}"),
                     ("normal = [0.5, -0.866, 0.0]", f"normal = [{normal[0]:.6f}, {normal[1]:.6f}, 0.0]"),
                     ("v_max_rad_s_j1 = 2.0", f"v_max_rad_s_j1 = {speed_m_s / r:.6f}")):
        assert old in text
        text = text.replace(old, new)
    over = {"seed": str(seed)}
    if point_force_N is not None:
        over["contact_point_force_N"] = str(point_force_N)
    return run_scenario(scenario.parse(text, overrides=over))


REACTS = [(7, [0.04, 0.0, 0.1], 0.3), (7, [0.04, 0.0, 0.1], 0.6), (5, [0.0, 0.0, 0.1], 0.3), (5, [0.0, 0.0, 0.1], 0.6)]
REACTION_BOUND_S = 0.4  # measured 2026-12-16: 0.006 to 0.255 s from onset (link 7 at 0.3 m/s, escalated, the slowest)


@pytest.mark.parametrize("link, offset_m, speed", REACTS)
def test_a_hand_met_on_the_distal_links_ends_in_a_reaction(link, offset_m, speed):
    res = hand_impact(link, offset_m, speed)
    (c,) = res.contacts
    assert c.onset_s is not None and c.speed_at_onset_m_s == pytest.approx(speed, rel=0.1)
    reactions = [t for t, s in res.reflex if s == "REACTION" and t >= c.onset_s]
    assert reactions and reactions[0] - c.onset_s <= REACTION_BOUND_S, (res.detections, res.reflex)
    assert res.verdict()["ok"]


PROXIMAL_REACTION_BOUND_S = 0.3  # measured 2026-12-17: 0.256 and 0.257 s from onset (links 3, 4, 6; seeds 1 to 3 alike)


@pytest.mark.parametrize("link, speed, seed", [(3, 0.3, 1), (4, 0.3, 1), (6, 0.3, 1), (3, 0.3, 2), (4, 0.3, 2)])
def test_a_hand_pressed_by_a_proximal_link_ends_in_a_reaction_by_escalation(link, speed, seed):
    """The press after such an impact stays under the joint thresholds (the elbow's, link 4's frame origin,
    16 N: r = [2.3, 2.2, 1.2] Nm on joints 1 to 3, against contact thresholds of 3.5, 5 and 4.5 Nm, and
    within what model error alone gives there): the impact itself is declared a contact for a few ms,
    identified, and the force the residual implies at the identified point along the identified force
    (contact_point_force_N, 10 N) keeps the driven episode pressing, so that contact_escalation_s (0.25 s)
    after the first driven contact it escalates to a reaction."""
    res = hand_impact(link, [0.0, 0.0, 0.0], speed, seed)
    (c,) = res.contacts
    assert c.speed_at_onset_m_s == pytest.approx(speed, rel=0.1)
    reactions = [t for t, s in res.reflex if s == "REACTION" and t >= c.onset_s]
    assert reactions and 0.25 < reactions[0] - c.onset_s <= PROXIMAL_REACTION_BOUND_S, (res.detections, res.reflex)
    assert res.internal["contact_escalations"] == 1 and res.verdict()["ok"]


def test_without_the_point_force_the_elbow_s_press_is_never_reacted_to():
    """The same elbow press with contact_point_force_N = 0 (off): only the impact's few-ms contact is declared,
    no reaction, the arm goes on pressing: what the point force is for."""
    res = hand_impact(4, [0.0, 0.0, 0.0], 0.3, point_force_N=0.0)
    (c,) = res.contacts
    assert not [t for t, s in res.reflex if s == "REACTION"] and res.internal["contact_escalations"] == 0
    assert [d["kind"] for d in res.detections][:1] == ["contact"] and c.onset_s is not None


@pytest.mark.parametrize("name", ["free_motion", "model_error"])
def test_free_motion_raises_nothing_with_or_without_model_error(name):
    for seed in (1, 2, 3):
        res = run_scenario(scenario.load(name, {"seed": str(seed)}))
        assert res.detections == [] and res.faults == [] and res.verdict() == {"ok": True, "checks": []}, seed
