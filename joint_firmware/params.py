"""The firmware parameter table: every parameter declared once.

Each entry has a name (unit in the name), a wire index (PARAM_REQ/PARAM_RESP),
unit, default, min, max, type, when it may be written, and one line of doc.
Per-joint parameters are declared once as a block of seven entries at
`base + joint - 1`, named `<name>_j<joint>`. The CAN parameter service, the
host CLI (`jointctl param list`) and docs/PARAMETERS.md
(`python -m joint_firmware.params --markdown`) are all generated from here.

Sources of defaults:
- Collision thresholds per joint {20,20,18,18,16,14,12} Nm (accelerating) are
  libfranka's example setCollisionBehavior values; the constant-velocity
  (nominal) upper thresholds are half of those, following the example's
  20 Nm / 10 Nm split. Contact (lower) thresholds are half the upper ones,
  except joint 1's (3.5 / 7 Nm): measured from free motion, see docs/FIRMWARE.md.
- Joint PD gains {600,600,600,600,250,150,50} Nm/rad and {50,50,50,50,30,25,15}
  Nm s/rad are libfranka's joint impedance example gains.
- Torque limits {87,87,87,87,12,12,12} Nm and velocity limits
  {2.175 x4, 2.61 x3} rad/s are Franka's published joint limits; the
  trajectory defaults use half of the velocity limit and a conservative
  acceleration so the accelerating phase stays short.
- Observer gain 100 1/s: detection within about 10 ms (the residual's time
  constant), with K_O * dt_s = 0.1 at 1 kHz, well inside the discrete
  observer's stability bound K_O * dt_s < 1.
"""
from __future__ import annotations

import argparse
import enum
import math
import sys
from dataclasses import dataclass

from .iso15066 import REGIONS
from .protocol import MAX_JOINTS, Strategy


class Write(enum.Enum):
    ALWAYS = "always"
    NOT_OPERATIONAL = "not while operational"  # only with the motors disabled (INIT, DISABLED, FAULT)
    READ_ONLY = "read only"


class Kind(enum.Enum):
    FLOAT = "float"
    INT = "int"
    BOOL = "bool"
    ENUM = "enum"


@dataclass(frozen=True)
class Param:
    name: str
    index: int
    unit: str
    default: float
    minimum: float
    maximum: float
    kind: Kind
    write: Write
    doc: str
    joint: int = 0  # 1..7 for per-joint entries, 0 otherwise
    choices: tuple[str, ...] = ()

    def check(self, value: float) -> str | None:
        """None when `value` is acceptable, else the reason (with the allowed range)."""
        if value != value:  # NaN
            return f"{self.name}: NaN is not a value; allowed [{self.minimum:g}, {self.maximum:g}] {self.unit}"
        if value < self.minimum or value > self.maximum:
            return (f"{self.name}: {value:g} outside the allowed range "
                    f"[{self.minimum:g}, {self.maximum:g}] {self.unit}".rstrip())
        if self.kind is not Kind.FLOAT and value != int(value):
            return f"{self.name}: {value:g} is not a whole number ({self.kind.value})"
        return None


_TABLE: list[Param] = []


def _p(name, index, unit, default, lo, hi, write, doc, kind=Kind.FLOAT, choices=()):
    _TABLE.append(Param(name, index, unit, float(default), float(lo), float(hi), kind, write, doc,
                        choices=tuple(choices)))


def _per_joint(name, base, unit, defaults, lo, hi, write, doc, kind=Kind.FLOAT):
    if isinstance(defaults, (int, float)):
        defaults = [defaults] * MAX_JOINTS
    for j in range(1, MAX_JOINTS + 1):
        _TABLE.append(Param(f"{name}_j{j}", base + j - 1, unit, float(defaults[j - 1]), float(lo), float(hi),
                            kind, write, doc, joint=j))


NO = Write.NOT_OPERATIONAL
FRANKA_COLLISION_ACCEL_NM = (20, 20, 18, 18, 16, 14, 12)
# contact (lower) thresholds: half the collision ones, except joint 1, whose axis is vertical on the arms
# this table is for: no gravity or mass error loads it, and its free-motion residual is the smallest of the
# large joints (docs/FIRMWARE.md), so it can see a press on the upper arm that stays below 5 Nm
CONTACT_ACCEL_NM = (7.0,) + tuple(t / 2 for t in FRANKA_COLLISION_ACCEL_NM[1:])

# --- observer and detection (safety: not while operational)
_per_joint("k_obs_1_s", 0x0100, "1/s", 100.0, 1.0, 500.0, NO,
           "Momentum-observer gain K_O: residual r follows tau_ext through K_O/(s+K_O).")
