"""Arm descriptions shared by the plant and the firmware (as franka_description is by a robot's
controller and its simulator): the rigid link chain as a Pinocchio model plus each joint's drive data.
Neither participant's internals live here, only data and its loader.

Two sources:
- a built-in robot file (`arm_description/robots/NAME.toml`: modified DH, link
  inertials and drive data per joint, each number with its source there), or a
  user's file of the same format (`load_robot_file`);
- a user's URDF plus a joint-parameter TOML file with one `[joint.NAME]`
  table per movable URDF joint, some joints locked (`load_urdf_robot`).
docs/ROBOTS.md has every key.

Missing inertias or drive fields are errors that name the joint and field.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from . import surfaces as surf



ROBOTS_DIR = Path(__file__).with_name("robots")
LINK_COUNTS_BITS = 24  # the width of the sensor frame's LINK_COUNTS signal (the DBC; a test checks they agree)
MOTOR_COUNTS_BITS = 23  # and of its MOTOR_COUNTS signal, the rotor counter that wraps


class ConfigError(ValueError):
    """A bad scenario, robot or joint-parameter file (or value in it): names where, what, and what is allowed."""

    def __init__(self, path: Path | str | None, key: str, value, allowed: str) -> None:
        self.path, self.key, self.value, self.allowed = path, key, value, allowed
        where = f"{path}" if path else "configuration"
        if key:
            where += f": {key}"
        got = "" if value is None else f" = {value!r}"
        super().__init__(f"{where}{got}: expected {allowed}")

# Per-joint drive fields: (name, required?, default)
DRIVE_FIELDS = {
    "gear_ratio": (True, None),
    "rotor_inertia_kgm2": (True, None),
    "stiffness_Nm_rad": (True, None),
    "damping_Nms_rad": (True, None),
    "q_min_rad": (True, None),
    "q_max_rad": (True, None),
    "tau_max_Nm": (True, None),
    "friction_viscous_link_Nms_rad": (False, 0.0),
    "friction_coulomb_link_Nm": (False, 0.0),
    "friction_viscous_motor_Nms_rad": (False, 0.0),
    "friction_coulomb_motor_Nm": (False, 0.0),
    "motor_encoder_cpr": (False, 16384),
    "link_encoder_bits": (False, 20),
    "motor_kt_Nm_A": (False, 0.05),
    "current_max_A": (False, None),  # default: 1.25 x the current of tau_max
}


@dataclass(frozen=True)
class JointDrive:
    """Motor side of one elastic joint (link-side units: theta = rotor angle / N)."""

    name: str
    gear_ratio: float
    rotor_inertia_kgm2: float
    stiffness_Nm_rad: float
    damping_Nms_rad: float
    q_min_rad: float
    q_max_rad: float
    tau_max_Nm: float
    friction_viscous_link_Nms_rad: float = 0.0
    friction_coulomb_link_Nm: float = 0.0
    friction_viscous_motor_Nms_rad: float = 0.0
    friction_coulomb_motor_Nm: float = 0.0
    motor_encoder_cpr: int = 16384
    link_encoder_bits: int = 20
    motor_kt_Nm_A: float = 0.05
    current_max_A: float = 0.0

    @property
    def B_kgm2(self) -> float:
        """Reflected rotor inertia N^2 J_rotor."""
        return self.gear_ratio ** 2 * self.rotor_inertia_kgm2


@dataclass
class Robot:
    name: str
    model: pin.Model
    drives: list[JointDrive]
    link_frames: list[int] = field(default_factory=list)  # frame id of each moving link's joint frame
    description: str = ""
    # each moving link's collision primitives in its joint frame (arm_description.surfaces), and where from
    surfaces: list = field(default_factory=list)
    surface_source: str = ""

    @property
    def n(self) -> int:
        return self.model.nv

    def array(self, attr: str) -> np.ndarray:
        return np.array([getattr(d, attr) for d in self.drives], dtype=float)

    def with_mass_scale(self, factor: float) -> "Robot":
        """A copy whose link masses (and inertias) are scaled: the firmware's model-error case."""
        model = self.model.copy()
        for i in range(1, model.njoints):
            I = model.inertias[i]
            model.inertias[i] = pin.Inertia(I.mass * factor, I.lever.copy(), I.inertia * factor)
        return replace(self, name=self.name + f"*{factor:g}", model=model, drives=list(self.drives),
                       link_frames=list(self.link_frames))


