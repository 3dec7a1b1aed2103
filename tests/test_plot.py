"""`hil-sim run --plot`: the page tells the run's story from every tick: the markers sit at the run's own
onset, detection and reaction, the FAULT band where the firmware is in FAULT, a force panel only when
there is a contact, and the residual trace is the firmware's at every tick (its telemetry samples it)."""
from __future__ import annotations

import numpy as np
import pytest

from hil_sim import scenario
from hil_sim.plot import TickTrace, plot_run
from hil_sim.run import run_scenario


def _run(name: str, tmp_path, **over):
    sc = scenario.load(name, {k: str(v) for k, v in over.items()})
    trace = TickTrace(sc.robot.n, int(round(sc.duration_s / sc.dt_s)), sc.dt_s)
    res = run_scenario(sc, on_tick=trace)
    drawn = plot_run(res, sc, trace, tmp_path / f"{name}.png")
    assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return sc, res, trace, drawn


def test_a_contact_run_is_marked_at_its_onset_detection_and_reaction_from_every_tick(tmp_path):
    sc, res, trace, drawn = _run("hand_impact", tmp_path, duration_s=1.5)
    assert drawn["title"].startswith(f"hand_impact, seed {sc.seed}: verdict OK")
    assert drawn["panels"] == [f"joint {j} Nm" for j in range(1, 8)] + ["state", "force N"]
    doc = res.to_json()
    marks = drawn["marks"]
    assert marks["contact onset"] == pytest.approx(res.contacts[0].onset_s)
    assert marks["first detection"] == pytest.approx(doc["detections"][0]["t_s"])
    assert marks["reaction"] == pytest.approx(next(t for t, s in res.reflex if s == "REACTION"), abs=1e-9)
    assert marks["contact onset"] <= marks["first detection"] <= marks["reaction"]
    assert drawn["fault_spans"] == []
    # every tick: 1000 samples a second, of which the 100 Hz telemetry is a subset (to its 0.01 Nm scale)
    assert trace.count == round(sc.duration_s / sc.dt_s)
    t_r, r_tel = np.array(res.series["t_r"]), np.array(res.series["r"])
    k = np.floor(t_r / sc.dt_s + 1e-9).astype(int) - 1  # the tick that sent the frame (its bus time is after it)
    ok = (k >= 0) & (k < trace.count)
    assert ok.sum() > 100
    err = np.abs(trace.r[k[ok]] - r_tel[ok])
    assert err.max() <= 0.005 + 1e-9  # the frame carries that tick's r, rounded to the DBC's 0.01 Nm
    # the true external torque is the plant's: zero before the onset, the impact's after
    onset_k = int(round(res.contacts[0].onset_s / sc.dt_s)) - 1
    assert np.all(trace.tau_ext[:onset_k] == 0) and np.abs(trace.tau_ext[onset_k:onset_k + 5]).max() > 5


def test_a_faulted_run_without_contact_has_a_fault_band_and_no_force_panel(tmp_path):
    sc, res, trace, drawn = _run("bus_off_joint", tmp_path)
    assert drawn["panels"] == [f"joint {j} Nm" for j in range(1, 8)] + ["state"]
    assert "verdict FAILED" in drawn["title"]
    (a, b), = drawn["fault_spans"]
    assert a == pytest.approx(res.faults[0]["t_s"], abs=2 * sc.dt_s) and b == pytest.approx(sc.duration_s)
    assert "contact onset" not in drawn["marks"]