_per_joint("contact_accel_Nm", 0x0110, "Nm", CONTACT_ACCEL_NM, 0.1, 300.0, NO,
           "Lower (contact) residual threshold while the trajectory accelerates.")
_per_joint("contact_nominal_Nm", 0x0120, "Nm", [t / 2 for t in CONTACT_ACCEL_NM], 0.1, 300.0, NO,
           "Lower (contact) residual threshold at constant velocity or standstill.")
_per_joint("collision_accel_Nm", 0x0130, "Nm", FRANKA_COLLISION_ACCEL_NM, 0.1, 300.0, NO,
           "Upper (collision) residual threshold while the trajectory accelerates.")
_per_joint("collision_nominal_Nm", 0x0140, "Nm", [t / 2 for t in FRANKA_COLLISION_ACCEL_NM], 0.1, 300.0, NO,
           "Upper (collision) residual threshold at constant velocity or standstill.")
# link friction in the observer's model, tau_f = f_v q' + f_c tanh(q' / v_smooth), subtracted from tau_J:
# a held or slowly moving arm then carries no friction bias in r. 0 here (no model); the firmware
# configured from an arm description takes that arm's identified link friction (docs/FIRMWARE.md)
_per_joint("friction_viscous_Nms_rad", 0x0150, "Nm s/rad", 0.0, 0.0, 50.0, NO,
           "Link-side viscous friction f_v in the observer's model (configured: the arm description's value).")
_per_joint("friction_coulomb_Nm", 0x0160, "Nm", 0.0, 0.0, 50.0, NO,
           "Link-side Coulomb friction f_c in the observer's model (configured: the arm description's value).")
_p("friction_smooth_rad_s", 0x0170, "rad/s", 0.01, 0.001, 1.0, NO,
   "Velocity scale v_smooth of the observer's Coulomb term f_c tanh(q'/v_smooth).")
_p("sg_fusion_s", 0x0171, "s", 0.0, 0.0, 100.0, NO,
   "Strain-gauge fusion: the double-encoder joint torque is corrected by the strain gauge's reading "
   "through a first-order filter of this time constant (a stiffness calibration error goes; the gauge's "
   "own low-frequency error comes in); 0: off, the default (docs/FIRMWARE.md).")
_p("sg_fusion_max_Nm", 0x0172, "Nm", 2.0, 0.0, 50.0, NO,
   "Largest correction the strain-gauge fusion applies: what a drifting gauge can move the residual by "
   "before the plausibility check (torque_plausibility_Nm) faults it.")
_p("debounce_samples", 0x0200, "samples", 3, 1, 50, NO,
   "Consecutive ticks above a threshold before contact/collision is declared.", Kind.INT)
_p("isolation_fraction", 0x0201, "", 0.5, 0.05, 1.0, NO,
   "A joint's residual is significant for isolation above this fraction of its contact threshold.")
_p("cart_contact_force_N", 0x0202, "N", 0.0, 0.0, 1000.0, NO,
   "Cartesian contact threshold: the external force at the flange estimated from the residuals "
   "(J^T least squares, as Franka's setCollisionBehavior has it); 0: off (the default: the joint thresholds "
   "alone decide, as before). Free motion measured at most 7.2 N with a 5 % model error: 12 N is 1.7x that "
   "(docs/FIRMWARE.md).")
_p("cart_collision_force_N", 0x0203, "N", 0.0, 0.0, 1000.0, NO,
   "Cartesian collision threshold on the flange force estimate; 0: off (24 N: twice the contact level above).")
_p("cart_contact_moment_Nm", 0x0204, "Nm", 0.0, 0.0, 500.0, NO,
   "Cartesian contact threshold on the flange moment estimate; 0: off (free motion: at most 0.41 Nm).")
_p("cart_collision_moment_Nm", 0x0205, "Nm", 0.0, 0.0, 500.0, NO,
   "Cartesian collision threshold on the flange moment estimate; 0: off.")
_p("ident_window_ms", 0x0206, "ms", 10.0, 0.0, 100.0, NO,
   "Identification: after an episode's first contact or collision, the residual of largest norm over this "
   "window is fitted with a point force on each link's surface (one link per tick after the window); 0: off.")
_p("ident_mu", 0x0207, "", 0.5, 0.0, 2.0, NO,
   "Identification: friction coefficient of the contact (the fitted force lies in this cone about the "
   "surface's inward normal).")
