"""Thresholds from data: per-joint contact and collision thresholds proposed from a false-alarm campaign's
largest free-motion residuals (DLR's rule: the largest free-motion residual times a margin), what they
would have done on an impact campaign, and a parameter file that `hil-sim run --params` and a scenario's
[firmware] table take."""
from __future__ import annotations

from pathlib import Path

from arm_description import ConfigError
from joint_firmware import params as fw_params

COLLISION_OVER_CONTACT = 2.0  # the table's defaults keep collision thresholds at twice the contact ones


def read_rows(folder: Path) -> list[dict]:
    import pyarrow.parquet as pq
    path = Path(folder) / "results.parquet"
    try:
        return pq.read_table(path).to_pylist()
    except (OSError, ValueError) as e:
        raise ConfigError(str(path), "", None, f"a campaign's results (hil-sim campaign --out): {e}") from None


def joints_of(rows: list[dict]) -> int:
    return sum(1 for k in rows[0] if k.startswith("max_r_free_nominal_Nm_j")) if rows else 0


def propose(rows: list[dict], margin: float, floor_Nm: float) -> dict[str, float]:
    """The thresholds from the runs without a contact: contact = max(margin x largest |r| in that phase,
    floor), the accelerating one at least the constant-velocity one, collision = 2 x contact."""
    free = [r for r in rows if r.get("error") is None and r.get("onset_s") is None]
    if not free:
        raise ConfigError("tune", "runs", len(rows), "a campaign with free-motion runs (no contact), such as "
                          "hil_sim/campaigns/false_alarm.toml")
    n = joints_of(free)
    out = {}
    for j in range(1, n + 1):
        nom = max(r[f"max_r_free_nominal_Nm_j{j}"] for r in free)
        acc = max(nom, max(r[f"max_r_free_accel_Nm_j{j}"] for r in free))
        for phase, worst in (("nominal", nom), ("accel", acc)):
            contact = max(margin * worst, floor_Nm)
            out[f"contact_{phase}_Nm_j{j}"] = _fit(f"contact_{phase}_Nm_j{j}", contact)
            out[f"collision_{phase}_Nm_j{j}"] = _fit(f"collision_{phase}_Nm_j{j}", COLLISION_OVER_CONTACT * contact)
    return out


def _fit(name: str, value: float) -> float:
    p = fw_params.BY_NAME[name]
    return round(min(p.maximum, max(p.minimum, value)), 3)


def would_declare(row: dict, thresholds: dict[str, float], n: int) -> bool:
    """A collision by the recorded maxima: some joint's largest |r| while touching above its constant-velocity
    collision threshold (an estimate: it ignores debounce and the accelerating phase's higher level)."""
    return any((row.get(f"max_r_contact_Nm_j{j}") or 0.0) > thresholds[f"collision_nominal_Nm_j{j}"]
               for j in range(1, n + 1))


def in_force(row: dict, n: int) -> dict[str, float]:
    return {f"{name}_j{j}": row[f"{name}_j{j}"] for name in ("contact_nominal_Nm", "collision_nominal_Nm",
                                                              "contact_accel_Nm", "collision_accel_Nm")
            for j in range(1, n + 1)}


def write_params(path: Path, values: dict[str, float], header: str) -> None:
    Path(path).write_text(fw_params.file_text(values, header), encoding="utf-8")


def read_params(path: Path | str) -> dict[str, str]:
    """A parameter file (joint_firmware.params.read_file) as --set values."""
    return {k: repr(v) for k, v in fw_params.read_file(path).items()}
