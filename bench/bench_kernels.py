"""The compiled hot path (issue 15): each kernel against its Pinocchio peer, interleaved in one run.

Run: .venv/bin/python bench/bench_kernels.py
Figures are the best of interleaved rounds (this shared 2-core VM drifts by up to 2x over minutes):
- plant tick (FlexibleJointPlant.step: RK4 with 2 substeps, 8 ABA stages, springs, friction, end stops,
  contacts, truth), 7-DoF without contact and pressing a hand region, 1-DoF; peer: the 8 `pin.aba` calls
  alone that any tick of a Python loop around Pinocchio must make (a floor for that design, not a tick);
- firmware math per tick: the compiled observer (M, C^T q', g in one pass) and the PD with g(q_ref);
  peer: pin.crba + pin.computeCoriolisMatrix + pin.computeGeneralizedGravity (observer) and gravity (PD);
- one ABA call from Python: numba kernel against pin.aba (a call-overhead comparison: compiling single
  calls gains nothing, whole steps do);
- the joint modules' SYNC sampling with frame packing (7 sensor frames, aux every 10th);
- entering a compiled call from Python: the lockstep loop's three big entries (the firmware's quiet tick,
  the bus run with the modules' sampling, the cycle's end) called with their real arguments, against a
  no-op compiled function taking the same arguments (what numba's dispatch and the unboxing of each
  argument cost, whatever the kernel does), a no-op with one array, and a no-op taking the quiet tick's
  arguments bundled into one numba StructRef (a remedy measured here, not used by the kernels yet);
- compile: a cold compile of every kernel into an empty cache, then a process that loads them all (serve),
  and one that loads what a run of hand_impact calls, each at its first call (`hil-sim run`).
Targets: plant 7-DoF <= 20 us without contact, <= 30 us with one; firmware tick <= 25 us (bench_firmware).
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
import pinocchio as pin

from arm_description import load_builtin, rbd
from hil_sim.contacts import BodyRegionContact, LinkPoint
from hil_sim.electronics import JointElectronics, SensorSettings
from hil_sim.iso15066 import REGIONS
from hil_sim.plant import FlexibleJointPlant
from joint_firmware import kernels as fk
from joint_firmware.observer import MomentumObserver

Q7 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
ROUNDS = 7


def per_call_us(f, number: int) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        f()
    return (time.perf_counter() - t0) / number * 1e6


def interleaved(pairs: dict[str, callable], number: int) -> dict[str, float]:
    """Best per-call time of each function over ROUNDS rounds, the functions alternating in each round."""
    best = {k: float("inf") for k in pairs}
    for _ in range(ROUNDS):
        for k, f in pairs.items():
            best[k] = min(best[k], per_call_us(f, number))
    return best


def hand_plant() -> FlexibleJointPlant:
    """The 7-DoF arm pressing a hand region (transient body state) with its flange point."""
    robot = load_builtin("lwr7")
    probe = FlexibleJointPlant(robot)
    probe.set_state(Q7)
    pt = LinkPoint(link=7, offset_m=np.array([0.0, 0.0, 0.05]))
    rbd.placements(probe.flat.mi, probe.flat.mf, Q7, *probe.work.arrays[:3])
    R = probe.work.fr[6, :9].reshape(3, 3)
    p = probe.work.fr[6, 9:] + R @ pt.offset_m
    n = np.array([0.0, 0.0, 1.0])
    contact = BodyRegionContact("hand", pt, REGIONS["hand"], surface_m=p + 0.002 * n, normal=n)
    plant = FlexibleJointPlant(robot, contacts=[contact])
    plant.set_state(Q7)
    return plant


def plant_figures() -> list[tuple[str, float, float]]:
    rows = []
    for label, plant, q0 in (("7-DoF, no contact", None, Q7), ("7-DoF, pressing a hand region", "hand", Q7),
                             ("1-DoF (sea1)", None, np.array([0.2]))):
        if plant == "hand":
            p = hand_plant()
        else:
            p = FlexibleJointPlant(load_builtin("lwr7" if len(q0) == 7 else "sea1"))
            p.set_state(q0)
        tau = p.gravity_Nm(q0)
        brake = np.zeros(len(q0))
        model, data = p.model, p.model.createData()
        x = p.x.copy()
        n = len(q0)
        q, dq = x[:n].copy(), x[p.npos:p.npos + n].copy()

        def tick():
            p.x[:] = x  # the same state every call: a pressing contact stays pressed
            p.step(0.001, tau, brake, 0.0003)

        def eight_aba():
            for _ in range(8):
                pin.aba(model, data, q, dq, tau)

        best = interleaved({"kernel": tick, "pin": eight_aba}, 2000)
        if plant == "hand":
            assert p.truth["hand"].force_mag_N > 1.0, "the bench's hand contact must press"
        rows.append((label, best["kernel"], best["pin"]))
    return rows


def firmware_figures() -> list[tuple[str, float, float]]:
    model = load_builtin("lwr7").model
    obs = MomentumObserver(model, np.full(7, 100.0), 0.001)
    q, dq, tau = Q7.copy(), np.full(7, 0.3), np.zeros(7)
    obs.step(q, dq, tau)
    data = model.createData()
    fm, w = obs.flat, rbd.Work(7)
    g, out = np.zeros(7), np.zeros(7)
    K, kp, kd = np.full(7, 1e4), np.full(7, 500.0), np.full(7, 10.0)

    def observer_kernel():
        obs.step(q, dq, tau)

    def observer_pin():
        M = pin.crba(model, data, q)
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g0 = pin.computeGeneralizedGravity(model, data, q)
        return M @ dq, C.T @ dq, g0

    def pd_kernel():
        fk.pd_gravity(fm.mi, fm.mf, fm.grav, q, dq, q, dq, K, kp, kd, *w.arrays[:3], g, out)

    def pd_pin():
        pin.computeGeneralizedGravity(model, data, q)

    obs_best = interleaved({"kernel": observer_kernel, "pin": observer_pin}, 5000)
    pd_best = interleaved({"kernel": pd_kernel, "pin": pd_pin}, 5000)
    fw = rbd.FlatModel.from_pinocchio(model)
    ws = rbd.Work(7)
    fext = np.zeros((7, 6))
    ddq = np.zeros(7)
    fext_pin = pin.StdVec_Force()
    for _ in range(model.njoints):
        fext_pin.append(pin.Force.Zero())
    aba_best = interleaved({
        "kernel": lambda: rbd.aba(fw.mi, fw.mf, fw.grav, q, dq, tau, fext, *ws.arrays, ddq),
        "pin": lambda: pin.aba(model, data, q, dq, tau, fext_pin)}, 10000)
    # identification: one link's fit over its surface points (the firmware does one link a tick); the peer
    # does the same unconstrained fit with Pinocchio's joint Jacobian and numpy over all the points at once
    from arm_description import surfaces
    robot = load_builtin("lwr7")
    sm = surfaces.sample(robot.surfaces)
    best, Jb = np.zeros(fk.ID_COLS), np.zeros((3, 7))
    r_id = np.array([1.0, -2.0, 0.5, 1.5, -0.3, 0.4, 0.1])
    id_rows = []
    for link in (1, 7):
        p0, p1 = int(sm.start[link - 1]), int(sm.start[link])

        def id_kernel():
            fk.identify_link(fm.mi, fm.mf, q, dq, r_id, link - 1, sm.pts, sm.nrm, p0, p1, 0.5, 0.0, *w.arrays[:3], Jb, best)

        def id_pin():
            pin.forwardKinematics(model, data, q)
            J = pin.computeJointJacobian(model, data, q, link)
            R = data.oMi[link].rotation
            P = sm.pts[p0:p1] @ R.T  # (m, 3)
            Jv, Jw = R @ J[:3], R @ J[3:]
            Jp = Jv[None] - np.cross(P[:, :, None], Jw[None], axis=1)  # (m, 3, 7)
            F = np.linalg.solve(Jp @ Jp.transpose(0, 2, 1) + 1e-9 * np.eye(3), (Jp @ r_id)[..., None])[..., 0]
            return np.argmin(np.linalg.norm(r_id - np.einsum("mij,mi->mj", Jp, F), axis=1))

        b = interleaved({"kernel": id_kernel, "pin": id_pin}, 2000)
        id_rows.append((f"identification: one link's fit, link {link} ({p1 - p0} surface points)", b["kernel"], b["pin"]))
    # the identified force's lag-free magnitude (once per identification, on the last link's tick): the peer
    # takes Pinocchio's point Jacobian and numpy's 5-tick means
    rs = np.random.default_rng(2).normal(0.0, 1.0, (fk.RS_ROWS, 7))
    gamma, point, d, out3 = np.full(7, 1.0 - np.exp(-0.1)), sm.pts[int(sm.start[6])], np.array([0.6, -0.8, 0.0]), np.zeros(3)
    half, c0 = fk.FORCE_SPAN // 2, fk.RS_BEFORE - fk.FORCE_LOOKBACK

    def cf_kernel():
        fk.contact_force(fm.mi, fm.mf, q, rs, fk.RS_ROWS, gamma, 6, point, d, *w.arrays[:3], Jb, out3)

    def cf_pin():
        pin.forwardKinematics(model, data, q)
        J = pin.computeJointJacobian(model, data, q, 7)
        R = data.oMi[7].rotation
        Jv, Jw = R @ J[:3], R @ J[3:]
        a = d @ (Jv - np.cross(R @ point, Jw.T).T)
        c = np.arange(c0, fk.RS_BEFORE + 1)
        sums = np.stack([rs[k - half - 1:k + half].sum(axis=0) for k in c])
        tau = (sums + (rs[c + half] - rs[c - half - 1]) / gamma) / fk.FORCE_SPAN
        return (tau @ a).max() / (a @ a)

    cf_kernel()
    assert np.isclose(cf_pin(), out3[0], rtol=1e-9), (cf_pin(), out3[0])  # the peer computes the same force
    b = interleaved({"kernel": cf_kernel, "pin": cf_pin}, 2000)
    id_rows.append(("identification: the force's lag-free magnitude (5 centres, link 7)", b["kernel"], b["pin"]))
    return [("observer: M, C^T q', g and the update (7 joints)", obs_best["kernel"], obs_best["pin"]),
            ("PD with gravity of the reference (7 joints)", pd_best["kernel"], pd_best["pin"]),
            ("one ABA call from Python, with external forces", aba_best["kernel"], aba_best["pin"]), *id_rows]


def electronics_figure() -> float:
    robot = load_builtin("lwr7")
    e = JointElectronics(robot, SensorSettings(encoder_noise_counts=0.3), seed=1, use_fd=True)
    z = np.zeros(7)
    th = Q7 + 0.001
    e.on_sync(0.0, Q7, th, z, z)
    return interleaved({"sync": lambda: e.on_sync(0.0, Q7, th, z, z)}, 5000)["sync"]


def _noop(arity: int):
    """A compiled function of `arity` arguments that does nothing (not cached: made here)."""
    import numba
    names = ", ".join(f"a{i}" for i in range(arity))
    ns: dict = {}
    exec(f"def noop({names}):\n    return 0\n", ns)
    return numba.njit(ns["noop"])


def _bag(values: tuple):
    """The values as the fields of one numba StructRef (the proxy's constructor compiles here, uncached)."""
    from numba import types
    from numba.experimental import structref

    class BagType(types.StructRef):
        def preprocess_fields(self, fields):
            return tuple((name, types.unliteral(typ)) for name, typ in fields)

    class Bag(structref.StructRefProxy):
        pass

    structref.register(BagType)
    structref.define_proxy(Bag, BagType, [f"f{i}" for i in range(len(values))])
    return Bag(*values)


def entry_figures() -> tuple[list[tuple[str, int, float, float]], float, float]:
    """[(entry, arguments, real call us, no-op with the same arguments us)], a no-op with one array, a
    no-op with the quiet tick's arguments as one StructRef. The three joins as the loop calls them with
    its tick in one call off, then that one call (its per-tick arguments and its bag)."""
    from hil_sim import kernels as hk, lockstep
    from hil_sim import scenario
    from hil_sim.loop import Loop

    loop = Loop(scenario.load("hand_impact"))
    loop.run(0.3)  # moving, nothing going on: the quiet tick covers the firmware's ticks
    entries = [(hk, "bus_run_sampling", "bus run with the modules' SYNC sampling", False),
               (fk, "quiet_tick", "firmware quiet tick (receive to command frames)", False),
               (hk, "cycle_end", "cycle end (bus, modules' commands, plant tick)", False),
               (lockstep, "lockstep_tick", "the tick in one call (arguments + bag)", True)]
    took: dict[str, list] = {}
    for one_call in (False, True):
        loop.one_call = one_call
        here = [(mod, name) for mod, name, _, oc in entries if oc == one_call]
        for mod, name in here:
            real = getattr(mod, name)

            def grab(*args, _real=real, _name=name):
                t0 = time.perf_counter()
                out = _real(*args)
                took.setdefault(_name, []).append((time.perf_counter() - t0, args))
                return out
            setattr(mod, name, grab)
        try:
            loop.run(0.2)
        finally:
            for mod, name in here:
                setattr(mod, name, getattr(mod, name).__kwdefaults__["_real"])
    rows = []
    for _, name, label, _ in entries:
        calls = took[name]
        args = calls[-1][1]
        noop = _noop(len(args))
        noop(*args)
        best_noop = interleaved({"noop": lambda: noop(*args)}, 2000)["noop"]
        real_us = min(t for t, _ in calls) * 1e6  # the best of its calls in the loop (they change state)
        rows.append((label, len(args), real_us, best_noop))
    one = _noop(1)
    x = np.zeros(7)
    one(x)
    qt_args = took["quiet_tick"][-1][1]
    bag = _bag(qt_args)
    bag_noop = _noop(1)
    bag_noop(bag)
    best = interleaved({"one": lambda: one(x), "bag": lambda: bag_noop(bag)}, 5000)
    return rows, best["one"], best["bag"]


WARM = "import time; t = time.perf_counter(); from hil_sim.warmup import ensure; ensure(); " \
       "print(time.perf_counter() - t)"
# `hil-sim run`'s way on a complete cache: each kernel loaded at its first call (ensure(preload=False)); the
# load is what the first 50 ticks of hand_impact take beyond the same 50 ticks run again in that process
LAZY = ("import time; from hil_sim import scenario; from hil_sim.run import run_scenario; "
        "from hil_sim.warmup import ensure; ensure(preload=False); "
        "sc = scenario.load('hand_impact', {'duration_s': '0.05'}); t = time.perf_counter(); run_scenario(sc); "
        "first = time.perf_counter() - t; t = time.perf_counter(); run_scenario(sc); "
        "print(first - (time.perf_counter() - t))")


def compile_figures() -> tuple[float, float, float]:
    """(cold compile s, cache load s of every kernel, what `hil-sim run hand_impact` loads s), each in a fresh
    process (the README's first run, then later ones: serve loads every kernel before its clock starts,
    run loads each at its first call)."""
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, JCS_CACHE_DIR=d)
        env.pop("NUMBA_BOUNDSCHECK", None)
        out = []
        for code in (WARM, WARM, LAZY, LAZY, LAZY):
            p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            out.append(float(p.stdout.strip().splitlines()[-1]))
        return out[0], out[1], min(out[2:])  # the lazy load: best of 3 processes (its first after a compile is slower)


