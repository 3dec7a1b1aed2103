"""`hil-sim run --plot FILE`: the run's story on one page, from every tick (not the 100 Hz telemetry).

Per joint, the firmware's residual beside the true external joint torque, with the contact and collision
thresholds as the firmware applied them (they step up while the trajectory accelerates: the legend gives
both levels); the reflex state; the contact forces against their ISO/TS 15066 limits (only when the run
has a contact). Every panel carries the same markers: contact onset, first detection, the reaction, and a
shaded band where the firmware is in FAULT (detection suppressed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from joint_firmware import kernels
from joint_firmware import params as P
from joint_firmware.protocol import State


class TickTrace:
    """run_scenario's on_tick: each tick's residual, true external torque, phase and state."""

    def __init__(self, n: int, ticks: int, dt_s: float):
        self.t = (np.arange(ticks) + 1) * dt_s
        self.r = np.zeros((ticks, n))
        self.tau_ext = np.zeros((ticks, n))
        self.accel = np.zeros(ticks, dtype=bool)
        self.state = np.zeros(ticks, dtype=np.int64)
        self.count = 0

    def __call__(self, loop, k: int) -> None:
        fw = loop.fw
        self.r[k] = fw.observer.st[kernels.ST_R]  # the observer's own state: current on the compiled path too
        self.tau_ext[k] = loop.plant.tau_ext_Nm
        self.accel[k] = fw.accelerating
        self.state[k] = int(fw.sm.state)
        self.count = k + 1


def _spans(mask: np.ndarray, t: np.ndarray, dt_s: float) -> list[tuple[float, float]]:
    """[start, end) times of the runs of True in mask."""
    out, start = [], None
    for k, on in enumerate(mask):
        if on and start is None:
            start = t[k] - dt_s
        elif not on and start is not None:
            out.append((start, t[k] - dt_s))
            start = None
    if start is not None:
        out.append((start, t[-1]))
    return out


_MARKS = ("contact onset", "first detection", "reaction", "FAULT: detection suppressed")


def _legend(ax, ncol: int = 1) -> None:
    """The panel's own traces (the markers have one legend for the figure)."""
    pairs = [(h, lab) for h, lab in zip(*ax.get_legend_handles_labels()) if lab not in _MARKS]
    ax.legend([h for h, _ in pairs], [lab for _, lab in pairs], loc="upper right", fontsize=6, ncol=ncol,
              framealpha=0.7)


def plot_run(res, sc, trace: TickTrace, path: Path) -> dict:
    """Draw the run to `path`; returns what it drew (title, panels, markers, FAULT bands) for its tests."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n, m = sc.robot.n, trace.count
    t, r, tau, acc, state = trace.t[:m], trace.r[:m], trace.tau_ext[:m], trace.accel[:m], trace.state[:m]
    pv = P.defaults(n)
    pv.update(sc.firmware_params)
    contacts = [c for c in res.contacts if c.onset_s is not None or c.peak_force_N > 0]
    rows = n + 1 + (1 if contacts else 0)
    fig, axes = plt.subplots(rows, 1, figsize=(10, 1.5 * rows + 1.0), sharex=True, squeeze=False)
    axes = axes[:, 0]
    verdict = res.verdict()
    title = (f"{sc.name}, seed {sc.seed}: verdict {'OK' if verdict['ok'] else 'FAILED'}"
             + (f"  ({sc.description})" if getattr(sc, "description", "") else ""))
    fig.suptitle(title, fontsize=10)
    # the markers every panel shares
    onsets = sorted(c.onset_s for c in res.contacts if c.onset_s is not None)
    detections = [d["t_s"] for d in res.to_json()["detections"]]
    react = np.flatnonzero(state == int(State.REACTION))
    marks = []
    if onsets:
        marks.append((onsets[0], "tab:green", "contact onset"))
    if detections:
        marks.append((detections[0], "tab:orange", "first detection"))
    if len(react):
        marks.append((t[react[0]] - sc.dt_s, "tab:red", "reaction"))
    faults = _spans(state == int(State.FAULT), t, sc.dt_s)
    for ax in axes:
        for x, color, label in marks:
            ax.axvline(x, color=color, lw=0.9, ls=":", label=label)
        for a, b in faults:
            ax.axvspan(a, b, color="0.85", label="FAULT: detection suppressed")
    for j in range(n):
        ax = axes[j]
        ax.plot(t, r[:, j], lw=0.8, color="tab:blue", label="residual r (firmware)")
        ax.plot(t, tau[:, j], lw=0.8, color="black", ls="--", label="true external torque")
        for kind, color in (("contact", "tab:orange"), ("collision", "tab:red")):
            nom, fast = pv[f"{kind}_nominal_Nm_j{j + 1}"], pv[f"{kind}_accel_Nm_j{j + 1}"]
            level = np.where(acc, fast, nom)
            label = f"{kind} threshold ({nom:g} Nm; {fast:g} while accelerating)"
            ax.step(t, level, where="pre", color=color, lw=0.7, label=label)
            ax.step(t, -level, where="pre", color=color, lw=0.7)
        ax.set_ylabel(f"joint {j + 1}\nNm", fontsize=8)
        _legend(ax, ncol=2)
    ax = axes[n]
    ax.step(t, state, where="pre", color="tab:purple", lw=1.0)
    names = {int(s): s.name for s in State}
    ax.set_yticks(sorted(names))
    ax.set_yticklabels([names[k] for k in sorted(names)], fontsize=6)
    ax.set_ylabel("state", fontsize=8)
    if contacts:
        ax = axes[n + 1]
        tf = np.array(res.series["t_f"])
        for c in contacts:
            ax.plot(tf, res.series["force"][c.name], lw=0.8, label=f"{c.name}: true force")
            if c.limit_quasi_static_N is not None:
                ax.axhline(c.limit_quasi_static_N, color="tab:orange", lw=0.7, ls="--",
                           label=f"{c.name}: ISO/TS 15066 quasi-static {c.limit_quasi_static_N:g} N")
                ax.axhline(c.limit_transient_N, color="tab:red", lw=0.7, ls="--",
                           label=f"{c.name}: ISO/TS 15066 transient {c.limit_transient_N:g} N")
        ax.set_ylabel("force\nN", fontsize=8)
        _legend(ax)
    axes[-1].set_xlabel("t (s)")
    # one legend entry per marker kind, above the panels
    handles, labels = [], []
    for h, lab in zip(*axes[0].get_legend_handles_labels()):
        if lab in _MARKS and lab not in labels:
            handles.append(h)
            labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.965), ncol=len(handles), fontsize=7,
                   frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"title": title, "panels": [ax.get_ylabel().replace("\n", " ") for ax in axes],
            "marks": {label: x for x, _, label in marks}, "fault_spans": faults}
