"""Identification: which link was hit, where, and how hard (docs/FIRMWARE.md, Identification).

The kernel against Pinocchio on point forces whose torques are exact; the firmware in the closed loop on
the default impact; the frames, the run JSON, the MCAP topic; the link surfaces it stands on."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from arm_description import load_builtin, rbd, surfaces
from hil_sim import scenario
from hil_sim.run import run_scenario
from joint_firmware import kernels

MU = 0.5


def _point_jacobian(model, q, link, point_joint_frame):
    """J_p (3, n) from Pinocchio: the joint's Jacobian (in its own frame) turned to the world and moved from
    the joint's origin to the point; and the joint frame's rotation."""
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    J = pin.computeJointJacobian(model, data, q, link)
    R = data.oMi[link].rotation
    p = R @ np.asarray(point_joint_frame)  # the point relative to the joint origin, world axes
    return R @ J[:3] - np.cross(p, (R @ J[3:]).T).T, R


def _pinocchio_torque(model, q, link, point_joint_frame, force_world):
    """tau = J_p^T F, and the joint frame's rotation."""
    Jp, R = _point_jacobian(model, q, link, point_joint_frame)
    return Jp.T @ force_world, R


def _identify(model, sm, q, dq, r):
    fm = rbd.FlatModel.from_pinocchio(model)
    n = model.nv
    work, J, best = rbd.Work(n), np.zeros((3, n)), np.zeros((n, kernels.ID_COLS))
    for k in range(n):
        kernels.identify_link(fm.mi, fm.mf, q, dq, r, k, sm.pts, sm.nrm, int(sm.start[k]), int(sm.start[k + 1]), MU, 0.0,
                              *work.arrays[:3], J, best[k])
    return best


def test_a_point_force_on_a_link_surface_is_found_on_that_link_at_that_point():
    # GIVEN the lwr7 at 40 random poses, a surface sample point of each link 4 to 7 and a force pushing into
    # the surface there (inside the friction cone), its joint torques from Pinocchio as the residual
    robot = load_builtin("lwr7")
    model, sm = robot.model, surfaces.sample(robot.surfaces)
    rng = np.random.default_rng(3)
    right = cases = 0
    for _ in range(40):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        for link in range(4, 8):
            i = int(rng.integers(sm.start[link - 1], sm.start[link]))
            _, R = _pinocchio_torque(model, q, link, np.zeros(3), np.zeros(3))
            inward = -(R @ sm.nrm[i])
            t = np.cross(inward, rng.normal(size=3))
            force = 50.0 * inward + 0.3 * 50.0 * t / np.linalg.norm(t)
            r, _ = _pinocchio_torque(model, q, link, sm.pts[i], force)
            best = _identify(model, sm, q, np.zeros(7), r)
            # THEN the true link's best fit is exact: the point itself, the force itself (to the 3x3 solve's
            # damping, 1e-9 of its trace, which a point close to the joints' axes, ill-conditioned, magnifies)
            assert best[link - 1, kernels.ID_MISFIT] < 1e-6 * np.linalg.norm(r), best[link - 1]
            np.testing.assert_allclose(best[link - 1, kernels.ID_FX:], force, atol=1e-3 * np.linalg.norm(force))
            # AND the most likely link is the true one (a force whose line of action also crosses a distal
            # link's surface, pushing into it, with no torque on the joints between, is explained there too)
            cases += 1
            right += int(np.argmin(best[:, kernels.ID_MISFIT])) == link - 1
    assert right >= 0.95 * cases, (right, cases)