def main() -> None:
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"numba {__import__('numba').__version__}, pinocchio {pin.__version__}; {time.strftime('%Y-%m-%d')}")
    print(f"best of {ROUNDS} interleaved rounds; per call in us")
    print()
    print(f"{'plant tick':<52} {'compiled':>9} {'8x pin.aba':>11} {'ratio':>6}")
    for label, k, p in plant_figures():
        print(f"{label:<52} {k:9.1f} {p:11.1f} {p / k:6.2f}")
    print()
    print(f"{'firmware math':<52} {'compiled':>9} {'pinocchio':>11} {'ratio':>6}")
    for label, k, p in firmware_figures():
        print(f"{label:<52} {k:9.2f} {p:11.2f} {p / k:6.2f}")
    print()
    print(f"joint modules at SYNC (sample, pack 7 frames + aux/10, can.Message each): {electronics_figure():.1f} us")
    rows, one_us, bag_us = entry_figures()
    print()
    print(f"{'entering a compiled call from Python (per call, us)':<52} {'args':>5} {'call':>7} {'no-op':>7}")
    for label, n_args, real_us, noop_us in rows:
        print(f"{label:<52} {n_args:5d} {real_us:7.2f} {noop_us:7.2f}")
    print(f"a no-op with one array: {one_us:.2f} us; with the quiet tick's {rows[1][1]} arguments in one StructRef: "
          f"{bag_us:.2f} us")
    cold, warm, lazy = compile_figures()
    print(f"kernels: cold compile into an empty cache {cold:.1f} s; a later process loads them all in {warm:.2f} s "
          f"(serve's preload); `hil-sim run hand_impact` loads what it calls in {lazy:.2f} s (each at its first call; "
          "best of 3 processes)")


if __name__ == "__main__":
    main()