def _known(table, allowed, where: str, path: Path) -> None:
    """Refuse a key the file format does not have, naming the nearest one it does (a typo would otherwise
    leave its value at the default: friction 0 for `friction_coulomb_link_N`)."""
    import difflib
    if not isinstance(table, dict):
        raise ConfigError(path, where, table, "a table")
    for key in table:
        if key not in allowed:
            near = difflib.get_close_matches(key, list(allowed), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(path, f"{where}.{key}" if where else key, table[key],
                              f"one of the keys {', '.join(sorted(allowed))}{hint}")


_ROBOT_KEYS = {"name", "description", "gravity_m_s2", "flange_m", "joint"}
_DH_KEYS = {"alpha_rad", "a_m", "d_m"}
_LINK_KEYS = {"mass_kg", "com_m", "inertia_kgm2"}


def _need(table: dict, key: str, where: str, path: Path):
    if key not in table:
        raise ConfigError(path, f"{where}.{key}", None, "a value is required")
    return table[key]


def _num(table: dict, key: str, where: str, path: Path, positive: bool = False, default=None) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(path, f"{where}.{key}", None, "a number is required")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(path, f"{where}.{key}", v, "a finite number")
    if positive and v <= 0:
        raise ConfigError(path, f"{where}.{key}", v, "a number > 0")
    return float(v)


def _drive(name: str, table: dict, where: str, path: Path) -> JointDrive:
    vals = {}
    for key, (required, default) in DRIVE_FIELDS.items():
        if key == "current_max_A" and key not in table:
            continue
        positive = key in ("gear_ratio", "rotor_inertia_kgm2", "stiffness_Nm_rad", "tau_max_Nm",
                           "motor_encoder_cpr", "link_encoder_bits", "motor_kt_Nm_A", "current_max_A")
        if required and key not in table:
            raise ConfigError(path, f"{where}.{key}", None, f"joint {name!r} needs {key}")
        v = _num(table, key, where, path, positive=positive, default=default)
        if key in ("friction_viscous_link_Nms_rad", "friction_coulomb_link_Nm", "friction_viscous_motor_Nms_rad",
                   "friction_coulomb_motor_Nm", "damping_Nms_rad") and v < 0:
            raise ConfigError(path, f"{where}.{key}", v, "a number >= 0")
        vals[key] = v
    if vals["q_min_rad"] >= vals["q_max_rad"]:
        raise ConfigError(path, f"{where}.q_max_rad", vals["q_max_rad"], f"a number > q_min_rad ({vals['q_min_rad']})")
    for key in ("motor_encoder_cpr", "link_encoder_bits"):
        vals[key] = int(vals[key])
    if not 8 <= vals["link_encoder_bits"] <= LINK_COUNTS_BITS:
        raise ConfigError(path, f"{where}.link_encoder_bits", vals["link_encoder_bits"],
                          f"8..{LINK_COUNTS_BITS} (the LINK_COUNTS signal has {LINK_COUNTS_BITS} bits)")
    # the firmware places the rotor's wrapping counter within half its modulo of the zero reference at start-up:
    # the joint's whole range must fit in that, or a legal start pose would be read a whole wrap off
    reach_rad = math.pi * (1 << MOTOR_COUNTS_BITS) / (vals["gear_ratio"] * vals["motor_encoder_cpr"])
    for key in ("q_min_rad", "q_max_rad"):
        if abs(vals[key]) >= reach_rad:
            raise ConfigError(path, f"{where}.{key}", vals[key], f"|q| < {reach_rad:.3g} rad: the rotor counter "
                              f"({MOTOR_COUNTS_BITS} bits, {vals['motor_encoder_cpr']} counts a turn, gear ratio "
                              f"{vals['gear_ratio']:g}) reaches that far from zero")
    if "current_max_A" not in vals:
        vals["current_max_A"] = 1.25 * vals["tau_max_Nm"] / (vals["gear_ratio"] * vals["motor_kt_Nm_A"])
    return JointDrive(name=name, **vals)


def _dh_placement(alpha: float, a: float, d: float) -> pin.SE3:
    """Craig's modified DH: RotX(alpha) TransX(a) then (RotZ(q)) TransZ(d); TransZ commutes with RotZ."""
    R = pin.utils.rotate("x", alpha)
    return pin.SE3(R, R @ np.array([a, 0.0, d]))


def _inertia(link: dict, where: str, path: Path) -> pin.Inertia:
    m = _num(link, "mass_kg", where, path, positive=True)
    com = link.get("com_m")
    I = link.get("inertia_kgm2")
    if not (isinstance(com, list) and len(com) == 3):
        raise ConfigError(path, f"{where}.com_m", com, "a list of 3 numbers (m)")
    if not (isinstance(I, list) and len(I) == 6):
        raise ConfigError(path, f"{where}.inertia_kgm2", I, "a list of 6 numbers [ixx, ixy, ixz, iyy, iyz, izz]")
    ixx, ixy, ixz, iyy, iyz, izz = map(float, I)
    M = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    if np.any(np.linalg.eigvalsh(M) <= 0):
        raise ConfigError(path, f"{where}.inertia_kgm2", I, "a positive-definite inertia about the CoM")
    return pin.Inertia(m, np.array(com, dtype=float), M)


def load_robot_file(path: Path) -> Robot:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ConfigError(path, "", None, f"a readable robot file ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "", None, f"valid TOML ({e})") from None
    _known(data, _ROBOT_KEYS, "", path)
    joints = data.get("joint")
    if not isinstance(joints, list) or not 1 <= len(joints) <= 7:
        raise ConfigError(path, "joint", joints, "1 to 7 [[joint]] tables")
    model = pin.Model()
    model.name = str(data.get("name", path.stem))
    g = data.get("gravity_m_s2", [0.0, 0.0, -9.81])
    model.gravity.linear = np.array(g, dtype=float)
    drives, frames, surfaces = [], [], []
    parent = 0
    for k, jt in enumerate(joints):
        where = f"joint[{k + 1}]"  # counted as the file counts its [[joint]] tables, from 1
        _known(jt, {"name", "dh", "link", "surface", *DRIVE_FIELDS}, where, path)
        name = str(jt.get("name", f"joint{k + 1}"))
        dh = _need(jt, "dh", where, path)
        _known(dh, _DH_KEYS, where + ".dh", path)
        place = _dh_placement(_num(dh, "alpha_rad", where + ".dh", path), _num(dh, "a_m", where + ".dh", path),
                              _num(dh, "d_m", where + ".dh", path))
        drive = _drive(name, jt, where, path)
        jid = model.addJoint(parent, pin.JointModelRZ(), place, name,
                             np.array([drive.tau_max_Nm]), np.array([10.0]),
                             np.array([drive.q_min_rad]), np.array([drive.q_max_rad]))
        link = _need(jt, "link", where, path)
        _known(link, _LINK_KEYS, where + ".link", path)
        inertia = _inertia(link, where + ".link", path)
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        frames.append(model.addFrame(pin.Frame(f"link{k + 1}", jid, 0, pin.SE3.Identity(), pin.FrameType.BODY)))
        drives.append(drive)
        surfaces.append(_surface(jt.get("surface"), where, path))
        parent = jid
    flange = float(data.get("flange_m", 0.0))
    model.addFrame(pin.Frame("flange", parent, 0, pin.SE3(np.eye(3), np.array([0, 0, flange])), pin.FrameType.OP_FRAME))
    if any(not prims for prims in surfaces):
        missing = [k for k, prims in enumerate(surfaces) if not prims]
        for k in missing:
            surfaces[k] = [surf.fallback_capsule(model, k + 1)]
        source = (f"the file's surface tables; a {surf.FALLBACK_RADIUS_M * 100:g} cm capsule along the link for "
                  f"joint(s) {', '.join(str(k + 1) for k in missing)}")
    else:
        source = "the file's surface tables"
    return Robot(model.name, model, drives, frames, str(data.get("description", "")), surfaces, source)


def _surface(table, where: str, path: Path) -> list:
    """A joint's `surface = [{ a_m = [x, y, z], b_m = [x, y, z], radius_m = r }, ...]`: capsules in the
    joint frame (m)."""
    if table is None:
        return []
    if not isinstance(table, list):
        raise ConfigError(path, f"{where}.surface", table, "a list of capsules { a_m, b_m, radius_m }")
    out = []
    for i, cap in enumerate(table):
        w = f"{where}.surface[{i + 1}]"
        _known(cap, {"a_m", "b_m", "radius_m"}, w, path)
        ends = []
        for key in ("a_m", "b_m"):
            v = _need(cap, key, w, path)
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v)):
                raise ConfigError(path, f"{w}.{key}", v, "a list of 3 numbers (m)")
            ends.append(v)
        out.append(surf.capsule(ends[0], ends[1], _num(cap, "radius_m", w, path, positive=True)))
    return out