_p("ident_tol_Nm", 0x0208, "Nm", 1.0, 0.0, 50.0, NO,
   "Identification: a link is a candidate when its best fit leaves a residual norm under this, or under "
   "ident_tol_fraction of |r| if larger (the model's and the sensing's error).")
_p("ident_tol_fraction", 0x0209, "", 0.15, 0.0, 1.0, NO,
   "Identification: the candidate tolerance relative to |r| (see ident_tol_Nm).")
_p("ident_force_prior_N", 0x020A, "N", 150.0, 0.0, 5000.0, NO,
   "Identification: the scale of the contact forces expected (a Gaussian prior on the fitted force, against "
   "ident_tol_Nm's residual error): of the points that explain r about equally, the one needing the least "
   "force is taken; 0: least squares alone.")

# --- reaction
_p("reflex_strategy", 0x0210, "", int(Strategy.REFLEX), 0, max(Strategy), Write.ALWAYS,
   "Reaction to a collision (also settable by host command; BUSY during a reaction).", Kind.ENUM,
   choices=[s.name for s in Strategy])
_p("k_reflex", 0x0211, "", 1.0, 0.0, 5.0, NO, "Reflex gain K_R in tau_m = g(q) + K_R r.")
_p("k_admittance_rad_Nms", 0x0212, "rad/(N m s)", 0.05, 0.0, 1.0, NO,
   "Admittance: reference velocity = k_admittance * r.")
_p("reaction_time_s", 0x0213, "s", 0.3, 0.01, 10.0, NO,
   "Time in REACTION before the arm holds and awaits acknowledge.")
_p("auto_recovery", 0x0214, "", 0, 0, 1, NO,
   "1: a latched collision clears by itself after auto_recovery_delay_s with the residuals below contact level.",
   Kind.BOOL)
_p("auto_recovery_delay_s", 0x0215, "s", 1.0, 0.1, 60.0, NO, "Quiet time before automatic recovery.")
_p("retract_m", 0x0218, "m", 0.05, 0.0, 0.3, NO,
   "RETRACT: how far the reaction moves the identified contact point along the identified force (away from the "
   "body), at ISO 10218-1's reduced speed of 0.25 m/s; until the identification is done (ident_window_ms and "
   "a tick a link after the detection) it reacts as REFLEX.")
_p("pfl_region", 0x0217, "", 0, 0, len(REGIONS), NO,
   "Power and force limiting: the ISO/TS 15066 body region to protect (NONE: off). Each tick of a move the "
   "trajectory is slowed so that every link frame origin moves at most at the permissible speed of Annex A for "
   "that region and the robot's effective mass at that point along its motion (the firmware's own model); "
   "never faster than the commanded profile.", Kind.ENUM, choices=["NONE"] + [k.upper() for k in REGIONS])
_p("contact_escalation_s", 0x0216, "s", 0.25, 0.0, 10.0, NO,
   "A contact-level detection that lasts this long while a move drives the arm on escalates to a collision "
   "(the strategy's reaction); 0: never. Default: half the 0.5 s transient phase, so that a press seen only "
   "at contact level is reacted to before its force counts as quasi-static (docs/FIRMWARE.md).")
_p("contact_point_force_N", 0x0219, "N", 5.0, 0.0, 1000.0, NO,
   "After an episode's identification, the force the residual implies at the identified point along the "
   "identified force, each tick on the firmware's model: above this, the contact counts as still pressing "
   "(for contact_escalation_s) although no joint threshold sees it; 0: off. Default: above the 2.2 to 3.3 N "
   "that the same base rotation without a contact gives at the points identified on links 3 and 4 (the "
   "largest of each run, exact model or 5 % heavier), below the presses measured there (10th percentile 7.9 "
   "to 8.6 N, true press 10 to 15 N; docs/FIRMWARE.md).")

# --- fault handling
_p("sensor_timeout_cycles", 0x0220, "cycles", 3, 1, 100, NO,
   "Consecutive cycles without a valid sensor frame of a joint before SENSOR_TIMEOUT.", Kind.INT)
_p("e2e_error_limit", 0x0221, "frames", 3, 1, 100, NO,
   "Consecutive E2E-bad frames (CRC, counter, length) of a joint before an E2E fault.", Kind.INT)
_p("e2e_max_delta_counter", 0x0228, "", 3, 1, 15, NO,
   "Largest alive-counter step accepted (AUTOSAR MaxDeltaCounter): a step of 2 to this many means frames were "
   "lost but this one is good and used; 1 accepts only consecutive counters. The default tolerates as many "
   "lost frames as sensor_timeout_cycles does.", Kind.INT)
