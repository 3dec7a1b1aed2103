"""Scenario files (TOML): robot, initial state, obstacles, loads, sensors, host commands, duration, seed.

Every value is checked here, once; a bad file gets a `ConfigError` naming the
file, the key, the bad value and what is allowed. See hil_sim/scenarios/*.toml
for commented examples.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from joint_firmware import params as fw_params
from joint_firmware import protocol
from joint_firmware.protocol import Strategy

from .canbus import NodeConfig
from .contacts import BodyRegionContact, ForceProfile, LinkPoint, SphereContact, WallContact
from .electronics import SensorSettings
from .errors import ConfigError
from .faults import BUS_KINDS, JOINT_KINDS, KINDS as FAULT_KINDS, FaultSpec
from .iso15066 import REGIONS
from arm_description import Robot, builtin_robots, load_builtin, load_robot_file, load_urdf_robot, surfaces

SCENARIOS_DIR = Path(__file__).with_name("scenarios")
COMMANDS = ("enable", "disable", "stop", "move", "strategy", "ack", "reset", "param", "heartbeat")
TOP_KEYS = {"name", "description", "robot", "urdf", "joint_params", "lock_joints", "duration_s", "seed", "dt_s", "substeps",
            "command_frames", "initial", "sensors", "firmware", "firmware_model", "obstacle", "force", "command",
            "telemetry", "bus", "fault", "host", "workload"}
NODE_KEYS = {"sample_to_send_us", "receive_to_act_us", "compute_us", "tx_queue_frames", "auto_recovery"}


@dataclass
class BusSettings:
    """The [bus] table: which bus model, its bit rates, and each node's latencies."""

    model: str = "ideal"  # or "timed"
    bitrate: int = 1_000_000
    data_bitrate: int = 5_000_000  # CAN FD data phase (frames with bit-rate switch)
    default: NodeConfig = field(default_factory=NodeConfig)
    nodes: dict[str, NodeConfig] = field(default_factory=dict)
    stats_period_ms: float = 10.0

    def node(self, name: str) -> NodeConfig:
        return self.nodes.get(name, self.default)


@dataclass
class HostCommand:
    t_s: float
    cmd: str
    q_rad: list[float] | None = None
    duration_s: float = 0.0
    strategy: int | None = None
    param: str | None = None
    value: float | None = None
    entry: int = 0  # its place among the file's [[command]] tables, from 1 (they run sorted by t_s)


@dataclass
class Scenario:
    name: str
    path: Path | None
    robot: Robot
    description: str = ""
    duration_s: float = 2.0
    seed: int = 0
    dt_s: float = 0.001
    substeps: int = 2
    command_frames: str = "classic"  # or "fd"
    q0_rad: np.ndarray | None = None
    sensors: SensorSettings = field(default_factory=SensorSettings)
    firmware_params: dict[str, float] = field(default_factory=dict)
    firmware_mass_scale: float = 1.0
    obstacles: list = field(default_factory=list)
    forces: list[ForceProfile] = field(default_factory=list)
    commands: list[HostCommand] = field(default_factory=list)
    overrides: dict[str, str] = field(default_factory=dict)  # the --set values applied, for the record
    bus: BusSettings = field(default_factory=BusSettings)
    faults: list[FaultSpec] = field(default_factory=list)
    host_heartbeat_period_s: float = 0.0


