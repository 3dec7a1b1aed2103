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


def _place(link: int, offset_m, normal, omega_rad_s: float, over: dict):
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    offset = "[" + ", ".join(f"{v:.9f}" for v in offset_m) + "]"
    for old, new in (("link = 7\n", f"link = {link}\n"), ("offset_m = [0.04, 0.0, 0.1]", f"offset_m = {offset}"),
                     ("normal = [0.5, -0.866, 0.0]", f"normal = [{normal[0]:.9f}, {normal[1]:.9f}, 0.0]"),
                     ("v_max_rad_s_j1 = 2.0", f"v_max_rad_s_j1 = {omega_rad_s:.6f}")):
        assert old in text
        text = text.replace(old, new)
    return scenario.parse(text, overrides=over)


def hand_impact(link: int, offset_m: list[float], speed_m_s: float, seed: int = 1, point_force_N: float | None = None):
    """hand_impact with the hand on `link` near `offset_m` (that joint's frame), facing that point's motion
    at q1 = 30 deg, met at about `speed_m_s`: the contact is the point of the link's surface that faces the
    hand (the scenario's default), so the base speed limit is set from that point's speed toward the hand."""
    model, data = _ROBOT.model, _ROBOT.model.createData()
    pin.forwardKinematics(model, data, np.deg2rad(PLACE_Q_DEG))
    placement = data.oMi[link]
    p = placement.translation + placement.rotation @ np.asarray(offset_m, float)
    normal = np.array([p[1], -p[0], 0.0]) / math.hypot(p[0], p[1])  # against its motion for a positive base rotation
    over = {"seed": str(seed)}
    if point_force_N is not None:
        over["contact_point_force_N"] = str(point_force_N)
    contact = placement.act(_place(link, offset_m, normal, 1.0, over).obstacles[0].point.offset_m)
    toward_m_per_rad = float(np.cross([0.0, 0.0, 1.0], contact) @ -normal)  # its speed toward the hand per rad/s
    return run_scenario(_place(link, offset_m, normal, speed_m_s / toward_m_per_rad, over))


# on their surfaces, links 5 and 6 cannot meet the hand at 0.6 m/s in this move (link 5's reaches 0.2 m from
# the base axis, 3 rad/s at most; link 6's surface point got 0.47 m/s under the base's acceleration limit)
REACTS = [(7, [0.04, 0.0, 0.1], 0.3), (7, [0.04, 0.0, 0.1], 0.6), (5, [0.0, 0.0, 0.1], 0.3), (6, [0.04, 0.0, 0.1], 0.3)]
REACTION_BOUND_S = 0.4  # measured 2026-12-22: 0.006 s (link 7, 0.6 m/s) to 0.256 s (the others, escalated) from onset


@pytest.mark.parametrize("link, offset_m, speed", REACTS)
def test_a_hand_met_on_the_distal_links_ends_in_a_reaction(link, offset_m, speed):
    res = hand_impact(link, offset_m, speed)
    (c,) = res.contacts
    assert c.onset_s is not None and c.speed_at_onset_m_s == pytest.approx(speed, rel=0.1)
    reactions = [t for t, s in res.reflex if s == "REACTION" and t >= c.onset_s]
    assert reactions and reactions[0] - c.onset_s <= REACTION_BOUND_S, (res.detections, res.reflex)
    assert res.verdict()["ok"]


PROXIMAL_REACTION_BOUND_S = 0.3  # measured 2026-12-22: 0.256 and 0.257 s from onset (links 3, 4, 6; seeds 1, 2 alike)


@pytest.mark.parametrize("link, speed, seed", [(3, 0.3, 1), (4, 0.3, 1), (6, 0.3, 1), (3, 0.3, 2), (4, 0.3, 2)])
def test_a_hand_pressed_by_a_proximal_link_ends_in_a_reaction_by_escalation(link, speed, seed):
    """The press after such an impact stays under the joint thresholds (the elbow's, on link 4's surface by
    its frame origin, 10 to 13 N: r about [-1.3, 1.0, 1.4] Nm on joints 1 to 3, against contact thresholds
    of 3.5, 5 and 4.5 Nm, and within what model error alone gives there): the impact itself is declared a contact for a few ms,
    identified, and the force the residual implies at the identified point along the identified force
    (contact_point_force_N, 5 N) keeps the driven episode pressing, so that contact_escalation_s (0.25 s)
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