def test_the_force_along_the_identified_direction_is_pinocchio_s_point_force_to_rounding():
    """kernels.point_force_along (the escalation's press at the identified point): for r = J_p^T (f d) from
    Pinocchio, plus any torque orthogonal to J_p^T d, it returns f; a point on a joint's axis with d along
    that axis moves nothing (|a| = 0) and gives 0, not a division by zero."""
    robot = load_builtin("lwr7")
    model = robot.model
    fm = rbd.FlatModel.from_pinocchio(model)
    work, J = rbd.Work(7), np.zeros((3, 7))
    rng = np.random.default_rng(11)
    exact = 0
    for _ in range(200):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        link = int(rng.integers(1, 8))
        point = rng.uniform(-0.1, 0.1, 3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        f = float(rng.uniform(-80.0, 80.0))
        a, _ = _pinocchio_torque(model, q, link, point, d)
        other = rng.normal(size=7)
        other -= (other @ a) / (a @ a) * a  # no component along a
        r = f * a + other
        got = kernels.point_force_along(fm.mi, fm.mf, q, r, link - 1, point, d, *work.arrays[:3], J)
        if a @ a <= 1e-6:  # a newton there moves less than 1 mm of lever: no evidence, by definition 0
            assert got == 0.0
            continue
        assert got == pytest.approx(f, rel=1e-9, abs=1e-12 / float(a @ a)), (link, a)
        exact += 1
    assert exact >= 190
    # joint 1's axis is the base z: a point on it, pushed along it, turns no joint
    _, R = _pinocchio_torque(model, np.zeros(7), 1, np.zeros(3), np.zeros(3))
    axis = R @ np.array([0.0, 0.0, 1.0])
    assert kernels.point_force_along(fm.mi, fm.mf, np.zeros(7), np.ones(7), 0, np.zeros(3), axis,
                                     *work.arrays[:3], J) == 0.0


def test_the_force_estimate_inverts_the_discrete_observer_over_five_ticks():
    """kernels.contact_force: a residual made by the observer's own recursion r_k = r_k-1 + gamma (tau_k -
    r_k-1), from tau_k = a f_k (a = J_p^T d from Pinocchio), gives back exactly the largest FORCE_SPAN-tick
    mean of f among the centres FORCE_LOOKBACK to 0 ticks before the sample, where the residual at the sample
    shows far less of it (the lag); with fewer ticks after the sample only the centres whose span is there
    count; a point that moves no joint gives nothing."""
    model = load_builtin("lwr7").model
    fm = rbd.FlatModel.from_pinocchio(model)
    work, J, out = rbd.Work(7), np.zeros((3, 7)), np.zeros(3)
    q, point = np.radians([30, -45, 0, -135, 0, 90, 45]), np.array([0.04, 0.0, 0.1])
    d = np.array([0.5, -0.866, 0.0]) / np.linalg.norm([0.5, -0.866, 0.0])
    a, _ = _pinocchio_torque(model, q, 7, point, d)
    gamma = 1.0 - np.exp(-np.linspace(80.0, 120.0, 7) * 0.001)
    f = np.zeros(24)
    f[5:14] = [20.0, 60.0, 95.0, 100.0, 80.0, 55.0, 30.0, 12.0, 4.0]  # an impact of 9 ticks (N)
    r = np.zeros((24, 7))
    for k in range(1, 24):
        r[k] = r[k - 1] + gamma * (a * f[k] - r[k - 1])
    s = int(np.argmax(np.linalg.norm(r, axis=1)))  # the sample the fit takes: the residual's peak
    assert 10 <= s <= 14
    rs = r[s - kernels.RS_BEFORE:s + kernels.RS_AFTER + 1]
    half = kernels.FORCE_SPAN // 2
    means = {c: f[c - half:c + half + 1].mean() for c in range(s - kernels.FORCE_LOOKBACK, s + 1)}
    c = max(means, key=means.get)
    kernels.contact_force(fm.mi, fm.mf, q, rs, kernels.RS_ROWS, gamma, 6, point, d, *work.arrays[:3], J, out)
    assert out[0] == pytest.approx(means[c], rel=1e-9) and int(out[1]) == c - s + kernels.RS_BEFORE
    assert out[2] == pytest.approx((a @ r[s]) / (a @ a), rel=1e-9)
    assert means[c] > 75.0 and out[2] < 0.6 * out[0]  # the lagged residual says 60 % of it or less
    # the two ticks after the sample not there: the centres s - 1 and s cannot be formed
    kernels.contact_force(fm.mi, fm.mf, q, rs, kernels.RS_BEFORE + 1, gamma, 6, point, d, *work.arrays[:3], J, out)
    early = {k: v for k, v in means.items() if k <= s - 2}
    assert out[0] == pytest.approx(max(early.values()), rel=1e-9)
    # joint 1's axis pushed along itself: no lever, no estimate
    _, R = _pinocchio_torque(model, np.zeros(7), 1, np.zeros(3), np.zeros(3))
    kernels.contact_force(fm.mi, fm.mf, np.zeros(7), rs, kernels.RS_ROWS, gamma, 0, np.zeros(3),
                          R @ np.array([0.0, 0.0, 1.0]), *work.arrays[:3], J, out)
    assert out.tolist() == [0.0, -1.0, 0.0]


def test_a_force_that_would_pull_is_not_fitted_and_a_receding_side_is_not_a_contact():
    robot = load_builtin("lwr7")
    model, sm = robot.model, surfaces.sample(robot.surfaces)
    q = np.array([0.3, -0.5, 0.2, -2.0, 0.1, 1.6, 0.4])
    link = 7
    i = int(sm.start[6]) + 5
    _, R = _pinocchio_torque(model, q, link, np.zeros(3), np.zeros(3))
    outward = R @ sm.nrm[i]
    r, _ = _pinocchio_torque(model, q, link, sm.pts[i], 40.0 * outward)  # pulling the surface out
    fm = rbd.FlatModel.from_pinocchio(model)
    work, J, best = rbd.Work(7), np.zeros((3, 7)), np.zeros(kernels.ID_COLS)
    kernels.identify_link(fm.mi, fm.mf, q, np.zeros(7), r, 6, sm.pts, sm.nrm, i, i + 1, MU, 0.0, *work.arrays[:3], J, best)
    # the point alone: no push along its normal explains a pull, so the fit there is no force at all
    assert best[kernels.ID_FX:].tolist() == [0.0, 0.0, 0.0] and best[kernels.ID_MISFIT] == pytest.approx(np.linalg.norm(r))
    # a point whose surface moves away (the link rates along its outward normal, 0.2 m/s) is skipped
    Jp, _ = _point_jacobian(model, q, link, sm.pts[i])
    dq = np.linalg.pinv(Jp) @ (-0.2 * outward)  # the point moves at 0.2 m/s against its outward normal
    r_in, _ = _pinocchio_torque(model, q, link, sm.pts[i], -40.0 * outward)
    kernels.identify_link(fm.mi, fm.mf, q, np.zeros(7), r_in, 6, sm.pts, sm.nrm, i, i + 1, MU, 0.0, *work.arrays[:3], J, best)
    np.testing.assert_allclose(best[kernels.ID_FX:], -40.0 * outward, atol=1e-3)  # at rest: the push is found
    kernels.identify_link(fm.mi, fm.mf, q, dq, r_in, 6, sm.pts, sm.nrm, i, i + 1, MU, 0.0, *work.arrays[:3], J, best)
    assert best[kernels.ID_POINT] == -1.0 and math.isinf(best[kernels.ID_MISFIT])
    assert best[kernels.ID_FX:].tolist() == [0.0, 0.0, 0.0]  # nothing left of the call before


def test_the_default_impact_is_identified_on_link_7_at_its_point_with_the_body_s_force_direction(tmp_path):
    # GIVEN hand_impact, its contact on link 7's surface where that faces the hand (the default), recorded
    sc = scenario.load("hand_impact")
    res = run_scenario(sc, out=tmp_path / "run.mcap")
    (obs,) = sc.obstacles
    (c,) = res.contacts
    ident = [d for d in res.to_json()["detections"] if "identified_link" in d]
    # THEN one identification, on the episode's first detection: link 7 the only candidate, the point within
    # 3 cm of the true one, the force along the body's normal (within 20 degrees), in the window's 10 ms
    (d,) = ident
    assert d == res.to_json()["detections"][0]
    assert d["identified_link"] == 7 and d["candidate_links"] == [7]
    assert np.linalg.norm(np.array(d["contact_point_m"]) - obs.point.offset_m) < 0.03, (d, obs.point)
    f = np.array(d["force_N"])
    cos = f @ obs.normal / (np.linalg.norm(f) * np.linalg.norm(obs.normal))
    assert cos > math.cos(math.radians(20)), (f, obs.normal)
    assert c.onset_s <= d["identified_at_s"] <= d["t_s"] + 0.010 + 1e-9
    # AND its magnitude within 20 % of the true force at the instant the firmware says it describes (the
    # plant's force after tick k is at (k + 1) dt): 104 N against 101 N, where the fit of the lagged residual
    # alone gave 44 N (measured 2026-12-17)
    true_N = res.series["force"][obs.name][int(round(d["identified_at_s"] / sc.dt_s)) - 1]
    assert d["force_norm_N"] == pytest.approx(true_N, rel=0.2), (d, true_N)
    # AND the recording has it once on /firmware/contact (the telemetry's repeats during the hold are not
    # recorded again), the same as the JSON
    from hil_sim.recorder import read_messages
    msgs = [json.loads(data) for topic, _, data in read_messages(tmp_path / "run.mcap") if topic == "/firmware/contact"]
    assert len(msgs) == 1 and msgs[0]["link"] == 7 and msgs[0]["candidate_links"] == [7]
    np.testing.assert_allclose(msgs[0]["force_N"], d["force_N"], atol=0.051)


IDENT_SPEC = Path(__file__).resolve().parent.parent / "hil_sim" / "campaigns" / "identification.toml"


def _ident_run(spec, link: int, region: str, speed: float, seed: int) -> dict:
    """The campaign's row of that run (hil_sim.campaign.run_one: the firmware's identification against the
    plant's truth, the force at the instant the firmware says its estimate describes)."""
    from hil_sim.campaign import run_one
    want = {"obstacle.1.link": str(link), "obstacle.1.region": region, "v_max_rad_s_j1": str(speed), "seed": str(seed)}
    (i,) = [i for i in range(spec.total) if all(spec.overrides(i)[k] == v for k, v in want.items())]
    row = run_one(spec, i)
    assert row["error"] is None, row
    return row


@pytest.mark.parametrize("link, region, speed, seed", [(3, "hand", 2.0, 1), (3, "chest", 1.0, 2), (4, "hand", 2.0, 1),
                                                       (5, "chest", 1.0, 1), (6, "hand", 1.0, 1), (7, "hand", 2.0, 1)])
def test_the_identification_campaign_s_contacts_get_their_link_point_and_force(link, region, speed, seed):
    """Runs of the shipped identification campaign (the short hand impacts, whose force has halved by the
    residual's peak, and slower chest presses; docs/FIRMWARE.md has the whole campaign): the right link, among
    the candidates, the point within 5 cm, the force within 20 % of the true force at the instant given."""
    from hil_sim.campaign import load_spec
    row = _ident_run(load_spec(IDENT_SPEC), link, region, speed, seed)
    assert row["identified_ok"] and row["candidates_ok"], row
    assert row["point_error_m"] <= 0.05 and row["force_error_rel"] <= 0.20, row


def test_without_the_force_prior_a_link_3_contact_is_placed_where_it_would_need_twice_the_force(tmp_path):
    """Link 3 moves 3 joints and a point force has 5 unknowns: a family of points explains the residual
    about equally. Least squares alone (ident_force_prior_N = 0) took one 18 cm off, near an axis, needing
    1.9 times the true force (measured 2026-12-17); the prior takes the true one (the test above)."""
    from hil_sim.campaign import load_spec
    text = IDENT_SPEC.read_text().replace("[set]\n", "[set]\nident_force_prior_N = 0\n")
    assert "ident_force_prior_N = 0" in text
    (tmp_path / "ident.toml").write_text(text)
    row = _ident_run(load_spec(tmp_path / "ident.toml"), 3, "chest", 1.0, 2)
    assert row["identified_ok"] and row["point_error_m"] > 0.10 and row["force_error_rel"] > 0.5, row


def test_the_identification_is_repeated_with_the_telemetry_while_the_episode_lasts():
    from hil_sim.loop import Loop
    from joint_firmware import protocol
    sc = scenario.load("hand_impact")
    loop = Loop(sc)
    seen = []
    codec = protocol.codec("TELEM_CONTACT")
    loop.bus.add_tap(lambda m, s: seen.append((m.timestamp, codec.decode(m.data))), frozenset({codec.frame_id}))
    loop.run()
    first, *repeats = seen
    assert first[1]["REPEAT"] == 0 and first[1]["LINK"] == 7 and first[1]["AGE"] > 0
    # every telemetry period (10 ms) from then until the host's acknowledge at 2.5 s ends the episode
    assert repeats and all(v["REPEAT"] == 1 and v["LINK"] == 7 for _, v in repeats)
    assert 150 <= len(repeats) <= 180 and repeats[-1][0] < 2.51, (len(repeats), repeats[-1][0])


def test_an_obstacle_sits_on_the_link_surface_by_default_where_it_faces_the_body():
    """An obstacle's link point says where on the link; by default the contact is the surface point nearest
    to it, and a body placed with place_at_q meets the link where the link's surface faces it. With
    on_surface = false the point is the one given."""
    import tomllib
    robot = load_builtin("lwr7")
    for name in ("hand_impact", "chest_impact", "clamping", "sea_impact"):
        given_m = tomllib.loads(scenario.SCENARIOS_DIR.joinpath(f"{name}.toml").read_text())["obstacle"][0]["offset_m"]
        off = scenario.load(name, {"obstacle.1.on_surface": "false"})
        sc = scenario.load(name)
        (ob,), (ob0,) = sc.obstacles, off.obstacles
        prims = sc.robot.surfaces[ob.point.link - 1]
        assert abs(surfaces.distance_m(prims, ob.point.offset_m)) < 1e-9, (name, ob.point)
        np.testing.assert_allclose(ob0.point.offset_m, given_m, atol=1e-12)
        assert abs(surfaces.distance_m(prims, given_m)) > 1e-3  # the given point is off the surface: it moved
        assert ob.point.link == ob0.point.link
    # the support point faces the body: the link surface's outward normal there is against the body's normal
    (ob,) = scenario.load("hand_impact").obstacles
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, np.radians([30, -45, 0, -135, 0, 90, 45]))
    R = data.oMi[7].rotation
    p = np.asarray(ob.point.offset_m)
    out = p - np.array([0.0, 0.0, min(max(p[2], -0.06), 0.08)])  # link 7's main capsule: axis z from -0.06 to 0.08
    assert (R @ out / np.linalg.norm(out)) @ (-ob.normal / np.linalg.norm(ob.normal)) > 0.999


