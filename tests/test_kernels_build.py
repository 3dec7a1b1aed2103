"""The compiled path as a user meets it: one implementation (compiled, cached, or NUMBA_DISABLE_JIT=1
give the same bytes), a first run that says it compiles, a cache that never serves stale code, and
kernels that compile one signature each (a second one would be a silent recompile in the loop)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HIL_SIM = [sys.executable, "-m", "hil_sim.cli"]
MESSAGE = "compiling simulation kernels, first run only ..."


def _env(cache: Path, **extra) -> dict:
    # the raw log is stamped from the wall clock: pinned, so that runs seconds apart log the same bytes
    env = dict(os.environ, JCS_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT), SOURCE_DATE_EPOCH="1797363343")
    env.pop("NUMBA_DISABLE_JIT", None)
    env.pop("NUMBA_BOUNDSCHECK", None)  # these runs compile everything cold; bounds checks add 20 % to that
    env.update(extra)
    return env


def test_cold_compile_cache_load_and_plain_python_record_byte_identical_runs(tmp_path):
    """GIVEN an empty kernel cache WHEN sea_impact runs on the timed bus (through the contact and its
    detection) cold, again from the cache, and with NUMBA_DISABLE_JIT=1 THEN the first run says it
    compiles, the others do not, and the MCAP and the raw log of all three are byte-identical."""
    cache = tmp_path / "cache"
    runs = {}
    for name, extra in (("cold", {}), ("cached", {}), ("python", {"NUMBA_DISABLE_JIT": "1"})):
        out, log = tmp_path / f"{name}.mcap", tmp_path / f"{name}.log"
        p = subprocess.run(HIL_SIM + ["run", "sea_impact", "--duration", "1.0", "--set", "bus.model=timed",
                                      "--out", str(out), "--log", str(log), "--json"],
                           env=_env(cache, **extra), capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr
        runs[name] = (p.stderr, out.read_bytes(), log.read_bytes(), p.stdout)
    assert MESSAGE in runs["cold"][0] and " done in " in runs["cold"][0]
    assert MESSAGE not in runs["cached"][0] and MESSAGE not in runs["python"][0]
    # nor that it compiled again (a source's timestamp changed): numba's cache hits say so, not the time the
    # load took on a busy machine (which printed this once a load passed 3 s)
    assert "compiled simulation kernels again" not in runs["cached"][0]
    assert b"JOINT_SENSORS" not in runs["cold"][2]  # a raw .log: frames, no names
    assert runs["cold"][1] == runs["cached"][1] == runs["python"][1]
    assert runs["cold"][2] == runs["cached"][2] == runs["python"][2]
    assert len(runs["cold"][2]) > 20_000
    summary = json.loads(runs["cold"][3])
    assert summary["bus"]["model"] == "timed" and summary["detections"]  # the timed bus, a detection
    # a kernel that both Python and other kernels call is compiled once, for the types Python passes: a
    # literal argument at a call site in compiled code (True, 0) compiled its callee a second time (cold,
    # quiet_tick, command_tick, sense, receive_command and plant_inputs twice or more: about 10 s of 55;
    # later _transmit, wire.pack, the stuffer's _feed and crc15_step, _log: about 3 s of a serial 78 s).
    # So every compiled function of the cold cache has one signature; only the frame length has a second
    # one on purpose (from Python with a message's bytearray, in compiled code with a row of the payloads)
    indexes = sorted(cache.glob("numba-*/*/*.nbi"))
    assert len(indexes) > 60, [f.name for f in indexes]
    # numba's files: <package>_<hash>/<module>.<function>-<line>.py311.nbi, one .nbc per signature
    signatures = {f"{f.parent.name.rsplit('_', 1)[0]}.{f.name.split('-')[0]}":
                  len(list(f.parent.glob(f"{f.name[:-len('.nbi')]}.*nbc"))) for f in indexes}
    assert signatures.pop("hil_sim.canframe.bits_of_frame") == 2
    assert {k: v for k, v in signatures.items() if v != 1} == {}
    assert {"joint_firmware.kernels.quiet_tick", "hil_sim.canbus._transmit", "joint_firmware.wire.pack",
            "hil_sim.canframe._feed", "hil_sim.lockstep.lockstep_tick", "arm_description.rbd.crba"} <= set(signatures)


ONE_CALL = """
import hashlib, sys, tempfile
from pathlib import Path
from hil_sim import scenario
from hil_sim.loop import Loop
from hil_sim.recorder import McapRecorder
sc = scenario.load("sea_impact", {"duration_s": "0.5", "bus.model": sys.argv[1]})
loop = Loop(sc)
with tempfile.TemporaryDirectory() as d:
    rec = McapRecorder(Path(d) / "x.mcap", sc.robot.n, sc.firmware_params)
    loop.bus.add_row_tap(rec.frame_rows)  # a row tap: the quiet ticks run in the one call
    loop.run()
    rec.close()
    digest = hashlib.sha256((Path(d) / "x.mcap").read_bytes()).hexdigest()