_p("deflection_limit_rad", 0x0222, "rad", 0.02, 0.001, 0.5, NO,
   "Largest plausible spring deflection |theta - q| before DEFLECTION_LIMIT (default: about 2x the "
   "deflection at full torque of the stiffest joints).")
_p("encoder_jump_rad", 0x0223, "rad", 0.02, 0.0005, 1.0, NO,
   "Largest plausible change of a measured angle in one tick before ENCODER_JUMP.")
_p("torque_plausibility_Nm", 0x0224, "Nm", 15.0, 0.5, 200.0, NO,
   "Largest strain-gauge vs double-encoder torque disagreement before TORQUE_PLAUSIBILITY.")
_p("strain_gauge_check", 0x0225, "", 1, 0, 1, NO, "1: compare the strain-gauge torque with the double-encoder one.",
   Kind.BOOL)
_p("heartbeat_timeout_ms", 0x0226, "ms", 500, 0, 10000, NO,
   "Host heartbeat timeout while enabled: a supervised host silent this long is HEARTBEAT_TIMEOUT (stop, "
   "brake); 0 disables the check. Default 500 ms: five heartbeats of a 100 ms host, and about the stop time "
   "of a move, so a host that dies mid-move stops the arm within one.", Kind.INT)
_p("heartbeat_supervision", 0x0229, "", 0, 0, 1, NO,
   "Which host is supervised: FIRST_HEARTBEAT (0, as a CANopen heartbeat consumer: from the host's first "
   "HEARTBEAT until it says goodbye, a HEARTBEAT with ARG_U8 = 1, or a fault), or FROM_ENABLE (1: every "
   "enabled arm needs heartbeats; ENABLE counts as the first).", Kind.ENUM,
   choices=["FIRST_HEARTBEAT", "FROM_ENABLE"])
_p("sensor_deadline_us", 0x0227, "us", 600, 50, 100000, NO,
   "Sensor frames count for a cycle only if received between its SYNC and this time after the cycle "
   "start (the receive window); a later one is late and counts as missing. At most 90 % of the cycle, "
   "checked on every write (the default is for 1 kHz; a shorter cycle gets 60 % of its period unless set).",
   Kind.INT)

# --- control (safety: not while operational)
_per_joint("kp_Nm_rad", 0x0300, "Nm/rad", (600, 600, 600, 600, 250, 150, 50), 0.0, 5000.0, NO,
           "Motor-side PD stiffness.")
_per_joint("kd_Nms_rad", 0x0310, "Nm s/rad", (50, 50, 50, 50, 30, 25, 15), 0.0, 500.0, NO,
           "Motor-side PD damping.")
_per_joint("tau_max_Nm", 0x0320, "Nm", (87, 87, 87, 87, 12, 12, 12), 0.0, 320.0, NO,
           "Commanded torque limit (link side).")
_per_joint("dtau_max_Nm_s", 0x0330, "Nm/s", 1000.0, 1.0, 100000.0, NO, "Commanded torque rate limit.")
_per_joint("v_max_rad_s", 0x0340, "rad/s", (1.0875, 1.0875, 1.0875, 1.0875, 1.305, 1.305, 1.305), 0.01, 3.0, NO,
           "Trajectory velocity limit.")
_per_joint("a_max_rad_s2", 0x0350, "rad/s^2", 4.0, 0.1, 20.0, NO, "Trajectory acceleration limit.")

# --- telemetry
_p("telemetry_period_ticks", 0x0400, "ticks", 10, 1, 1000, Write.ALWAYS,
   "Telemetry frames (TELEM_STATE, TELEM_JOINT_j) every this many ticks.", Kind.INT)
_p("aux_period_ticks", 0x0401, "ticks", 10, 1, 1000, Write.READ_ONLY,
   "Expected period of JOINT_AUX frames (set by the joint modules).", Kind.INT)

TABLE: tuple[Param, ...] = tuple(sorted(_TABLE, key=lambda p: p.index))
BY_NAME: dict[str, Param] = {p.name: p for p in TABLE}
BY_INDEX: dict[int, Param] = {p.index: p for p in TABLE}
assert len(BY_NAME) == len(TABLE) and len(BY_INDEX) == len(TABLE), "duplicate parameter name or index"


DEADLINE_CYCLE_FRACTION = 0.9  # the step and its commands need the rest of the cycle (100 us of compute at 1 kHz)


