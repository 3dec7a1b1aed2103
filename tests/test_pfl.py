"""Power and force limiting (pfl_region): the trajectory slowed so that every link frame origin stays under
ISO/TS 15066's permissible speed for the protected region and its effective mass; never faster than commanded."""
from __future__ import annotations

import numpy as np

from hil_sim import scenario
from hil_sim.loop import Loop
from hil_sim.run import run_scenario


def _face_impact(extra=None):
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text().replace('region = "hand"', 'region = "face"', 1)
    return run_scenario(scenario.parse(text, overrides=extra or {}))


def test_a_face_impact_over_the_limit_stays_under_it_with_the_limiter_on():
    """GIVEN the hand_impact motion against a face (65 N, no transient contact allowed) WHEN run without the
    limiter THEN the peak exceeds 65 N and the verdict fails; WITH pfl_region = face THEN the wrist meets the
    face later and slower than the permissible speed at its effective mass, the peak stays under 65 N and
    every check passes."""
    off = _face_impact()
    (c,) = off.contacts
    assert c.peak_force_N > 65.0 and not off.verdict()["ok"]
    assert c.speed_at_onset_m_s > c.permissible_speed_m_s
    on = _face_impact({"pfl_region": "face"})
    (d,) = on.contacts
    assert d.onset_s > c.onset_s and d.speed_at_onset_m_s <= d.permissible_speed_m_s
    assert d.peak_force_N < 65.0 and on.verdict()["ok"], on.verdict()


def test_the_limiter_only_slows_a_move_and_keeps_its_path():
    """GIVEN free_motion's first move WHEN the limiter protects the face THEN the move's clock runs at most at
    real time (scale <= 1 every tick, < 1 where the arm is fast), the reference stays on the straight joint
    path of the commanded move and ends at its target, and the move takes longer (measured: 1.074 s -> 3.499 s);
    a region the move's speeds do not threaten (the hand) changes nothing."""
    ends = {}
    for region in ("none", "face", "hand"):
        loop = Loop(scenario.load("free_motion", {"pfl_region": region}))
        fw = loop.fw
        started = ended = None
        scales, path = [], []
        for k in range(3700):
            loop.tick()
            if fw.traj.active and started is None:
                started, q0, q1 = k, fw.traj.q0.copy(), fw.traj.q1.copy()
            if started is not None and ended is None:
                scales.append(fw.pfl_scale)
                path.append(fw.q_ref.copy())
                if not fw.traj.active:
                    ended = k
        assert started is not None and ended is not None, region
        assert max(scales) <= 1.0
        s = [(q - q0) @ (q1 - q0) / ((q1 - q0) @ (q1 - q0)) for q in path]
        off_path = max(float(np.linalg.norm(q - (q0 + si * (q1 - q0)))) for q, si in zip(path, s))
        assert off_path < 1e-9 and np.allclose(path[-1], q1) and all(b >= a - 1e-12 for a, b in zip(s, s[1:]))
        ends[region] = (ended - started, min(scales))
    assert ends["none"][1] == 1.0 and ends["hand"] == ends["none"]
    assert ends["face"][1] < 0.5 and ends["face"][0] > 3 * ends["none"][0]