print(loop.one_call_ticks, digest, repr(loop.plant.x.tolist()))
"""


@pytest.mark.parametrize("model", ["timed", "ideal"])
def test_the_tick_in_one_call_records_the_same_as_plain_python(model):
    """The lockstep loop's quiet tick in one call (lockstep.lockstep_tick on the timed bus, ideal_tick on
    the ideal one; its arrays in a numba StructRef, with NUMBA_DISABLE_JIT=1 a namespace of them) is the
    same source compiled and as plain Python: a closed loop with only a row tap on its bus (so that the one
    call runs) records the same MCAP bytes and ends in the same plant state both ways, nearly every tick
    of the enabled arm in the one call."""
    outs = []
    for extra in ({}, {"NUMBA_DISABLE_JIT": "1"}):
        env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)  # compiled: the suite's own warm cache
        p = subprocess.run([sys.executable, "-c", ONE_CALL, model], env=env, capture_output=True, text=True,
                           timeout=600, cwd=ROOT)
        assert p.returncode == 0, p.stderr
        outs.append(p.stdout.split(" ", 2))
    assert outs[0] == outs[1]
    assert int(outs[0][0]) > 300, outs[0][0]  # of 500 ticks: enabled at 0.05 s, one in 10 a telemetry tick


PROBE = """
import numpy as np
from arm_description import load_builtin, rbd
from joint_firmware import kernels
fm = rbd.FlatModel.from_pinocchio(load_builtin("sea1").model)
w = rbd.Work(1)
g, out = np.zeros(1), np.zeros(1)
q = np.array([0.4])
kernels.pd_gravity(fm.mi, fm.mf, fm.grav, q, np.zeros(1), q.copy(), np.zeros(1), np.array([1.0e4]),
                   np.zeros(1), np.zeros(1), *w.arrays[:3], g, out)