def builtin_robots() -> list[str]:
    return sorted(p.stem for p in ROBOTS_DIR.glob("*.toml"))


def load_builtin(name: str) -> Robot:
    path = ROBOTS_DIR / f"{name}.toml"
    if not path.exists():
        raise ConfigError(None, "robot", name, f"one of {', '.join(builtin_robots())}, or a robot file path")
    return load_robot_file(path)


_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
_CONTINUOUS = {"JointModelRUBX", "JointModelRUBY", "JointModelRUBZ", "JointModelRevoluteUnboundedUnaligned"}


def _lock(model: pin.Model, lock, urdf_path: Path) -> pin.Model:
    """The model with the joints of `lock` fixed: a list of names (each at 0, or at the limit nearest 0) or a
    table name -> position (m or rad). A locked joint's link is welded to its parent (Pinocchio's
    buildReducedModel): its mass stays, its motion goes (grippers, fingers, a tool changer)."""
    import difflib
    if not lock:
        return model
    if isinstance(lock, (list, tuple)):
        lock = {str(name): None for name in lock}
    if not isinstance(lock, dict):
        raise ConfigError(urdf_path, "lock_joints", lock, "a list of joint names, or a table name = position")
    q = pin.neutral(model)
    ids = []
    for name, pos in lock.items():
        if not model.existJointName(name) or name == "universe":
            near = difflib.get_close_matches(name, list(model.names[1:]), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(urdf_path, f"lock_joints.{name}", None,
                              f"a joint of the URDF: {', '.join(model.names[1:])}{hint}")
        jid = model.getJointId(name)
        j = model.joints[jid]
        lo, hi = model.lowerPositionLimit[j.idx_q], model.upperPositionLimit[j.idx_q]
        if j.nq != 1:
            raise ConfigError(urdf_path, f"lock_joints.{name}", pos, "a 1-DoF joint (this one has "
                              f"{j.nq} position coordinates)")
        if pos is None:
            pos = min(max(0.0, lo), hi) if lo <= hi else 0.0
        elif not isinstance(pos, (int, float)) or isinstance(pos, bool) or not math.isfinite(pos):
            raise ConfigError(urdf_path, f"lock_joints.{name}", pos, "a position (m or rad)")
        elif lo <= hi and not lo <= pos <= hi:
            raise ConfigError(urdf_path, f"lock_joints.{name}", pos, f"a position within the joint's limits "
                              f"[{lo:g}, {hi:g}]")
        q[j.idx_q] = float(pos)
        ids.append(jid)
    return pin.buildReducedModel(model, ids, q)


def _check_joints(model: pin.Model, urdf_path: Path) -> None:
    """Every movable joint a revolute 1-DoF one (the elastic joint this simulator models), 1 to 7 of them;
    each refusal names the joint, its type and what to do."""
    for jid in range(1, model.njoints):
        name, kind = model.names[jid], model.joints[jid].shortname()
        if kind in _PRISMATIC:
            raise ConfigError(urdf_path, f"joint {name}", "prismatic",
                              f"a revolute joint: the plant models elastic revolute joints; a gripper's or a "
                              f"finger's slide can be fixed with lock_joints = [\"{name}\"] in the scenario")
        if kind in _CONTINUOUS:
            raise ConfigError(urdf_path, f"joint {name}", "continuous",
                              "a revolute joint with <limit lower=... upper=...>: Pinocchio gives a continuous joint "
                              "two position coordinates (cos, sin), which the compiled kernels do not take; a range "
                              "of more than one turn is fine (the firmware counts the link encoder's turns)")
        if kind not in _REVOLUTE:
            raise ConfigError(urdf_path, f"joint {name}", kind, "a revolute 1-DoF joint (or lock_joints for it)")
    if not 1 <= model.nv <= 7:
        raise ConfigError(urdf_path, "", model.nv, f"1 to 7 movable joints (this URDF has {model.nv}: "
                          f"{', '.join(model.names[1:])}; lock_joints fixes the ones that are not arm joints)")


def load_urdf_robot(urdf_path: Path, params_path: Path, lock=None) -> Robot:
    """A user's URDF (revolute joints, with inertias) plus a joint-parameter TOML file; lock: the
    scenario's lock_joints (see _lock)."""
    urdf_path, params_path = Path(urdf_path), Path(params_path)
    if not urdf_path.exists():
        raise ConfigError(urdf_path, "", None, "an existing URDF file")
    try:
        model = pin.buildModelFromUrdf(str(urdf_path))
    except Exception as e:  # pinocchio raises plain ValueError/RuntimeError with the parser's text
        raise ConfigError(urdf_path, "", None, f"a URDF Pinocchio can parse ({e})") from None
    try:
        params = tomllib.loads(params_path.read_text())
    except OSError as e:
        raise ConfigError(params_path, "", None, f"a readable joint-parameter file ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(params_path, "", None, f"valid TOML ({e})") from None
    model = _lock(model, lock, urdf_path)
    _check_joints(model, urdf_path)
    _known(params, {"joint"}, "", params_path)
    jtables = params.get("joint", {})
    _known(jtables, set(model.names[1:]), "joint", params_path)  # a table for a joint the URDF lacks
    drives, frames = [], []
    for jid in range(1, model.njoints):
        name = model.names[jid]
        I = model.inertias[jid]
        if I.mass <= 0 or np.any(np.linalg.eigvalsh(I.inertia) <= 0):
            raise ConfigError(urdf_path, f"joint {name}", I.mass,
                              f"the link moved by joint {name!r} needs an <inertial> with mass > 0 and a positive inertia")
        if name not in jtables:
            raise ConfigError(params_path, f"joint.{name}", None,
                              f"a [joint.{name}] table (joints in the URDF: {', '.join(model.names[1:])})")
        _known(jtables[name], set(DRIVE_FIELDS), f"joint.{name}", params_path)
        table = dict(jtables[name])
        table.setdefault("q_min_rad", float(model.lowerPositionLimit[jid - 1]))
        table.setdefault("q_max_rad", float(model.upperPositionLimit[jid - 1]))
        table.setdefault("tau_max_Nm", float(model.effortLimit[jid - 1]))
        drives.append(_drive(name, table, f"joint.{name}", params_path))
        frames.append(model.addFrame(pin.Frame(f"link{jid}", jid, 0, pin.SE3.Identity(), pin.FrameType.BODY)))
    model.addFrame(pin.Frame("flange", model.njoints - 1, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    surfaces, source = surf.from_urdf(urdf_path, model)
    return Robot(urdf_path.stem, model, drives, frames, f"URDF {urdf_path.name}", surfaces, source)


def override_drives(robot: Robot, changes: dict[str, float]) -> Robot:
    """Copy with the same drive field changed on every joint (e.g. damping 0 for energy tests)."""
    return replace(robot, drives=[replace(d, **changes) for d in robot.drives])