def sensor_deadline_max_us(dt_s: float) -> float:
    """The latest receive-window deadline a cycle of dt_s allows, in whole us."""
    return float(math.floor(DEADLINE_CYCLE_FRACTION * dt_s * 1e6 + 1e-9))


def sensor_deadline_default_us(dt_s: float) -> float:
    """The table's default where the cycle allows it, else 60 % of the cycle."""
    d = BY_NAME["sensor_deadline_us"].default
    return d if d <= 0.6 * dt_s * 1e6 else float(int(0.6 * dt_s * 1e6))


def lookup(key: str | int) -> Param:
    """By name, by index (int), or by hex index string ('0x0130'); KeyError(key) for anything else (a
    malformed hex index too)."""
    if isinstance(key, int):
        if key in BY_INDEX:
            return BY_INDEX[key]
        raise KeyError(key)
    if key in BY_NAME:
        return BY_NAME[key]
    if key.lower().startswith("0x"):
        try:
            index = int(key, 16)
        except ValueError:
            raise KeyError(key) from None
        if index in BY_INDEX:
            return BY_INDEX[index]
    raise KeyError(key)


def read_file(path) -> dict[str, float]:
    """A parameter file: TOML, `name = value` with the table's names (hil-sim tune and jointctl param save
    write one), each value checked against the table. Raises arm_description.ConfigError naming the file,
    the key and what is allowed."""
    import tomllib
    from pathlib import Path

    from arm_description import ConfigError
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(str(path), "", None, f"a readable parameter file ({e.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(str(path), "", None, f"a TOML file of name = value ({e})") from None
    out = {}
    for k, v in doc.items():
        p = BY_NAME.get(k)
        if p is None:
            raise ConfigError(str(path), k, v, "a firmware parameter name (docs/PARAMETERS.md)")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(str(path), k, v, "a number")
        reason = p.check(float(v))
        if reason:
            raise ConfigError(str(path), k, v, reason.split(": ", 1)[1])
        out[k] = float(v)
    return out


def file_text(values: dict[str, float], header: str = "") -> str:
    """A parameter file's text (read back by read_file; repr keeps every float's bits)."""
    lines = [f"# {line}" for line in header.splitlines()] + [f"{k} = {float(v)!r}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def defaults(n_joints: int = MAX_JOINTS) -> dict[str, float]:
    return {p.name: p.default for p in TABLE if p.joint <= n_joints}


def per_joint(values: dict[str, float], name: str, n_joints: int) -> list[float]:
    return [values[f"{name}_j{j}"] for j in range(1, n_joints + 1)]


def markdown() -> str:
    out = ["# Firmware parameters", "",
           "Generated from `joint_firmware/params.py` by `python -m joint_firmware.params --markdown`;",
           "a test keeps this file in step with the table. Per-joint parameters occupy seven",
           "consecutive indices (`_j1` .. `_j7`) and are shown once with the index range.",
           "Written over CAN with PARAM_REQ (OP=WRITE, INDEX, float32 VALUE) or `jointctl param set`.", "",
           "| index | name | unit | default | min | max | type | write | description |",
           "|---|---|---|---|---|---|---|---|---|"]
    seen = set()
    for p in TABLE:
        if p.joint:
            base = p.name.rsplit("_j", 1)[0]
            if base in seen:
                continue
            seen.add(base)
            group = [q for q in TABLE if q.joint and q.name.rsplit("_j", 1)[0] == base]
            index = f"0x{group[0].index:04X}-0x{group[-1].index:04X}"
            name = f"{base}_j1..j7"
            dflt = ", ".join(f"{q.default:g}" for q in group)
            if len({q.default for q in group}) == 1:
                dflt = f"{p.default:g}"
        else:
            index, name, dflt = f"0x{p.index:04X}", p.name, f"{p.default:g}"
        kind = p.kind.value + (f" ({', '.join(f'{i}={c}' for i, c in enumerate(p.choices))})" if p.choices else "")
        out.append(f"| {index} | `{name}` | {p.unit} | {dflt} | {p.minimum:g} | {p.maximum:g} | {kind} "
                   f"| {p.write.value} | {p.doc} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m joint_firmware.params", description="Print the parameter table.")
    ap.add_argument("--markdown", action="store_true", help="as the Markdown of docs/PARAMETERS.md")
    args = ap.parse_args(argv)
    if args.markdown:
        sys.stdout.write(markdown())
    else:
        for p in TABLE:
            print(f"0x{p.index:04X} {p.name:<28} {p.default:>10g} {p.unit:<12} [{p.minimum:g}, {p.maximum:g}] "
                  f"{p.write.value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