def test_a_scripted_force_acts_where_it_is_given_unless_asked_onto_the_surface():
    """A [[force]] at a link point (a tool's, a handle's) stays where it is given; on_surface = true moves it
    to the nearest surface point, as an obstacle's."""
    text = scenario.SCENARIOS_DIR.joinpath("free_motion.toml").read_text()
    push = '\n[[force]]\nshape = "step"\nstart_s = 0.5\namplitude = 10\nlink = 7\noffset_m = [0.0, 0.0, 0.1]\n'
    (f,) = scenario.parse(text + push).forces
    np.testing.assert_allclose(f.point.offset_m, [0.0, 0.0, 0.1], atol=1e-12)
    (f,) = scenario.parse(text + push + "on_surface = true\n").forces
    prims = load_builtin("lwr7").surfaces[6]
    assert abs(surfaces.distance_m(prims, f.point.offset_m)) < 1e-9 and abs(surfaces.distance_m(prims, [0, 0, 0.1])) > 1e-3


@pytest.mark.parametrize("name", ["lwr7", "sea1"])
def test_every_link_has_a_sampled_surface_about_2_cm_apart(name):
    robot = load_builtin(name)
    sm = surfaces.sample(robot.surfaces)
    assert len(sm.start) == robot.n + 1 and np.all(np.diff(sm.start) > 50)
    np.testing.assert_allclose(np.linalg.norm(sm.nrm, axis=1), 1.0, atol=1e-12)
    for k in range(robot.n):
        prims = robot.surfaces[k]
        d = [surfaces.distance_m(prims, p) for p in sm.pts[sm.start[k]:sm.start[k + 1]]]
        # on the union's surface: none hidden inside another primitive of the link
        assert -surfaces.INSIDE_M < min(d) and max(d) < 1e-9
        # the nearest neighbour of each point is at most 3 cm away
        P = sm.pts[sm.start[k]:sm.start[k + 1]]
        nearest = np.sort(np.linalg.norm(P[:, None] - P[None], axis=2), axis=1)[:, 1]
        assert nearest.max() < 0.035, (name, k, nearest.max())