class _Reader:
    """Typed access to one TOML table with errors that name file and key."""

    def __init__(self, path, table: dict, prefix: str = ""):
        self.path, self.t, self.prefix = path, table, prefix

    def key(self, k: str) -> str:
        return f"{self.prefix}{k}"

    def has(self, k: str) -> bool:
        return k in self.t

    def unknown(self, allowed: set[str]) -> None:
        for k in self.t:
            if k not in allowed:
                raise ConfigError(self.path, self.key(k), self.t[k], f"one of the keys {', '.join(sorted(allowed))}")

    def num(self, k: str, default=None, lo=-math.inf, hi=math.inf, lo_open=False) -> float:
        if k not in self.t:
            if default is None:
                raise ConfigError(self.path, self.key(k), None, "a number (this key is required)")
            return default
        v = self.t[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(self.path, self.key(k), v, "a finite number")
        if v < lo or v > hi or (lo_open and v <= lo):
            rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
            raise ConfigError(self.path, self.key(k), v, f"a number in {rng}")
        return float(v)

    def integer(self, k: str, default=None, lo=-(2 ** 63), hi=2 ** 63) -> int:
        v = self.t.get(k, default)
        if v is None:
            raise ConfigError(self.path, self.key(k), None, "an integer (this key is required)")
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(self.path, self.key(k), v, f"an integer in [{lo}, {hi}]")
        return v

    def string(self, k: str, default=None, choices=None) -> str:
        v = self.t.get(k, default)
        if v is None:
            raise ConfigError(self.path, self.key(k), None, "a string (this key is required)")
        if not isinstance(v, str) or (choices is not None and v not in choices):
            allowed = f"one of {', '.join(map(repr, choices))}" if choices else "a string"
            raise ConfigError(self.path, self.key(k), v, allowed)
        return v

    def vector(self, k: str, length: int, default=None) -> np.ndarray:
        v = self.t.get(k, default)
        if v is None:
            raise ConfigError(self.path, self.key(k), None, f"a list of {length} numbers (this key is required)")
        if (not isinstance(v, list) or len(v) != length
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            raise ConfigError(self.path, self.key(k), v, f"a list of {length} finite numbers")
        return np.array(v, dtype=float)

    def boolean(self, k: str, default: bool) -> bool:
        v = self.t.get(k, default)
        if not isinstance(v, bool):
            raise ConfigError(self.path, self.key(k), v, "true or false")
        return v

    def table(self, k: str) -> dict:
        v = self.t.get(k, {})
        if not isinstance(v, dict):
            raise ConfigError(self.path, self.key(k), v, "a table")
        return v

    def tables(self, k: str) -> list[dict]:
        v = self.t.get(k, [])
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise ConfigError(self.path, self.key(k), v, f"an array of tables ([[{k}]])")
        return v


def _angles(r: _Reader, n: int, base: str, required: bool = False) -> np.ndarray | None:
    if r.has(f"{base}_rad") and r.has(f"{base}_deg"):
        raise ConfigError(r.path, r.key(f"{base}_deg"), r.t[f"{base}_deg"], f"either {base}_rad or {base}_deg, not both")
    if r.has(f"{base}_rad"):
        return r.vector(f"{base}_rad", n)
    if r.has(f"{base}_deg"):
        return np.deg2rad(r.vector(f"{base}_deg", n))
    if required:
        raise ConfigError(r.path, r.key(f"{base}_deg"), None, f"{base}_deg or {base}_rad (a list of {n} angles)")
    return None


def _package_path(uri: str, path: Path | None, key: str) -> Path:
    """package://PKG/rest as ROS resolves it: PKG in a cmeel prefix on sys.path (pip's example-robot-data,
    pin), on ROS_PACKAGE_PATH, or in an AMENT_PREFIX_PATH prefix's share/."""
    import os
    import sys
    pkg, _, rest = uri[len("package://"):].partition("/")
    roots = [Path(p) / "cmeel.prefix" / "share" for p in sys.path if p]
    roots += [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
    roots += [Path(p) / "share" for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for root in roots:
        if (root / pkg).is_dir():
            return root / pkg / rest
    raise ConfigError(path, key, uri, f"a package:// path to an installed package (no {pkg!r} in a cmeel prefix on "
                      "sys.path, on ROS_PACKAGE_PATH or under AMENT_PREFIX_PATH; for example-robot-data: "
                      "pip install example-robot-data)")


def _robot(r: _Reader, path: Path | None) -> Robot:
    base = path.parent if path else Path.cwd()
    if r.has("urdf"):
        if r.has("robot"):
            raise ConfigError(path, "robot", r.t["robot"], "either robot (a built-in arm or a robot .toml file) or "
                              "urdf with joint_params, not both")
        given = r.string("urdf")
        urdf = _package_path(given, path, "urdf") if given.startswith("package://") else base / given
        if not r.has("joint_params"):
            raise ConfigError(path, "joint_params", None, "a joint-parameter TOML file to go with the URDF")
        return load_urdf_robot(urdf, base / r.string("joint_params"), r.t.get("lock_joints"))
    for key in ("joint_params", "lock_joints"):
        if r.has(key):
            raise ConfigError(path, key, r.t[key], "no such key without urdf (it belongs to a URDF robot)")
    name = r.string("robot", "lwr7")
    if name in builtin_robots():
        return load_builtin(name)
    candidate = base / name
    if candidate.suffix == ".toml" and candidate.exists():
        return load_robot_file(candidate)
    hint = " (a URDF goes in the urdf key, with joint_params)" if name.endswith(".urdf") else ""
    raise ConfigError(path, "robot", name, f"one of {', '.join(builtin_robots())}, or the path of a robot .toml "
                      f"file{hint}")


def _link_point(r: _Reader, robot: Robot, obstacle: bool) -> LinkPoint:
    """A point on a link: `link = k` (the moving link k, an offset in its joint's frame) or `frame = "NAME"`
    (any frame of the model, a fixed link's included: a hand, a flange, a tool; the offset in that frame),
    kept as the link that carries it and the offset in that link's joint frame."""
    offset = r.vector("offset_m", 3, [0.0, 0.0, 0.0])
    if r.has("frame"):
        if r.has("link"):
            raise ConfigError(r.path, r.key("frame"), r.t["frame"], "either link or frame, not both")
        import difflib
        model, name = robot.model, r.string("frame")
        names = [f.name for f in model.frames if f.name != "universe"]
        if name not in names:
            near = difflib.get_close_matches(name, names, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(r.path, r.key("frame"), name, f"a frame of the robot: {', '.join(names)}{hint}")
        fr = model.frames[model.getFrameId(name)]
        if fr.parentJoint == 0:
            raise ConfigError(r.path, r.key("frame"), name, "a frame on a moving link (this one is fixed to the base)")
        link, offset = int(fr.parentJoint), fr.placement.act(np.asarray(offset, float))
    else:
        link = r.integer("link", lo=1, hi=robot.n)
    # on_surface: the given point says where on the link; the contact is the surface point nearest to it
    if _on_surface(r, robot, link, obstacle):
        offset = surfaces.project(robot.surfaces[link - 1], offset)
    return LinkPoint(link=link, offset_m=np.asarray(offset, float))


def _on_surface(r: _Reader, robot: Robot, link: int, obstacle: bool) -> bool:
    """The `on_surface` key of an obstacle or a force. An obstacle's default is true where the link's
    surface is the robot's own geometry: a body meets the arm on its surface, and the firmware identifies
    contacts on those surfaces. It is false on a link whose surface has a stand-in capsule (a URDF link with
    a mesh among its collision elements, or none: projecting there would move the contact onto a guess) and
    for a scripted force, which acts where it is given (a tool's point, a handle)."""
    prims = robot.surfaces[link - 1] if robot.surfaces else []
    if not r.has("on_surface"):
        return obstacle and bool(prims) and not any(p.guessed for p in prims)
    v = r.t["on_surface"]
    if not isinstance(v, bool):
        raise ConfigError(r.path, r.key("on_surface"), v, "true or false")
    return v and bool(prims)


def _place(robot: Robot, point: LinkPoint, q_rad: np.ndarray) -> np.ndarray:
    """World position of a link point at configuration q (for `place_at_q_*`)."""
    model = robot.model
    data = model.createData()
    pin.forwardKinematics(model, data, q_rad)
    oMi = data.oMi[point.link]
    return oMi.act(np.asarray(point.offset_m, float))


def _travel(robot: Robot, point: LinkPoint, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """The link point's direction of travel at q1 along the joint-space line from q0 (the path a
    point-to-point move follows): J_point(q1) (q1 - q0)."""
    model = robot.model
    data = model.createData()
    J = pin.computeJointJacobian(model, data, q1, point.link)  # the joint frame's, in that frame
    pin.forwardKinematics(model, data, q1)
    R = data.oMi[point.link].rotation
    v = J[:3] + np.cross(J[3:].T, np.asarray(point.offset_m, float)).T  # the point's, in the joint frame
    return R @ (v @ (np.asarray(q1, float) - np.asarray(q0, float)))


def _check_outside(path, k: int, obs, robot: Robot, q0: np.ndarray) -> None:
    """An obstacle the arm's point starts inside of (more than 1 mm) is refused: the run would begin with
    the whole penetration as a contact force (thousands of newtons) instead of an impact."""
    p = _place(robot, obs.point, q0)
    if isinstance(obs, SphereContact):
        depth = obs.radius_m - float(np.linalg.norm(p - obs.center_m))
    else:
        depth = -obs.gap_m(p)
    if depth > 1e-3:
        raise ConfigError(path, f"obstacle[{k + 1}]", obs.name,
                          f"an obstacle the arm starts outside of: link {obs.point.link}'s point is {depth * 1e3:.0f} "
                          f"mm inside it at the initial pose (a body placed with place_at_q_deg faces the arm's "
                          f"approach with normal = \"against_travel\")")


def _obstacle(r: _Reader, robot: Robot, k: int, q0: np.ndarray):
    n = robot.n
    kind = r.string("kind", choices=("body_region", "wall", "sphere"))
    name = r.string("name", f"obstacle{k + 1}")
    point = _link_point(r, robot, obstacle=True)
    common = {"name", "kind", "link", "frame", "offset_m", "on_surface", "place_at_q_deg", "place_at_q_rad", "gap_m"}
    at_q = _angles(r, n, "place_at_q")
    gap = r.num("gap_m", 0.0, lo=-0.05, hi=1.0)

    def normal_of(point) -> np.ndarray:
        if r.t.get("normal") == "against_travel":  # facing the point as the first move brings it there
            if at_q is None:
                raise ConfigError(r.path, r.key("normal"), "against_travel", "a vector, or 'against_travel' with "
                                                                             "place_at_q_deg (the point's travel there)")
            v = _travel(robot, point, q0, at_q)
            if np.linalg.norm(v) < 1e-9:
                raise ConfigError(r.path, r.key("normal"), "against_travel", "a vector: the point does not travel "
                                                                             "between the initial pose and place_at_q")
            return -v / np.linalg.norm(v)
        normal = r.vector("normal", 3)
        if np.linalg.norm(normal) < 1e-9:
            raise ConfigError(r.path, r.key("normal"), r.t["normal"], "a non-zero vector")
        return normal

    def surface(normal):
        if at_q is not None:
            if r.has("surface_m"):
                raise ConfigError(r.path, r.key("surface_m"), r.t["surface_m"], "either surface_m or place_at_q_*, not both")
            return _place(robot, point, at_q) - gap * normal / np.linalg.norm(normal)
        return r.vector("surface_m", 3)

    def touch() -> np.ndarray:
        """The obstacle's normal ('against_travel': against the travel of the point as given, projected on
        the surface); one placed at place_at_q on the surface meets the link where the link's surface faces
        it (surfaces.support), near that point: the body's surface tangent to the link's there."""
        nonlocal point
        normal = normal_of(point)
        if at_q is None or not _on_surface(r, robot, point.link, obstacle=True):
            return normal
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, at_q)
        u = data.oMi[point.link].rotation.T @ (-np.asarray(normal, float) / np.linalg.norm(normal))
        offset = surfaces.support(robot.surfaces[point.link - 1], point.offset_m, u)
        point = LinkPoint(link=point.link, offset_m=np.asarray(offset, float))
        return normal

    if kind == "body_region":
        r.unknown(common | {"region", "mode", "surface_m", "normal", "damping_ratio", "return_stiffness_N_m",
                            "robot_mass_kg"})
        region = r.string("region", choices=tuple(REGIONS))
        normal = touch()
        return BodyRegionContact(
            name=name, point=point, region=REGIONS[region], surface_m=surface(normal), normal=normal,
            mode=r.string("mode", "transient", choices=("transient", "clamping")),
            damping_ratio=r.num("damping_ratio", 0.2, lo=0.0, hi=2.0),
            return_stiffness_N_m=r.num("return_stiffness_N_m", 200.0, lo=0.0, hi=1e5),
            robot_mass_kg=r.num("robot_mass_kg", 2.0, lo=0.0, hi=1000.0, lo_open=True))
    if kind == "wall":
        r.unknown(common | {"surface_m", "normal", "stiffness_N_m", "damping_Ns_m"})
        normal = touch()
        return WallContact(name=name, point=point, surface_m=surface(normal), normal=normal,
                           stiffness_N_m=r.num("stiffness_N_m", 1e5, lo=0.0, hi=1e8, lo_open=True),
                           damping_Ns_m=r.num("damping_Ns_m", 200.0, lo=0.0, hi=1e6))
    r.unknown(common | {"center_m", "radius_m", "stiffness_N_m", "damping_Ns_m"})
    return SphereContact(name=name, point=point, center_m=r.vector("center_m", 3),
                         radius_m=r.num("radius_m", lo=0.0, hi=10.0, lo_open=True),
                         stiffness_N_m=r.num("stiffness_N_m", 1e5, lo=0.0, hi=1e8, lo_open=True),
                         damping_Ns_m=r.num("damping_Ns_m", 200.0, lo=0.0, hi=1e6))


def _force(r: _Reader, robot: Robot, k: int) -> ForceProfile:
    n = robot.n
    r.unknown({"name", "shape", "start_s", "amplitude", "duration_s", "joint", "link", "frame", "offset_m",
               "on_surface", "direction"})
    shape = r.string("shape", choices=("step", "ramp", "pulse"))
    fp = ForceProfile(name=r.string("name", f"force{k + 1}"), shape=shape, start_s=r.num("start_s", lo=0.0),
                      amplitude=r.num("amplitude"), duration_s=r.num("duration_s", 0.0, lo=0.0))
    if shape == "pulse" and fp.duration_s <= 0:
        raise ConfigError(r.path, r.key("duration_s"), r.t.get("duration_s"), "a duration > 0 for a pulse")
    if r.has("joint") == (r.has("link") or r.has("frame")):
        raise ConfigError(r.path, r.key("joint"), r.t.get("joint"),
                          "exactly one of joint (a torque) or link or frame (a force)")
    if r.has("joint"):
        fp.joint = r.integer("joint", lo=1, hi=n)
    else:
        fp.point = _link_point(r, robot, obstacle=False)
        d = r.vector("direction", 3, [0.0, 0.0, -1.0])
        if np.linalg.norm(d) < 1e-9:
            raise ConfigError(r.path, r.key("direction"), r.t["direction"], "a non-zero vector")
        fp.direction = d / np.linalg.norm(d)
    return fp


def _command(r: _Reader, robot: Robot) -> HostCommand:
    n = robot.n
    cmd = r.string("cmd", choices=COMMANDS)
    hc = HostCommand(t_s=r.num("t_s", lo=0.0), cmd=cmd)
    if cmd == "move":
        r.unknown({"t_s", "cmd", "q_deg", "q_rad", "duration_s"})
        q = _angles(r, n, "q", required=True)
        lo, hi = robot.array("q_min_rad"), robot.array("q_max_rad")
        for j in range(n):
            if not lo[j] <= q[j] <= hi[j]:
                raise ConfigError(r.path, r.key("q_deg" if r.has("q_deg") else "q_rad"), r.t.get("q_deg", r.t.get("q_rad")),
                                  f"joint {j + 1} within [{math.degrees(lo[j]):.2f}, {math.degrees(hi[j]):.2f}] deg")
        hc.q_rad = [float(x) for x in q]
        hc.duration_s = r.num("duration_s", 0.0, lo=0.0, hi=600.0)
    elif cmd == "strategy":
        r.unknown({"t_s", "cmd", "name"})
        name = r.string("name", choices=tuple(s.name.lower() for s in Strategy))
        hc.strategy = int(Strategy[name.upper()])
    elif cmd == "param":
        r.unknown({"t_s", "cmd", "name", "value"})
        pname = r.string("name")
        if pname not in fw_params.BY_NAME:
            raise ConfigError(r.path, r.key("name"), pname, "a firmware parameter name (see docs/PARAMETERS.md)")
        hc.param = pname
        hc.value = r.num("value")
    else:
        r.unknown({"t_s", "cmd"})
    return hc


def _node_config(r: _Reader, base: NodeConfig) -> NodeConfig:
    def us(key: str, inherited_s: float) -> float:
        return r.num(key, lo=0.0, hi=1e5) * 1e-6 if r.has(key) else inherited_s

    return NodeConfig(
        sample_to_send_s=us("sample_to_send_us", base.sample_to_send_s),
        receive_to_act_s=us("receive_to_act_us", base.receive_to_act_s),
        compute_s=us("compute_us", base.compute_s),
        tx_queue_frames=r.integer("tx_queue_frames", base.tx_queue_frames, lo=1, hi=1024),
        auto_recovery=r.boolean("auto_recovery", base.auto_recovery))


def _node_names(n: int) -> tuple[str, ...]:
    return ("controller", "host") + tuple(f"joint{j}" for j in range(1, n + 1))


def _bus(r: _Reader, n: int) -> BusSettings:
    r.unknown({"model", "bitrate", "data_bitrate", "stats_period_ms", "nodes"} | NODE_KEYS)
    b = BusSettings(model=r.string("model", "ideal", choices=("ideal", "timed")),
                    bitrate=r.integer("bitrate", 1_000_000, lo=10_000, hi=1_000_000),
                    stats_period_ms=r.num("stats_period_ms", 10.0, lo=1.0, hi=10000.0))
    b.data_bitrate = r.integer("data_bitrate", max(5_000_000, b.bitrate), lo=b.bitrate, hi=12_000_000)
    b.default = _node_config(r, NodeConfig())
    nodes = r.table("nodes")
    for name, t in nodes.items():
        if name not in _node_names(n):
            raise ConfigError(r.path, r.key(f"nodes.{name}"), t, f"a node name: {', '.join(_node_names(n))}")
        if not isinstance(t, dict):
            raise ConfigError(r.path, r.key(f"nodes.{name}"), t, "a table of node settings")
        nr = _Reader(r.path, t, r.key(f"nodes.{name}."))
        nr.unknown(NODE_KEYS)
        b.nodes[name] = _node_config(nr, b.default)
    return b


def _frame_ids(r: _Reader) -> frozenset[int] | None:
    if r.has("frame") and r.has("id"):
        raise ConfigError(r.path, r.key("id"), r.t["id"], "either frame (names) or id (numbers), not both")
    if r.has("frame"):
        v = r.t["frame"]
        names = [v] if isinstance(v, str) else v
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            raise ConfigError(r.path, r.key("frame"), v, "a frame name of the DBC or a list of them")
        out = set()
        for name in names:
            if name not in protocol.CODECS:
                raise ConfigError(r.path, r.key("frame"), name, f"a frame of the DBC: {', '.join(protocol.CODECS)}")
            out.add(protocol.CODECS[name].frame_id)
        return frozenset(out)
    if r.has("id"):
        v = r.t["id"]
        ids = [v] if isinstance(v, int) and not isinstance(v, bool) else v
        if (not isinstance(ids, list) or not ids
                or not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 0x7FF for x in ids)):
            raise ConfigError(r.path, r.key("id"), v, "an 11-bit frame ID (0x000..0x7FF) or a list of them")
        return frozenset(ids)
    return None


def _fault(r: _Reader, sc: "Scenario", k: int) -> FaultSpec:
    n = sc.robot.n
    kind = r.string("kind", choices=FAULT_KINDS)
    common = {"kind", "t_s", "duration_s", "seed"}
    f = FaultSpec(kind=kind, t_s=r.num("t_s", lo=0.0), duration_s=r.num("duration_s", math.inf, lo=0.0, lo_open=True),
                  seed=r.integer("seed", sc.seed + 1 + k, lo=0, hi=2 ** 32 - 1))
    if kind in BUS_KINDS and sc.bus.model != "timed":
        raise ConfigError(r.path, r.key("kind"), kind, 'a joint or host fault, or [bus] model = "timed" (bus faults '
                          'need the bus timing model)')
    if kind in ("frame_drop", "frame_delay", "crc_error", "payload_corrupt"):
        extra = {"frame", "id", "probability"} | ({"delay_us"} if kind == "frame_delay" else set())
        r.unknown(common | extra)
        f.ids = _frame_ids(r)
        f.probability = r.num("probability", 1.0, lo=0.0, hi=1.0)
        if kind == "frame_delay":
            f.delay_s = r.num("delay_us", lo=0.0, hi=1e6, lo_open=True) * 1e-6
    elif kind == "babbling_node":
        r.unknown(common | {"id", "node"})
        f.babble_id = r.integer("id", 0x000, lo=0, hi=0x7FF)
        f.node = r.string("node", "babbler")
        if f.node in _node_names(n):
            raise ConfigError(r.path, r.key("node"), f.node, f"a new node name (not one of {', '.join(_node_names(n))})")
    elif kind == "bus_off":
        r.unknown(common | {"node"})
        f.node = r.string("node", choices=_node_names(n))
    elif kind in JOINT_KINDS:
        extra = {"joint"} | ({"counts"} if kind == "encoder_glitch" else set()) | (
            {"encoder"} if kind == "encoder_stuck" else set())
        r.unknown(common | extra)
        f.joint = r.integer("joint", lo=1, hi=n)
        if kind == "encoder_glitch":
            f.counts = r.integer("counts", 2000, lo=1, hi=2 ** 20)
        if kind == "encoder_stuck":
            f.encoder = r.string("encoder", "link", choices=("motor", "link"))
    else:  # heartbeat_stop
        r.unknown(common)
        if sc.host_heartbeat_period_s <= 0:
            raise ConfigError(r.path, r.key("kind"), kind, "a [host] heartbeat_period_ms > 0 for the heartbeat to stop")
    return f


ARRAYS_OF_TABLES = ("obstacle", "force", "command", "fault")


def parse(text: str, path: Path | None = None, overrides: dict[str, str] | None = None) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "", None, f"valid TOML ({e})") from None
    overrides = dict(overrides or {})
    in_file = {}  # --set keys put into the document: the file's name for each -> (--set key, value)
    for key in [k for k in overrides if not _set_on_scenario(k)]:
        in_file[_set_in_document(data, key, overrides[key])] = (key, overrides[key])
    try:
        sc = _build(data, path, {k: v for k, v in overrides.items() if _set_on_scenario(k)})
    except ConfigError as e:  # a value from --set is refused as the file's would be, under its --set name
        hit = in_file.get(e.key)
        if hit is None:
            raise
        raise ConfigError("--set", hit[0], hit[1], e.allowed) from None
    if overrides:
        sc.overrides = overrides
    return sc


def _set_on_scenario(key: str) -> bool:
    """The --set keys apply_overrides sets on the parsed scenario (their own checks and messages); every
    other key is a path into the scenario file's document, checked by the parser as the file is."""
    return (key in SET_BOUNDS or key in fw_params.BY_NAME or key in _SCENARIO_SET
            or (key.startswith("sensors.") and key[8:] in _SENSOR_FIELDS))


def _set_value(raw: str):
    """A --set value as TOML reads one (number, boolean, array, quoted string); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _set_in_document(doc: dict, key: str, raw: str) -> str:
    """--set KEY=VALUE into the TOML document: KEY is a dotted path through its tables, an array of tables'
    entries counted from 1 as the file counts them (obstacle.1.region). Returns the key as the parser's
    errors name it (obstacle[1].region)."""
    parts = key.split(".")
    if any(not p for p in parts):
        raise ConfigError("--set", key, raw, "a dotted key such as obstacle.1.region or command.2.q_deg")
    node, shown, i = doc, [], 0
    while i < len(parts) - 1:
        name = parts[i]
        child = node.get(name)
        if _tables(child) or (child is None and not shown and name in ARRAYS_OF_TABLES):
            count = len(child or [])
            idx = parts[i + 1]
            if count == 0:
                raise ConfigError("--set", key, raw, f"an entry the file has: it has no [[{name}]]")
            if not idx.isdigit() or not 1 <= int(idx) <= count or i + 2 >= len(parts):
                raise ConfigError("--set", key, raw, f"{name}.N.KEY with N from 1 to {count} "
                                                     f"(the file's [[{name}]] entries, counted from 1)")
            node = child[int(idx) - 1]
            shown.append(f"{name}[{idx}]")
            i += 2
            continue
        if child is None:
            child = node[name] = {}  # a table the file leaves out: its defaults, and this key
        elif not isinstance(child, dict):
            raise ConfigError("--set", key, raw, f"a key inside a table ({'.'.join(parts[:i + 1])} is a value)")
        node = child
        shown.append(name)
        i += 1
    leaf = parts[i]
    if isinstance(node.get(leaf), dict) or _tables(node.get(leaf)):
        raise ConfigError("--set", key, raw, f"a value, not the table {key}: name a key inside it")
    node[leaf] = _set_value(raw)
    return ".".join(shown + [leaf])


def _tables(v) -> bool:
    """An array of tables ([[obstacle]]), not an array of values (q_deg = [...])."""
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _build(data: dict, path: Path | None, overrides: dict[str, str]) -> Scenario:
    r = _Reader(path, data)
    r.unknown(TOP_KEYS)
    robot = _robot(r, path)
    n = robot.n
    sc = Scenario(name=r.string("name", path.stem if path else "scenario"), path=path, robot=robot,
                  description=r.string("description", ""),
                  duration_s=r.num("duration_s", 2.0, lo=0.0, hi=3600.0, lo_open=True),
                  seed=r.integer("seed", 0, lo=0, hi=2 ** 32 - 1),
                  dt_s=r.num("dt_s", 0.001, lo=1e-4, hi=0.01),
                  substeps=r.integer("substeps", 2, lo=1, hi=64),
                  command_frames=r.string("command_frames", "classic", choices=("classic", "fd")))
    ini = _Reader(path, r.table("initial"), "initial.")
    ini.unknown({"q_deg", "q_rad"})
    q0 = _angles(ini, n, "q")
    sc.q0_rad = q0 if q0 is not None else np.clip(np.zeros(n), robot.array("q_min_rad"), robot.array("q_max_rad"))
    sen = _Reader(path, r.table("sensors"), "sensors.")
    fields = {f.name: f for f in dataclasses.fields(SensorSettings)}
    sen.unknown(set(fields))
    kw = {}
    for k, f in fields.items():
        if not sen.has(k):
            continue
        kind, lo, hi = _sensor_bounds(f)
        if kind is bool:
            kw[k] = sen.boolean(k, f.default)
        elif kind is int:
            kw[k] = sen.integer(k, lo=lo, hi=hi)
        else:
            kw[k] = sen.num(k, lo=lo, hi=hi)
    sc.sensors = SensorSettings(**kw)
    fw = _Reader(path, r.table("firmware"), "firmware.")
    for k, v in fw.t.items():
        p = fw_params.BY_NAME.get(k)
        if p is None:
            raise ConfigError(path, fw.key(k), v, "a firmware parameter name (see docs/PARAMETERS.md)")
        if p.choices and isinstance(v, str):  # an enum parameter by name: pfl_region = "face"
            if v.strip().upper() not in p.choices:
                raise ConfigError(path, fw.key(k), v, f"one of {', '.join(c.lower() for c in p.choices)}")
            sc.firmware_params[k] = float(p.choices.index(v.strip().upper()))
            continue
        val = fw.num(k)
        reason = p.check(val)
        if reason:
            raise ConfigError(path, fw.key(k), v, reason.split(": ", 1)[1])
        sc.firmware_params[k] = val
    fm = _Reader(path, r.table("firmware_model"), "firmware_model.")
    fm.unknown({"mass_scale"})
    sc.firmware_mass_scale = fm.num("mass_scale", 1.0, lo=0.5, hi=2.0)
    for k, t in enumerate(r.tables("obstacle")):
        sc.obstacles.append(_obstacle(_Reader(path, t, f"obstacle[{k + 1}]."), robot, k, sc.q0_rad))
    for k, obs in enumerate(sc.obstacles):
        _check_outside(path, k, obs, robot, sc.q0_rad)
    for k, t in enumerate(r.tables("force")):
        sc.forces.append(_force(_Reader(path, t, f"force[{k + 1}]."), robot, k))
    names = [o.name for o in sc.obstacles] + [f.name for f in sc.forces]
    if len(set(names)) != len(names):
        raise ConfigError(path, "obstacle/force name", names, "unique names")
    for k, t in enumerate(r.tables("command")):
        sc.commands.append(_command(_Reader(path, t, f"command[{k + 1}]."), robot))
        sc.commands[-1].entry = k + 1
    sc.commands.sort(key=lambda c: c.t_s)
    host = _Reader(path, r.table("host"), "host.")
    host.unknown({"heartbeat_period_ms"})
    sc.host_heartbeat_period_s = host.num("heartbeat_period_ms", 0.0, lo=0.0, hi=10000.0) * 1e-3
    sc.bus = _bus(_Reader(path, r.table("bus"), "bus."), n)
    for k, t in enumerate(r.tables("fault")):
        sc.faults.append(_fault(_Reader(path, t, f"fault[{k + 1}]."), sc, k))
    if overrides:
        apply_overrides(sc, overrides)
        sc.overrides = dict(overrides)
    _workload(_Reader(path, r.table("workload"), "workload."), sc)  # after --set: its duration, seed, limits
    _check_param_commands(sc)
    _check_heartbeat(sc)
    return sc


WORKLOAD_KINDS = ("random_moves",)


def _workload(r: _Reader, sc: Scenario) -> None:
    """[workload] kind = "random_moves": point-to-point moves to random targets, one after the other from
    start_s until until_s (default: the run's end), each as fast as the firmware's v_max and a_max allow
    (its own minimum duration), dwell_s apart; targets uniform in the middle range_fraction of each joint's
    range, drawn from the scenario's seed. The moves are host MOVE commands added to the [[command]]s."""
    if not r.t:
        return
    r.unknown({"kind", "start_s", "until_s", "range_fraction", "dwell_s"})
    r.string("kind", choices=WORKLOAD_KINDS)
    start = r.num("start_s", 0.2, lo=0.0, hi=3600.0)
    until = r.num("until_s", sc.duration_s, lo=0.0, hi=3600.0)
    frac = r.num("range_fraction", 0.7, lo=0.0, hi=1.0, lo_open=True)
    dwell = r.num("dwell_s", 0.0, lo=0.0, hi=60.0)
    from joint_firmware.trajectory import PointToPoint
    n = sc.robot.n
    values = fw_params.defaults(n)
    values.update(sc.firmware_params)
    v_max = np.array(fw_params.per_joint(values, "v_max_rad_s", n))
    a_max = np.array(fw_params.per_joint(values, "a_max_rad_s2", n))
    lo, hi = sc.robot.array("q_min_rad"), sc.robot.array("q_max_rad")
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * frac
    rng = np.random.default_rng([sc.seed, 0x6D6F7665])  # the workload's own stream of the scenario's seed
    q, t = np.asarray(sc.q0_rad, float), start
    entry = len(sc.commands)
    while t < until:
        target = mid + half * rng.uniform(-1.0, 1.0, n)
        entry += 1
        sc.commands.append(HostCommand(t, "move", [float(x) for x in target], entry=entry))
        # the next one after this move has ended (its minimum duration, and a tick or two to start it)
        t += PointToPoint.min_duration_s(q, target, v_max, a_max) + dwell + 0.01
        q = target
    sc.commands.sort(key=lambda c: c.t_s)


def _check_heartbeat(sc: Scenario) -> None:
    """A scripted host that heartbeats is supervised (from its first HEARTBEAT): its period must be shorter
    than the firmware's timeout, or the arm faults between two heartbeats."""
    timeout_ms = sc.firmware_params.get("heartbeat_timeout_ms", fw_params.BY_NAME["heartbeat_timeout_ms"].default)
    period_ms = sc.host_heartbeat_period_s * 1e3
    if period_ms > 0 and timeout_ms > 0 and period_ms >= timeout_ms:
        where = ("--set", "heartbeat_timeout_ms") if "heartbeat_timeout_ms" in sc.overrides else (
            sc.path, "host.heartbeat_period_ms")
        raise ConfigError(*where, period_ms if where[1].startswith("host") else timeout_ms,
                          f"a heartbeat period shorter than the firmware's heartbeat_timeout_ms ({timeout_ms:g} ms), "
                          f"or the supervised arm faults between two heartbeats")


def _check_param_commands(sc: Scenario) -> None:
    """A parameter written by a [[command]] is checked as --set and [firmware] check it (after --set, which
    may change the cycle the sensor deadline must fit in): a run never meets a write the firmware refuses."""
    limit = fw_params.sensor_deadline_max_us(sc.dt_s)
    for c in sc.commands:
        if c.cmd != "param":
            continue
        p = fw_params.BY_NAME[c.param]
        if p.write is fw_params.Write.READ_ONLY:
            raise ConfigError(sc.path, f"command[{c.entry}].name", c.param,
                              f"a writable parameter ({c.param} is read-only)")
        reason = p.check(c.value)
        if reason:
            raise ConfigError(sc.path, f"command[{c.entry}].value", c.value, reason.split(": ", 1)[1])
        if c.param == "sensor_deadline_us" and c.value > limit:
            raise ConfigError(sc.path, f"command[{c.entry}].value", c.value,
                              f"a deadline below the cycle time: at most {limit:g} us "
                              f"({fw_params.DEADLINE_CYCLE_FRACTION:g} of the {sc.dt_s * 1e6:g} us cycle)")


def _sensor_bounds(f: dataclasses.Field) -> tuple[type, float, float]:
    """(kind, low, high) of a [sensors] key, in a file and with --set."""
    if f.type in ("bool", bool):
        return bool, 0, 1
    if f.type in ("int", int):
        return int, 0, 2 ** 24 - 1
    return float, (-1.0 if f.name in ("stiffness_cal_error", "link_offset_rad") else 0.0), 1e6


# --set keys with their own handling on the parsed scenario (besides SET_BOUNDS, sensors.* and parameters)
_SCENARIO_SET = {"bus.model", "bus.bitrate", "bus.data_bitrate", "firmware_model.mass_scale"}
# --set bounds of the top-level numbers, as parse() reads them from a file: (low, high, whole number)
SET_BOUNDS = {"duration_s": (0.0, 3600.0, False), "dt_s": (1e-4, 0.01, False), "seed": (0, 2 ** 32 - 1, True),
              "substeps": (1, 64, True)}


_SENSOR_FIELDS = {f.name: f for f in dataclasses.fields(SensorSettings)}


def parse_set(items: list[str]) -> dict[str, str]:
    """`--set KEY=VALUE` items as the overrides load() takes."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("--set", item, None, "KEY=VALUE (a firmware parameter, a scenario number, or any "
                                                   "key of the scenario file as a dotted path: obstacle.1.region)")
        out[key.strip()] = value.strip()
    return out


def apply_overrides(sc: Scenario, overrides: dict[str, str]) -> None:
    """--set KEY=VALUE: a top-level scenario number (duration_s, seed, ...) or a firmware parameter."""
    for key, raw in overrides.items():
        if key == "bus.model":
            if raw not in ("ideal", "timed"):
                raise ConfigError("--set", key, raw, "'ideal' or 'timed'")
            sc.bus.model = raw
            continue
        p = fw_params.BY_NAME.get(key)
        if p is not None and p.choices and raw.strip().upper() in p.choices:  # an enum parameter by name
            raw = str(p.choices.index(raw.strip().upper()))
        try:
            value = float(raw)
        except ValueError:
            raise ConfigError("--set", key, raw, "a number" + (f" or one of {', '.join(c.lower() for c in p.choices)}"
                                                              if p is not None and p.choices else "")) from None
        if key in SET_BOUNDS:  # the bounds a scenario file has for the same key
            lo, hi, whole = SET_BOUNDS[key]
            ok = lo < value <= hi if key == "duration_s" else lo <= value <= hi
            if not ok or (whole and value != int(value)):
                kind, f = ("a whole number", "d") if whole else ("a number", "g")
                span = f"in ({lo:{f}}, {hi:{f}}]" if key == "duration_s" else f"in [{lo:{f}}, {hi:{f}}]"
                raise ConfigError("--set", key, raw, f"{kind} {span}")
            setattr(sc, key, int(value) if whole else value)
        elif key == "firmware_model.mass_scale":
            if not 0.5 <= value <= 2.0:
                raise ConfigError("--set", key, raw, "a number in [0.5, 2]")
            sc.firmware_mass_scale = value
        elif key in ("bus.bitrate", "bus.data_bitrate"):
            lo, hi = (10_000, 1_000_000) if key == "bus.bitrate" else (sc.bus.bitrate, 12_000_000)
            if value != int(value) or not lo <= value <= hi:
                raise ConfigError("--set", key, raw, f"a whole number of bit/s in [{lo}, {hi}]")
            setattr(sc.bus, key[4:], int(value))
        elif key.startswith("sensors.") and key[8:] in _SENSOR_FIELDS:
            kind, lo, hi = _sensor_bounds(_SENSOR_FIELDS[key[8:]])
            if not lo <= value <= hi or (kind is not float and value != int(value)):
                what = {bool: "0 or 1", int: f"a whole number in [{lo}, {hi}]"}.get(kind, f"a number in [{lo:g}, {hi:g}]")
                raise ConfigError("--set", key, raw, what)
            setattr(sc.sensors, key[8:], kind(value))
        elif key in fw_params.BY_NAME:
            reason = fw_params.BY_NAME[key].check(value)
            if reason:
                raise ConfigError("--set", key, raw, reason.split(": ", 1)[1])
            sc.firmware_params[key] = value
        else:
            raise ConfigError("--set", key, raw, "duration_s, seed, dt_s, substeps, firmware_model.mass_scale, "
                              "sensors.<field>, bus.model, bus.bitrate, bus.data_bitrate or a firmware parameter name")


def load(path_or_name: str | Path, overrides: dict[str, str] | None = None) -> Scenario:
    """A scenario by file path or by the name of a shipped scenario."""
    p = Path(path_or_name)
    if not p.exists():
        shipped = SCENARIOS_DIR / f"{path_or_name}.toml"
        if shipped.exists():
            p = shipped
        else:
            raise ConfigError(p, "", None, f"an existing scenario file or one of: {', '.join(shipped_names())}")
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(p, "", None, f"a readable file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(p, "", None, "a UTF-8 TOML text file") from None
    return parse(text, p, overrides)


def shipped_names() -> list[str]:
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))
