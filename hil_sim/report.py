"""`hil-sim report DIR...`: a campaign's results as one self-contained HTML page (plots embedded) and the
PNGs beside it: detection by link, region and speed, the delay distribution, forces against their ISO/TS
15066 limits, the misses with the command that reproduces each, false alarms per simulated hour with the
worst margin and its pose, and per joint the ROC curve from the recorded residual maxima."""
from __future__ import annotations

import base64
import html
import io
import json
import shlex
from pathlib import Path

import numpy as np

from arm_description import ConfigError

from .tune import read_rows

SPEED_BINS_M_S = (0.0, 0.25, 0.5, 1.0, np.inf)


def _meta(folder: Path) -> dict:
    try:
        return json.loads((Path(folder) / "campaign.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def reproduce(row: dict, meta: dict) -> str:
    """The hil-sim run command line that repeats this run."""
    parts = ["hil-sim", "run", meta.get("scenario", "SCENARIO")]
    for key, v in meta.get("set", {}).items():
        parts += ["--set", f"{key}={v}"]
    for key in meta.get("axes", []):
        v = row.get(key)
        if v is not None:
            parts += ["--set", f"{key}={json.dumps(v) if isinstance(v, list) else v}"]
    return " ".join(shlex.quote(p) for p in parts)


def roc(impacts: list[dict], free: list[dict], joint: int, free_hours: float) -> tuple[np.ndarray, np.ndarray,
                                                                                          np.ndarray]:
    """As the threshold on one joint sweeps: the share of impacts whose largest |r| while touching passes it,
    and the free-motion runs whose largest |r| passes it per simulated hour (a run counted once)."""
    hit = np.array([r.get(f"max_r_contact_Nm_j{joint}") or 0.0 for r in impacts])
    quiet = np.array([r[f"max_r_free_Nm_j{joint}"] for r in free])
    top = max(hit.max(initial=0.0), quiet.max(initial=0.0)) * 1.1 + 1e-9
    thr = np.linspace(0.0, top, 200)
    p_detect = np.array([(hit > t).mean() if hit.size else np.nan for t in thr])
    fa_per_h = np.array([(quiet > t).sum() / free_hours if free_hours > 0 else np.nan for t in thr])
    return thr, p_detect, fa_per_h


def build(folders: list[Path], out: Path) -> Path:
    """Write out/report.html and the PNGs; returns the HTML's path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for f in folders:
        meta = _meta(f)
        for r in read_rows(f):
            r["_meta"] = meta
            rows.append(r)
    ok = [r for r in rows if r.get("error") is None]
    failed = [r for r in rows if r.get("error") is not None]
    impacts = [r for r in ok if r.get("onset_s") is not None]
    free = [r for r in ok if r.get("free_s")]
    if not ok:
        raise ConfigError(", ".join(map(str, folders)), "", None, "campaign results with at least one completed run")
    n = sum(1 for k in ok[0] if k.startswith("max_r_free_Nm_j"))
    out.mkdir(parents=True, exist_ok=True)
    figures: list[tuple[str, str]] = []

    def save(fig, name: str, title: str) -> None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        (out / f"{name}.png").write_bytes(buf.getvalue())
        figures.append((title, base64.b64encode(buf.getvalue()).decode()))
        plt.close(fig)

    sections = []
    if impacts:
        fig, axes = plt.subplots(1, 3, figsize=(17, 4.5))
        speed = np.array([r.get("speed_at_onset_m_s") or 0.0 for r in impacts])
        groups = [("link", [r["contact_link"] for r in impacts]),
                  ("region", [r["contact_region"] for r in impacts]),
                  ("speed at onset (m/s)", [_speed_bin(s) for s in speed])]
        for ax, (label, keys) in zip(axes, groups):
            names = sorted(set(keys), key=lambda k: (isinstance(k, str), k))
            rate = [np.mean([r["detected"] for r, k in zip(impacts, keys) if k == nm]) for nm in names]
            delay = [np.median([r["delay_ms"] for r, k in zip(impacts, keys) if k == nm and r["detected"]] or [np.nan])
                     for nm in names]
            x = np.arange(len(names))
            ax.bar(x, rate, color="tab:blue", alpha=0.7)
            ax.set_ylim(0, 1.05)
            ax.set_ylabel("detection rate")
            ax.set_xticks(x, [str(nm) for nm in names], rotation=45, ha="right")
            ax.set_title(f"by {label}")
            ax2 = ax.twinx()
            ax2.plot(x, delay, "o-", color="tab:red")
            ax2.set_ylim(bottom=0)
            ax2.set_ylabel("median delay (ms)", color="tab:red")
        fig.tight_layout(w_pad=4)
        save(fig, "detection", "Detection rate (bars) and median delay from onset (dots)")
        fig, ax = plt.subplots(figsize=(6, 4))
        delays = [r["delay_ms"] for r in impacts if r["detected"]]
        ax.hist(delays, bins=30, color="tab:blue")
        ax.set_xlabel("delay from contact onset to the collision (ms)")
        ax.set_ylabel("runs")
        save(fig, "delay", "Delay distribution")
        fig, ax = plt.subplots(figsize=(7, 4))
        tr = [(r["speed_at_onset_m_s"] or 0.0, r["peak_force_N"] / r["limit_transient_N"]) for r in impacts
              if r.get("limit_transient_N")]
        qs = [(r["speed_at_onset_m_s"] or 0.0, r["quasi_static_force_N"] / r["limit_quasi_static_N"]) for r in impacts
              if r.get("limit_quasi_static_N")]
        if tr:
            ax.scatter(*zip(*tr), s=10, label="transient peak / its limit")
        if qs:
            ax.scatter(*zip(*qs), s=10, label="quasi-static / its limit")
        ax.axhline(1.0, color="k", lw=1)
        ax.set_xlabel("contact point speed at onset (m/s)")
        ax.set_ylabel("force / ISO/TS 15066 limit")
        ax.legend()
        save(fig, "forces", "Forces against their ISO/TS 15066 limits (above 1: exceeded)")
        misses = [r for r in impacts if not r["detected"]]
        over = [r for r in impacts if not r["verdict_ok"]]
        rows_html = "".join(f"<tr><td>{r['run']}</td><td>{r['contact_link']}</td><td>{html.escape(str(r['contact_region']))}"
                            f"</td><td>{(r['speed_at_onset_m_s'] or 0):.3f}</td><td>{r['peak_force_N']:.1f}</td>"
                            f"<td><code>{html.escape(reproduce(r, r['_meta']))}</code></td></tr>" for r in misses)
        sections.append(f"<h2>Impacts</h2><p>{len(impacts)} runs with a contact: {len(impacts) - len(misses)} "
                        f"declared a collision, {len(misses)} missed; {len(over)} failed their verdict (a force "
                        f"over its limit, or a contact over a threshold never declared).</p>"
                        + (f"<h3>Misses</h3><table><tr><th>run</th><th>link</th><th>region</th><th>speed m/s</th>"
                           f"<th>peak N</th><th>reproduce</th></tr>{rows_html}</table>" if misses else ""))
    if free:
        hours = sum(r["free_s"] for r in free) / 3600.0
        alarms = sum(r["false_alarms"] for r in free)
        worst = max(free, key=lambda r: r.get("worst_free_ratio") or 0.0)
        sections.append(
            f"<h2>Free motion</h2><p>{hours * 60:.1f} simulated minutes with nothing touching, over {len(free)} runs: "
            f"{alarms} false alarms, {alarms / hours if hours else 0:.2f} per hour. Closest to a contact: "
            f"{(worst.get('worst_free_ratio') or 0) * 100:.1f} % of joint {worst.get('worst_free_joint')}'s contact "
            f"threshold, run {worst['run']} at t = {worst.get('worst_free_t_s')} s, q = {worst.get('worst_free_q_deg')} "
            f"deg (<code>{html.escape(reproduce(worst, worst['_meta']))}</code>).</p>")
        if impacts:
            fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.2), squeeze=False)
            for j in range(1, n + 1):
                ax = axes[0, j - 1]
                _, p, fa = roc(impacts, free, j, hours)
                ax.plot(fa, p, "-")
                ax.set_xscale("symlog", linthresh=1.0)
                ax.set_xlabel("false alarms per hour")
                ax.set_title(f"joint {j}")
                if j == 1:
                    ax.set_ylabel("P(impact passes it)")
            save(fig, "roc", "Per joint, as its threshold sweeps: the share of impacts whose residual passes it "
                             "against free-motion runs passing it per hour (from the recorded maxima)")
    if failed:
        sections.append("<h2>Failed runs</h2><ul>" + "".join(f"<li>run {r['run']}: {html.escape(r['error'])}</li>"
                                                             for r in failed) + "</ul>")
    body = "".join(sections) + "".join(f"<h3>{html.escape(t)}</h3><img src='data:image/png;base64,{b}'/>"
                                       for t, b in figures)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>campaign report</title><style>body{{font-family:"
            f"sans-serif;max-width:1200px;margin:2em auto}}table{{border-collapse:collapse}}td,th{{border:1px solid "
            f"#ccc;padding:2px 6px}}img{{max-width:100%}}</style></head><body><h1>Campaign report</h1><p>"
            f"{html.escape(', '.join(map(str, folders)))}: {len(rows)} runs ({len(failed)} failed)</p>{body}</body></html>")
    path = out / "report.html"
    path.write_text(page, encoding="utf-8")
    return path


def _speed_bin(s: float) -> str:
    for lo, hi in zip(SPEED_BINS_M_S, SPEED_BINS_M_S[1:]):
        if lo <= s < hi:
            return f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">{lo:g}"
    return "?"