def _run_with(name, strategy):
    sc = scenario.load(name, {"reflex_strategy": strategy})
    res = run_scenario(sc)
    (c,) = res.contacts
    return res, c


def test_the_retract_reaction_moves_the_contact_point_away_along_the_identified_force():
    # GIVEN hand_impact, the hand free to recoil: with REFLEX the arm ends the run still touching it
    _, c_reflex = _run_with("hand_impact", "REFLEX")
    assert c_reflex.in_contact_at_end and c_reflex.force_at_end_N > 1.0
    # WHEN the reaction is RETRACT (REFLEX until the identification, then 5 cm along the identified force)
    res, c = _run_with("hand_impact", "RETRACT")
    # THEN the hand is released within 20 ms of the onset and never touched again, at the same peak force
    assert not c.in_contact_at_end and c.release_s - c.onset_s <= 0.020, (c.onset_s, c.release_s)
    assert c.peak_force_N == pytest.approx(c_reflex.peak_force_N, rel=1e-6)
    assert [s for _, s in res.reflex][-3:] == ["REACTION", "HOLD", "OPERATIONAL"] and res.verdict()["ok"]


def test_on_the_clamping_scenario_retract_releases_as_reflex_does_and_stops_at_its_distance():
    # the clamp is released 20 ms after the onset by either (the release comes before the identification,
    # 10 ms of window and a tick a link after the detection, until which RETRACT reacts as REFLEX), at the
    # same peak force; RETRACT then moves the point its 5 cm and holds, where REFLEX's excursion is 16 cm
    from hil_sim.loop import Loop
    out = {}
    for strategy in ("REFLEX", "RETRACT"):
        sc = scenario.load("clamping", {"reflex_strategy": strategy})
        loop = Loop(sc)
        (ob,) = sc.obstacles
        n = ob.normal / np.linalg.norm(ob.normal)
        gaps, forces = [], []

        def on(lp):
            data = lp.plant.model.createData()
            pin.forwardKinematics(lp.plant.model, data, lp.plant.q)
            gaps.append(float((data.oMi[ob.point.link].act(np.asarray(ob.point.offset_m, float)) - ob.surface_m) @ n))
            forces.append(lp.plant.truth[ob.name].force_mag_N)
        loop.run(on_tick=on)
        f = np.array(forces)
        touching = np.flatnonzero(f > 0)
        hold = next(t for t, s in loop.fw.sm.history if s.name == "HOLD")
        out[strategy] = (touching[-1] - touching[0], f.max(), gaps[hold])
    (rel_a, peak_a, gap_a), (rel_b, peak_b, gap_b) = out["REFLEX"], out["RETRACT"]
    assert rel_a == rel_b <= 20 and peak_b == pytest.approx(peak_a, rel=1e-6), out
    assert 0.04 < gap_b < 0.07 and gap_a > 0.12, out
