"""The run's verdict: ISO/TS 15066 force limits per contact, contacts over a collision threshold never
declared, faults; the speed at onset against Annex A's permissible speed; `hil-sim run` exits 5 on a
failed check."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from hil_sim import scenario
from hil_sim.iso15066 import REGIONS
from hil_sim.run import run_scenario

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
HIL = [sys.executable, "-m", "hil_sim.cli", "run"]


def _face(tmp_path):
    """hand_impact with the face instead of the hand at the wrist (65 N, no transient contact allowed)."""
    text = scenario.SCENARIOS_DIR.joinpath("hand_impact.toml").read_text()
    assert 'region = "hand"' in text
    f = tmp_path / "face.toml"
    f.write_text(text.replace('region = "hand"', 'region = "face"', 1))
    return f


def test_a_face_impact_over_its_limit_fails_the_verdict_and_exits_5(tmp_path):
    """GIVEN the hand_impact motion against a face WHEN run THEN the transient check fails with the peak and
    the face's 65 N, the summary says FAILED, the exit code is 5; --no-verdict-exit gives 0 with the same
    JSON; the hand itself passes every check (exit 0)."""
    face = _face(tmp_path)
    p = subprocess.run(HIL + [str(face), "--out", "", "--json"], capture_output=True, text=True, timeout=300, env=ENV)
    assert p.returncode == 5, p.stderr
    v = json.loads(p.stdout)["verdict"]
    transient = [c for c in v["checks"] if c["check"] == "contact 'hand' transient force"]
    assert v["ok"] is False and len(transient) == 1
    assert transient[0]["ok"] is False and transient[0]["limit"] == 65.0 and transient[0]["value"] > 65.0
    assert transient[0]["unit"] == "N"
    p = subprocess.run(HIL + [str(face), "--out", "", "--no-verdict-exit"], capture_output=True, text=True,
                       timeout=300, env=ENV)
    assert p.returncode == 0 and "FAILED" in p.stdout and "contact 'hand' transient force" in p.stdout
    p = subprocess.run(HIL + ["hand_impact", "--out", "", "--json"], capture_output=True, text=True, timeout=300,
                       env=ENV)
    v = json.loads(p.stdout)["verdict"]
    assert p.returncode == 0 and v["ok"] is True and len(v["checks"]) == 3 and all(c["ok"] for c in v["checks"])


def test_a_contact_over_a_collision_threshold_that_is_never_declared_fails_the_verdict():
    """GIVEN hand_impact with an observer too slow to follow the impact (K_O = 1/s: r rises 100 times slower),
    run to 1.5 s WHEN run THEN the true external torque passes joint 3's collision threshold, no collision is
    declared, and the check for it fails, naming when the threshold was passed."""
    over = {f"k_obs_1_s_j{j}": "1" for j in range(1, 8)}
    over["duration_s"] = "1.5"
    res = run_scenario(scenario.load("hand_impact", over))
    assert not [d for d in res.detections if d["kind"] == "collision"]
    v = res.verdict()
    (ch,) = [c for c in v["checks"] if "declared a collision" in c["check"]]
    assert ch["ok"] is False and ch["value"] is None and 0.72 <= ch["limit"] <= 0.74 and v["ok"] is False


def test_the_effective_mass_and_permissible_speed_at_onset_follow_annex_a():
    """GIVEN sea_impact (a 1-DoF pendulum into a forearm) THEN the effective mass at onset is the pendulum's
    inertia about its axis over the squared lever arm of the contact point (the 1-DoF case of
    1/(u^T J M^-1 J^T u), the normal along the point's motion), the speed is the lever arm times the joint
    speed at onset, and the permissible speed is F_transient / sqrt(mu k) for the lower arm's data."""
    sc = scenario.load("sea_impact")
    res = run_scenario(sc)
    (c,) = res.contacts
    assert c.onset_s is not None and c.effective_mass_kg is not None
    # the same posture again, from the plant's own state at onset: rerun to onset
    from hil_sim.loop import Loop
    loop = Loop(scenario.load("sea_impact"))
    tr = loop.plant.truth[c.name]
    while tr.onset_s is None:
        loop.tick()
    model = loop.plant.model
    data = model.createData()
    q, dq = loop.plant.q.copy(), loop.plant.dq.copy()
    inertia = float(np.asarray(pin.crba(model, data, q)).reshape(1, 1)[0, 0])
    obs = sc.obstacles[0]
    fid = loop.plant.contacts[0].point.frame_id
    # the point's velocity per unit joint speed: its lever arm about the axis, in the direction it moves
    J = np.asarray(pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)).reshape(6, 1)[:3, 0]
    lever = float(np.linalg.norm(J))
    cos = abs(float(J @ obs.normal)) / lever  # the normal's share of the point's motion
    assert 0.05 < lever < 1.0 and 0.5 < cos <= 1.0
    assert c.effective_mass_kg == pytest.approx(inertia / (lever * cos) ** 2, rel=1e-9)
    assert c.speed_at_onset_m_s == pytest.approx(-float(J @ obs.normal) * float(dq[0]), rel=1e-9)
    region = REGIONS["lower_arm"]
    mu = 1.0 / (1.0 / region.mass_kg + 1.0 / c.effective_mass_kg)
    assert c.permissible_speed_m_s == pytest.approx(320.0 / math.sqrt(mu * 40_000.0), rel=1e-12)