print(repr(float(out[0])), kernels.pd_gravity.stats.cache_hits.most_common(1))
"""


def _probe(pkg_root: Path, cache: Path) -> tuple[float, bool]:
    env = _env(cache)
    env["PYTHONPATH"] = str(pkg_root)
    p = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=300,
                       cwd=pkg_root)
    assert p.returncode == 0, p.stderr
    value, hits = p.stdout.split(" ", 1)
    return float(value), "1)" in hits  # a cache hit on the kernel's one signature


def test_an_edit_to_a_kernel_or_to_a_function_it_calls_in_another_module_is_compiled_not_served_stale(tmp_path):
    """numba's own cache keys a function by its file only (an edit in a callee's module goes unseen);
    the project's cache directory is keyed by every kernel module's source."""
    pkg = tmp_path / "src"
    for name in ("arm_description", "joint_firmware", "hil_sim"):
        shutil.copytree(ROOT / name, pkg / name, ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "cache"
    base, hit = _probe(pkg, cache)
    again, hit_again = _probe(pkg, cache)
    assert base == again and not hit and hit_again  # compiled once, then loaded
    # g(0.4) of sea1 through pd_gravity: out = g + kp (...) + kd (...) = g with kp = kd = 0
    assert abs(base) > 1.0
    # 1. the kernel itself (joint_firmware/kernels.py): out = 2 g + ...
    k = pkg / "joint_firmware" / "kernels.py"
    k.write_text(k.read_text().replace("out[j] = g[j] + kp[j]", "out[j] = 2.0 * g[j] + kp[j]"))
    edited, hit = _probe(pkg, cache)
    assert not hit and edited == 2.0 * base
    # 2. a function it calls from another module (arm_description/rbd.py gravity_terms): g tripled
    r = pkg / "arm_description" / "rbd.py"
    src = r.read_text()
    assert src.count("g[i] = dot6(vec[i, S], vec[i, F])") == 1
    r.write_text(src.replace("g[i] = dot6(vec[i, S], vec[i, F])", "g[i] = 3.0 * dot6(vec[i, S], vec[i, F])"))
    callee, hit = _probe(pkg, cache)
    assert not hit and callee == 6.0 * base


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"), reason="no compiled signatures")
def test_each_entry_kernel_compiles_one_signature_over_a_closed_loop_run():
    """The Python side passes the same types every tick: after warm-up and a run of the 7-DoF loop with
    contacts on the timed bus, no entry kernel has a second compiled signature."""
    from hil_sim import canbus, canframe
    from hil_sim import kernels as hk, lockstep
    from hil_sim import scenario as scn
    from hil_sim.run import run_scenario
    from hil_sim.warmup import warm_all
    from arm_description import rbd
    from joint_firmware import e2e_monitor as e2e, kernels as fk, quietbag, wire
    from joint_firmware.trajectory import sample_profile
    warm_all()
    sc = scn.load("hand_impact", {"duration_s": "0.8"})
    res = run_scenario(sc, None, None, None)
    contact = res.to_json()["contacts"][0]
    assert contact["onset_s"] is not None and contact["peak_force_N"] > 10.0  # the contact happened
    res = run_scenario(scn.load("chest_impact", {"duration_s": "0.8"}), None, None, None)  # and the ideal bus's
    assert res.to_json()["bus"]["model"] == "ideal" and res.ticks == 800
    entries = [hk.plant_tick, hk.truth, hk.plant_derivative, hk.sample_frames, hk.receive_command, hk.end_cycle,
               fk.observer_step, fk.observer_reset, fk.estimator_step, fk.estimator_predict, fk.sense,
               fk.detect, fk.flange_wrench, fk.limit_torque, fk.encode_commands, fk.command_tick, fk.telemetry_frames, fk.pack_sync, e2e.monitor_accept,
               e2e.monitor_report, fk.pd_gravity, rbd.crba, rbd.gravity, rbd.placements, rbd.force_torques, canbus.bus_run,
               canbus.enqueue, canbus.enqueue_rows, canbus.take_inboxes, canbus.late_flags, fk.front_rows, wire.put_rows, canbus.load_at,
               hk.bus_run_sampling, hk.cycle_end, hk.effective_delay, hk.plant_inputs, fk.pfl_scale,
               fk.quiet_tick, fk.identify_link, fk.point_force_along, sample_profile, lockstep.lockstep_tick,
               lockstep._make_bag, quietbag._make, lockstep.ideal_tick, canbus.log_rows, canbus.log_demand,
               canbus.log_pick]
    for k in entries:
        assert len(k.signatures) == 1, f"{k.__name__}: {k.signatures}"
    # the frame length is also compiled into bus_run for a row of its payload table (a second, intended
    # signature while the cache is cold); from Python it is called with the message's bytearray only
    from_python = [sig for sig in canframe.bits_of_frame.signatures if "bytearray" in str(sig)]
    assert len(from_python) == 1, canframe.bits_of_frame.signatures


WARM_THEN_RUN = """
import json, sys
from numba.core.registry import CPUDispatcher
from hil_sim import scenario as scn
from hil_sim.run import run_scenario
from hil_sim.warmup import warm_all


def dispatchers():
    # every compiled function of the project's modules loaded so far: its number of compiled signatures
    out = {}
    for name, mod in list(sys.modules.items()):
        if mod is not None and name.split(".")[0] in ("joint_firmware", "hil_sim", "arm_description", "host_tools"):
            for attr, v in list(vars(mod).items()):
                if isinstance(v, CPUDispatcher):
                    out[f"{name}.{attr}"] = len(v.signatures)
    return out


warm_all()
names = sorted(p.stem for p in scn.SCENARIOS_DIR.glob("*.toml") if p.stem != "free_motion_long")  # = free_motion's
new = {}
for name in names:
    before = dispatchers()
    assert run_scenario(scn.load(name, {})).ticks > 0
    new[name] = {k: [before.get(k, 0), v] for k, v in dispatchers().items() if v != before.get(k, 0)}
print(json.dumps(new))
"""


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"), reason="no compiled signatures")
def test_the_warm_up_leaves_nothing_to_compile_or_load_inside_any_shipped_scenario():
    """After warm_all (what serve calls before the first tick), running every shipped scenario (as
    `hil-sim run` runs it: the summary's row taps too) gives no compiled function a signature it did not
    have: nothing is compiled, or loaded from the cache, inside a tick (in a served loop such a first call
    is a stall: the identification's fit, loaded at hand_impact's impact, was a 7.5 ms tick). In a fresh
    interpreter: in this one, earlier tests may have loaded what the warm-up misses (canbus.log_pick, 1 s of
    compile in a new cache's first run, went unseen so)."""
    p = subprocess.run([sys.executable, "-c", WARM_THEN_RUN], capture_output=True, text=True, timeout=600,
                       cwd=ROOT)
    assert p.returncode == 0, p.stderr
    new = json.loads(p.stdout.strip().splitlines()[-1])
    assert len(new) >= 9
    for name, compiled in new.items():
        assert not compiled, f"{name}: compiled or loaded inside the run: {compiled}"
