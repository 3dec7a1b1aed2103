"""Campaigns through the real CLI: a spec's runs on the process pool and on a local Dask cluster give the
same table; a killed campaign resumes; bad specs are refused before any run; a failed run is a row."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from netutil import free_port, wait_for_port

from arm_description import ConfigError
from hil_sim.campaign import Journal, load_spec, run_campaign, run_one
from hil_sim.cli import main as hil_main

ROOT = Path(__file__).resolve().parents[1]
HIL = [sys.executable, "-m", "hil_sim.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

# links 6 and 7: hand_impact's point on their surfaces meets the body at 0.45 and 0.63 m/s (link 5's
# surface reaches 0.2 m from the base axis in this pose, so its points meet it at 0.1 m/s or less)
SMALL = """
scenario = "hand_impact"
runs = 2
seed = 7
[grid]
"obstacle.1.link" = [6, 7]
duration_s = [1.0]
[random]
"sensors.encoder_noise_counts" = { normal = [0.3, 0.05] }
"obstacle.1.region" = { choice = ["hand", "chest"] }
"""


def _spec(tmp_path: Path, text: str = SMALL, name: str = "small.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _campaign(spec: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(HIL + ["campaign", str(spec), "--out", str(out), "--json", *extra], capture_output=True,
                          text=True, env=ENV, timeout=300)


def _table(out: Path) -> list[dict]:
    return pq.read_table(out / "results.parquet").to_pylist()


def _interrupt_after_two_rows(spec: Path, out: Path, workers: str, sig: int) -> subprocess.Popen:
    """The campaign in its own process group, sent `sig` once two runs are in its journal; waited for."""
    proc = subprocess.Popen(HIL + ["campaign", str(spec), "--out", str(out), "--workers", workers], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    journal = out / "runs.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (journal.exists() and journal.read_text().count("\n") >= 2):
        time.sleep(0.05)
    os.killpg(proc.pid, sig)
    proc.wait(60)
    return proc


def test_a_campaign_on_the_process_pool_and_on_dask_clusters_gives_the_same_rows(tmp_path):
    # GIVEN a spec of 2 links x 2 random draws (encoder noise, body region)
    spec = _spec(tmp_path)
    pool = _campaign(spec, tmp_path / "pool", "--workers", "2")
    dask = _campaign(spec, tmp_path / "dask", "--dask", "--workers", "2")
    assert pool.returncode == 0, pool.stderr
    assert dask.returncode == 0, dask.stderr
    assert json.loads(pool.stdout)["ran"] == 4 and json.loads(dask.stdout)["ran"] == 4
    # ... and on a Dask cluster the test starts on 127.0.0.1 (a scheduler and two workers, no dashboards)
    port = free_port()
    dask_bin = str(Path(sys.executable).with_name("dask"))
    cluster = [subprocess.Popen([dask_bin, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                                env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        assert wait_for_port(port, 60), "the Dask scheduler did not start"
        cluster.append(subprocess.Popen([dask_bin, "worker", f"tcp://127.0.0.1:{port}", "--host", "127.0.0.1",
                                         "--nworkers", "2", "--nthreads", "1", "--no-dashboard"], env=ENV,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        remote = _campaign(spec, tmp_path / "remote", "--scheduler", f"tcp://127.0.0.1:{port}")
    finally:
        for proc in reversed(cluster):
            proc.terminate()
            proc.wait(30)
    assert remote.returncode == 0, remote.stderr
    rows = _table(tmp_path / "pool")
    # THEN every executor gives the same table, one row per run in run order ...
    assert rows == _table(tmp_path / "dask") == _table(tmp_path / "remote")
    assert [r["run"] for r in rows] == [0, 1, 2, 3]
    # ... each row is the run its index names (grid point i // runs, draws from (seed, i)), whoever ran it
    assert rows[3] == run_one(load_spec(spec), 3)
    assert [r["obstacle.1.link"] for r in rows] == [6, 6, 7, 7] and {r["contact_link"] for r in rows} == {6, 7}
    assert len({r["sensors.encoder_noise_counts"] for r in rows}) == 4
    for r in rows:
        assert r["error"] is None and r["contact_region"] == r["obstacle.1.region"]
        # the hand impact at the wrist's speed is detected within milliseconds, and free motion raised nothing
        assert r["detected"] and 0 < r["delay_ms"] < 20 and r["false_alarms"] == 0
        # ISO/TS 15066 Annex A: hand and chest both 140 N quasi-static, twice that transient
        assert r["peak_force_N"] > 10 and r["limit_quasi_static_N"] == 140 and r["limit_transient_N"] == 280
        assert all(r[f"max_r_contact_Nm_j{j}"] >= 0 for j in range(1, 8))
        # the residual with nothing touching stays below the contact threshold in force on every joint
        assert all(r[f"max_r_free_Nm_j{j}"] < r[f"contact_nominal_Nm_j{j}"] for j in range(1, 8))


def test_a_killed_campaign_resumes_where_it_stopped_and_ends_with_the_same_table(tmp_path):
    spec = _spec(tmp_path, SMALL.replace("runs = 2", "runs = 3"))
    whole = [run_one(load_spec(spec), i) for i in range(6)]  # what each run gives, run here
    # GIVEN the same campaign killed (SIGKILL) once a run is in its journal
    out = tmp_path / "killed"
    _interrupt_after_two_rows(spec, out, "1", signal.SIGKILL)
    journal = out / "runs.jsonl"
    done = journal.read_text().count("\n")
    assert 2 <= done < 6, done
    with open(journal, "a") as f:  # and a row cut off in the middle of its line, as a kill can leave one
        f.write('{"run": 5, "error": nu')
    # WHEN the same command runs again
    again = _campaign(spec, out, "--workers", "1")
    assert again.returncode == 0, again.stderr
    # THEN it says how far the first got, runs the rest (the cut-off row again) and ends with the same table
    assert f"{done} of 6 done, resuming" in again.stderr
    assert json.loads(again.stdout)["ran"] == 6 - done
    assert _table(out) == whole


def test_a_run_that_fails_is_a_row_with_its_error_and_the_campaign_exits_1(tmp_path):
    # substeps = 1 is refused for the 7-DoF arm when the loop is built (its wrist mode needs two)
    spec = _spec(tmp_path, 'scenario = "hand_impact"\n[grid]\nsubsteps = [1, 2]\nduration_s = [0.3]\n')
    p = _campaign(spec, tmp_path / "out")
    assert p.returncode == 1 and json.loads(p.stdout)["failed"] == 1
    bad, good = _table(tmp_path / "out")
    assert "substep" in bad["error"] and bad["verdict_ok"] is None
    assert good["error"] is None and good["verdict_ok"] is True


@pytest.mark.parametrize("text, says", [
    ('scenario = "hand_impact"\ncolour = 1\n', "colour = 1: expected one of the keys description, grid, random"),
    ('runs = 2\n', "scenario: expected a shipped scenario's name or a scenario file"),
    ('scenario = "hand_impact"\n[random]\nseed = { poisson = [1] }\n', "random.seed"),
    ('scenario = "hand_impact"\nruns = 0\n[random]\nseed = { choice = [1, 2] }\n', "runs = 0: expected a whole number"),
    ('scenario = "hand_impact"\nruns = 5\n[grid]\nseed = [1, 2]\n', "runs = 5: expected omitted, or the grid's size (2)"),
    ('scenario = "hand_impact"\n[grid]\n"obstacle.1.region" = ["hand", "elbow"]\n',
     "grid.obstacle.1.region = 'elbow': expected one of 'skull', 'face'"),
    ('scenario = "hand_impact"\nruns = 50\n[random]\n"sensors.encoder_noise_counts" = { normal = [0.0, 1.0] }\n',
     "random.sensors.encoder_noise_counts"),
    ('scenario = "no_such"\n', "scenario = 'no_such': expected a scenario that loads"),
])
def test_a_bad_spec_is_refused_before_any_run_naming_the_key(tmp_path, text, says):
    spec = _spec(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        run_campaign(load_spec(spec), tmp_path / "out")
    assert says in str(e.value)
    assert not (tmp_path / "out").exists()  # refused before anything was run or written


def test_the_cli_refuses_a_bad_spec_with_exit_3_and_no_traceback(tmp_path):
    spec = _spec(tmp_path, 'scenario = "hand_impact"\n[grid]\n"obstacle.1.region" = ["hand", "elbow"]\n')
    p = _campaign(spec, tmp_path / "out")
    assert p.returncode == 3 and "grid.obstacle.1.region = 'elbow': expected one of 'skull'" in p.stderr
    assert "[run 1 (obstacle.1.region=elbow)]" in p.stderr and "Traceback" not in p.stderr


def test_a_results_folder_of_another_spec_is_refused(tmp_path):
    first = _spec(tmp_path, 'scenario = "sea_impact"\n[grid]\nduration_s = [0.2]\n', "a.toml")
    assert run_campaign(load_spec(first), tmp_path / "out", workers=0)["ran"] == 1
    other = _spec(tmp_path, 'scenario = "sea_impact"\n[grid]\nduration_s = [0.3]\n', "b.toml")
    p = _campaign(other, tmp_path / "out")
    assert p.returncode == 3 and "an empty folder or one of this campaign's" in p.stderr
    assert len(Journal(tmp_path / "out", load_spec(first)).rows()) == 1  # what was there is untouched


def test_ctrl_c_stops_a_campaign_with_exit_130_and_a_readable_table_of_what_finished(tmp_path):
    spec = _spec(tmp_path, SMALL.replace("runs = 2", "runs = 20"))
    out = tmp_path / "out"
    proc = _interrupt_after_two_rows(spec, out, "2", signal.SIGINT)  # as a terminal's Ctrl-C: the whole group
    err = proc.stderr.read()
    assert proc.returncode == 130 and "hil-sim: interrupted" in err and "Traceback" not in err
    rows = _table(out)
    assert 2 <= len(rows) < 40 and len(rows) == len(Journal(out, load_spec(spec)).rows())


def test_tune_proposes_thresholds_from_the_free_motion_maxima_and_run_takes_its_file(tmp_path, capsys):
    import tomllib
    # GIVEN a small false-alarm campaign (random moves, exact and 5 % heavier model) and a small impact one
    fa = _spec(tmp_path, 'scenario = "free_motion_long"\n[grid]\nduration_s = [3.0]\n'
                         '"firmware_model.mass_scale" = [1.0, 1.05]\n', "fa.toml")
    imp = _spec(tmp_path, 'scenario = "hand_impact"\n[grid]\nduration_s = [1.0]\n"obstacle.1.link" = [6, 7]\n',
                "imp.toml")
    for spec, folder in ((fa, "fa"), (imp, "imp")):  # in this process: the executors are tested above
        assert run_campaign(load_spec(spec), tmp_path / folder, workers=0)["failed"] == 0
    # WHEN tune proposes thresholds with a margin of 2
    out = tmp_path / "th.toml"
    capsys.readouterr()
    assert hil_main(["tune", str(tmp_path / "fa"), "--margin", "2", "--impacts", str(tmp_path / "imp"),
                     "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    # THEN each contact threshold is twice the largest free-motion |r| of its joint and phase (0.5 Nm at least),
    # the accelerating one at least the constant-velocity one, each collision threshold twice its contact one
    rows = _table(tmp_path / "fa")
    got = tomllib.loads(out.read_text())
    assert got == report["thresholds"] and report["free_runs"] == 2
    for j in range(1, 8):
        nom = max(r[f"max_r_free_nominal_Nm_j{j}"] for r in rows)
        acc = max(nom, max(r[f"max_r_free_accel_Nm_j{j}"] for r in rows))
        assert got[f"contact_nominal_Nm_j{j}"] == pytest.approx(max(2 * nom, 0.5), abs=1e-3)
        assert got[f"contact_accel_Nm_j{j}"] == pytest.approx(max(2 * acc, 0.5), abs=1e-3)
        assert got[f"collision_nominal_Nm_j{j}"] == pytest.approx(2 * got[f"contact_nominal_Nm_j{j}"], abs=2e-3)
    assert got["contact_nominal_Nm_j2"] > 0.5  # joint 2 carries the motion: above the floor
    # and on the impacts: both were declared with the thresholds they ran with, by the recorded maxima too
    assert report["impacts"] == {"runs": 2, "detected_now": 2, "declared_by_maxima_now": 2,
                                 "declared_by_maxima_proposed": 2}
    # a run takes the file: its thresholds are the firmware's (the free motion stays quiet with them)
    from hil_sim import scenario
    from hil_sim.loop import firmware_config
    from hil_sim.tune import read_params
    values = firmware_config(scenario.load("free_motion_long", read_params(out))).values()
    assert all(values[k] == v for k, v in got.items())
    # and so does a scenario's [firmware] table, the file pasted under it
    text = scenario.SCENARIOS_DIR.joinpath("free_motion_long.toml").read_text() + "\n[firmware]\n" + out.read_text()
    assert all(scenario.parse(text).firmware_params[k] == v for k, v in got.items())
    p = subprocess.run(HIL + ["run", "free_motion_long", "--duration", "3", "--params", str(out), "--out", "",
                              "--json"], capture_output=True, text=True, env=ENV, timeout=120)
    assert p.returncode == 0 and json.loads(p.stdout)["detections"] == [], p.stderr
    # the report of both campaigns: the counts, the worst free-motion margin, the plots in the page and beside it
    assert hil_main(["report", str(tmp_path / "imp"), str(tmp_path / "fa"), "--out", str(tmp_path / "rep")]) == 0
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "2 runs with a contact: 2 declared a collision, 0 missed" in page
    worst = max(rows, key=lambda r: r["worst_free_ratio"])
    assert f"{worst['worst_free_ratio'] * 100:.1f} % of joint {worst['worst_free_joint']}'s contact threshold" in page
    assert page.count("data:image/png;base64,") == 4
    for name in ("detection", "delay", "forces", "roc"):
        assert (tmp_path / "rep" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = tmp_path / "bad.toml"
    bad.write_text("contact_nominal_Nm_j1 = 1.0\ncontact_nominal_Nm_j9 = 2.0\n")
    p = subprocess.run(HIL + ["run", "--params", str(bad), "--out", ""], capture_output=True, text=True, env=ENV)
    assert p.returncode == 3 and "contact_nominal_Nm_j9 = 2.0: expected a firmware parameter name" in p.stderr


def test_the_report_names_the_command_that_repeats_a_run_and_its_roc_falls_as_the_threshold_rises():
    from hil_sim.report import reproduce, roc
    meta = {"scenario": "hand_impact", "axes": ["obstacle.1.link", "obstacle.1.offset_m", "seed"]}
    row = {"obstacle.1.link": 4, "obstacle.1.offset_m": [0.0, 0.0, 0.1], "seed": 3}
    assert reproduce(row, meta) == ("hil-sim run hand_impact --set obstacle.1.link=4 "
                                    "--set 'obstacle.1.offset_m=[0.0, 0.0, 0.1]' --set seed=3")
    impacts = [{"max_r_contact_Nm_j1": x} for x in (2.0, 4.0, 8.0)]
    free = [{"max_r_free_Nm_j1": x} for x in (1.0, 3.0)]
    thr, p, fa = roc(impacts, free, 1, free_hours=0.5)
    assert p[0] == 1.0 and fa[0] == 4.0  # at 0 Nm: every impact, and both runs twice an hour
    assert np.all(np.diff(p) <= 0) and np.all(np.diff(fa) <= 0) and p[-1] == 0.0 and fa[-1] == 0.0
    i = np.searchsorted(thr, 3.5)  # between the free runs' 3 Nm and the impacts' 4 Nm
    assert p[i] == pytest.approx(2 / 3) and fa[i] == 0.0


def test_a_spec_sets_keys_for_every_run_which_the_rows_leave_out_and_the_reproduce_command_keeps(tmp_path):
    from hil_sim.report import reproduce
    spec = load_spec(_spec(tmp_path, 'scenario = "hand_impact"\n[set]\n"obstacle.1.normal" = "against_travel"\n'
                                     'duration_s = 0.9\n[grid]\n"obstacle.1.link" = [3, 4]\n'))
    assert spec.total == 2 and spec.overrides(1) == {"obstacle.1.normal": "against_travel", "duration_s": "0.9",
                                                     "obstacle.1.link": "4"}
    out = tmp_path / "out"
    run_campaign(spec, out, workers=0)
    rows = _table(out)
    assert "obstacle.1.normal" not in rows[0] and [r["obstacle.1.link"] for r in rows] == [3, 4]
    assert all(r["error"] is None and r["sim_s"] == 0.9 for r in rows)
    meta = json.loads((out / "campaign.json").read_text())
    assert reproduce(rows[1], meta) == ("hil-sim run hand_impact --set obstacle.1.normal=against_travel "
                                        "--set duration_s=0.9 --set obstacle.1.link=4")
    with pytest.raises(ConfigError, match=r"grid.duration_s.*expected a key that is not also in \[set\]"):
        load_spec(_spec(tmp_path, 'scenario = "hand_impact"\n[set]\nduration_s = 1.0\n[grid]\nduration_s = [2.0]\n',
                        "bad.toml"))


def test_an_axis_of_mixed_kinds_and_an_unreachable_scheduler(tmp_path, capsys):
    # a choice of a number and a name (pfl_region takes both) ends as a text column, the table readable
    spec = load_spec(_spec(tmp_path, 'scenario = "sea_impact"\nruns = 4\nseed = 3\n[set]\nduration_s = 0.2\n'
                                     '[random]\npfl_region = { choice = [0, "hand"] }\n'))
    run_campaign(spec, tmp_path / "out", workers=0)
    rows = _table(tmp_path / "out")
    assert {r["pfl_region"] for r in rows} == {"0", "hand"} and all(r["error"] is None for r in rows)
    # a scheduler nobody listens on: a usage error naming it, no traceback
    port = free_port()
    assert hil_main(["campaign", str(spec.path), "--out", str(tmp_path / "o2"),
                     "--scheduler", f"tcp://127.0.0.1:{port}"]) == 3
    err = capsys.readouterr().err
    assert f"--scheduler: tcp://127.0.0.1:{port}: expected a reachable Dask scheduler" in err
