"""What Foxglove's 3D panel needs to draw a run, from the run alone: the arm's URDF, its links' poses, the
obstacles and body regions, and the true and the firmware's estimated contact force.

Topics (written beside the recorder's, in the same MCAP or live on the same WebSocket server):
- /robot_description: the arm as URDF text (`{"data": ...}`, the shape ROS's std_msgs/String has and
  Foxglove's 3D panel reads from this topic). Links are drawn with their collision primitives as visual
  geometry (a capsule as a cylinder and two spheres: URDF has no capsule); meshes are never referenced,
  so the file needs nothing beside it. Written once at the start (every second on a live server, for a
  viewer that connects later).
- /tf (foxglove.FrameTransforms): each moving link's pose in its parent's, from the plant's true link
  angles, every TF_PERIOD_S (100 Hz: smooth at any playback speed a person watches).
- /scene (foxglove.SceneUpdate): the obstacles (a body region as a slab whose face is the body surface,
  labelled with its ISO/TS 15066 limits; a wall as a plate; a sphere as itself) once, in `world`; while
  a contact touches, an arrow per contact with the true force acting on the arm (red, its head at the
  contact point, FORCE_SCALE_M_PER_N long); after each identification, the firmware's estimate (orange,
  at the identified point of the identified link) for as long as the firmware repeats it.

Frames: `world` (the arm's base frame, the root) and one per moving link, named after the link (its
Pinocchio body frame; `link<k>` where there is none).
"""
from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin

TF_PERIOD_S = 0.01
FORCE_SCALE_M_PER_N = 0.002  # 100 N draws 0.2 m: a 15066 limit of 65 to 280 N stays on screen
ESTIMATE_SHOWN_S = 0.05  # the firmware repeats its identification at the telemetry rate while the episode lasts
DESCRIPTION_EVERY_S = 1.0  # live only
ROOT = "world"

TOPICS = ("/robot_description", "/tf", "/scene")
DESCRIPTION_SCHEMA = {"type": "object", "title": "std_msgs/String",
                      "properties": {"data": {"type": "string", "description": "the arm's URDF"}}}

_LINK_RGBA = (0.82, 0.84, 0.88, 1.0)
_TRUE_RGBA = (0.90, 0.10, 0.10, 1.0)
_EST_RGBA = (1.00, 0.55, 0.00, 0.9)
_REGION_RGBA = (0.95, 0.75, 0.60, 0.6)
_WALL_RGBA = (0.50, 0.55, 0.60, 0.5)


def link_names(model: pin.Model) -> list[str]:
    """Frame names: [ROOT, link of joint 1, ..., link of joint n]; a link is its joint's body frame (the one
    at the joint's origin), `link<k>` if the model has none."""
    names = [ROOT]
    for i in range(1, model.njoints):
        name = f"link{i}"
        for f in model.frames:
            if f.parentJoint == i and f.type == pin.FrameType.BODY and f.placement.isIdentity(1e-12):
                name = f.name
                break
        names.append(name)
    return names


def joint_axis(model: pin.Model, i: int) -> np.ndarray:
    short = model.joints[i].shortname()
    if short.endswith("Unaligned"):
        return np.asarray(model.joints[i].extract().axis, float).reshape(3)
    return np.eye(3)["XYZ".index(short[-1])]


def _num(x) -> str:
    return repr(float(x))  # the shortest text that reads back as the same double


def _fmt(v) -> str:
    return " ".join(_num(x) for x in v)


def _origin(parent: ET.Element, T: np.ndarray) -> None:
    ET.SubElement(parent, "origin", xyz=_fmt(T[:3, 3]), rpy=_fmt(pin.rpy.matrixToRpy(T[:3, :3])))


def _visuals(link: ET.Element, prim) -> None:
    """A primitive of arm_description.surfaces as URDF visual (and collision) elements."""
    shapes = []
    if prim.kind == "capsule":
        r, length = prim.dims
        shapes.append((prim.T, "cylinder", {"radius": r, "length": length}))
        for z in (-length / 2, length / 2):
            T = prim.T.copy()
            T[:3, 3] = prim.T[:3, 3] + prim.T[:3, 2] * z
            shapes.append((T, "sphere", {"radius": r}))
    elif prim.kind == "cylinder":
        shapes.append((prim.T, "cylinder", {"radius": prim.dims[0], "length": prim.dims[1]}))
    elif prim.kind == "sphere":
        shapes.append((prim.T, "sphere", {"radius": prim.dims[0]}))
    else:
        shapes.append((prim.T, "box", {"size": _fmt(prim.dims)}))
    for T, kind, attrs in shapes:
        for tag in ("visual", "collision"):
            el = ET.SubElement(link, tag)
            _origin(el, T)
            ET.SubElement(ET.SubElement(el, "geometry"), kind, {k: v if isinstance(v, str) else _num(v)
                                                                 for k, v in attrs.items()})
            if tag == "visual":
                ET.SubElement(el, "material", name="link")


def robot_urdf(robot) -> str:
    """The arm as a URDF: its kinematics, inertias, joint limits and surfaces. Pinocchio reads it back as
    the same model (tests/test_scene3d.py): the file is the arm, not a picture of it."""
    model = robot.model
    names = link_names(model)
    root = ET.Element("robot", name=str(robot.name))
    mat = ET.SubElement(root, "material", name="link")
    ET.SubElement(mat, "color", rgba=_fmt(_LINK_RGBA))
    ET.SubElement(root, "link", name=ROOT)
    for i in range(1, model.njoints):
        link = ET.SubElement(root, "link", name=names[i])
        I = model.inertias[i]
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=_fmt(I.lever), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=_num(I.mass))
        Ic = np.asarray(I.inertia)  # about the centre of mass, in the joint frame's axes
        ET.SubElement(inertial, "inertia", ixx=_num(Ic[0, 0]), ixy=_num(Ic[0, 1]), ixz=_num(Ic[0, 2]),
                      iyy=_num(Ic[1, 1]), iyz=_num(Ic[1, 2]), izz=_num(Ic[2, 2]))
        for prim in (robot.surfaces[i - 1] if i - 1 < len(robot.surfaces) else []):
            _visuals(link, prim)
        j = ET.SubElement(root, "joint", name=model.names[i], type="revolute")
        _origin(j, model.jointPlacements[i].homogeneous)
        ET.SubElement(j, "parent", link=names[model.parents[i]])
        ET.SubElement(j, "child", link=names[i])
        ET.SubElement(j, "axis", xyz=_fmt(joint_axis(model, i)))
        k = model.joints[i].idx_q
        ET.SubElement(j, "limit", lower=_num(model.lowerPositionLimit[k]), upper=_num(model.upperPositionLimit[k]),
                      effort=_num(model.effortLimit[k]), velocity=_num(model.velocityLimit[k]))
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


_FM = None


def _fm():
    """foxglove.messages, imported on first use: in the recorder's process only (module docstring)."""
    global _FM
    if _FM is None:
        import foxglove.messages as fm
        _FM = fm
    return _FM


def _quat(R: np.ndarray):
    q = pin.Quaternion(np.ascontiguousarray(R)).coeffs()  # x, y, z, w
    return _fm().Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _vec(v):
    return _fm().Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _pose(p, R):
    return _fm().Pose(position=_vec(p), orientation=_quat(R))


def _color(rgba):
    return _fm().Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _stamp(t_s: float):
    sec = int(math.floor(t_s))
    return _fm().Timestamp(sec=sec, nsec=min(999_999_999, int(round((t_s - sec) * 1e9))))


def _cross(a, b) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _along(u: np.ndarray) -> np.ndarray:
    """A rotation whose x axis is the unit vector u (an arrow primitive points along its pose's x)."""
    x = np.asarray(u, float) / math.sqrt(float(np.dot(u, u)))
    y = _cross((0.0, 0.0, 1.0), x) if abs(x[2]) < 0.9 else _cross((0.0, 1.0, 0.0), x)
    y /= math.sqrt(float(np.dot(y, y)))
    return np.column_stack((x, y, _cross(x, y)))


def _pointing(u: np.ndarray):
    """The orientation turning x onto the unit vector u, as a quaternion (the shortest arc)."""
    ux, uy, uz = (float(c) for c in u)
    w = 1.0 + ux
    if w < 1e-9:  # u = -x: half a turn about z
        return _fm().Quaternion(x=0.0, y=0.0, z=1.0, w=0.0)
    n = math.sqrt(w * w + uz * uz + uy * uy)
    return _fm().Quaternion(x=0.0, y=-uz / n, z=uy / n, w=w / n)


class Scene3D:
    """The 3D topics of one run. Fed the plant's true link angles and contact truth (`truth`) and the
    firmware's identifications (`estimate`); returns (topic, time, payload bytes) to log."""

    def __init__(self, robot, obstacles=(), forces=(), live: bool = False):
        # built in the loop's process, used in the recorder's: foxglove-sdk is imported there only (its
        # runtime must not be forked)
        self.model = robot.model
        self.data = self.model.createData()
        self.names = link_names(self.model)
        self.urdf = robot_urdf(robot)
        self.live = live
        # the point (link, offset in its joint frame) of every contact and scripted force that has one
        self.points = {c.name: (c.point.link, np.asarray(c.point.offset_m, float))
                       for c in list(obstacles) + list(forces) if getattr(c, "point", None) is not None}
        self._obstacles = list(obstacles)
        self._next_tf_s = -1.0
        self._next_desc_s = -1.0
        self._shown: set[str] = set()  # force arrows on screen
        self._estimate = None  # (t_s, link, point_m, force_N)

    @property
    def schemas(self) -> dict:
        from foxglove.messages import FrameTransforms, SceneUpdate
        return {"/tf": FrameTransforms.get_schema(), "/scene": SceneUpdate.get_schema()}

    @property
    def body_regions(self) -> list:
        return [c for c in self._obstacles if getattr(c, "kind", "") == "body_region"]

    # ---- what the recorder calls
    def estimate(self, t_s: float, link: int, point_m, force_N) -> None:
        self._estimate = (t_s, int(link), np.asarray(point_m, float), np.asarray(force_N, float))

    def truth(self, t_s: float, q_rad, contacts) -> list[tuple[str, float, bytes]]:
        out = []
        if t_s >= self._next_desc_s:
            out.append(("/robot_description", t_s, json.dumps({"data": self.urdf}).encode()))
            out.append(("/scene", t_s, self.obstacles(t_s).encode()))
            self._next_desc_s = t_s + DESCRIPTION_EVERY_S if self.live else math.inf
        if t_s + 1e-9 < self._next_tf_s:
            return out
        # on a grid from the first call; a gap in the calls (none in a run) restarts it
        self._next_tf_s = max((t_s if self._next_tf_s < 0 else self._next_tf_s) + TF_PERIOD_S, t_s + 0.5 * TF_PERIOD_S)
        pin.forwardKinematics(self.model, self.data, np.ascontiguousarray(q_rad, dtype=float))
        out.append(("/tf", t_s, self.transforms(t_s).encode()))
        update = self.forces(t_s, contacts)
        if update is not None:
            out.append(("/scene", t_s, update.encode()))
        return out

    # ---- the messages (forwardKinematics done)
    def transforms(self, t_s: float):
        fm = _fm()
        FrameTransform, FrameTransforms = fm.FrameTransform, fm.FrameTransforms
        stamp = _stamp(t_s)
        tfs = []
        for i in range(1, self.model.njoints):
            M = self.data.liMi[i]
            tfs.append(FrameTransform(timestamp=stamp, parent_frame_id=self.names[self.model.parents[i]],
                                      child_frame_id=self.names[i], translation=_vec(M.translation),
                                      rotation=_quat(M.rotation)))
        return FrameTransforms(transforms=tfs)

    def obstacles(self, t_s: float):
        from foxglove.messages import (CubePrimitive, KeyValuePair, SceneEntity, SceneUpdate, SpherePrimitive,
                                       TextPrimitive)
        entities = []
        for c in self._obstacles:
            kind = getattr(c, "kind", "")
            cubes, spheres, texts, meta = [], [], [], []
            if kind in ("body_region", "wall"):
                n = np.asarray(c.normal, float)
                R = _along(n)[:, [1, 2, 0]]  # z along the normal: the slab's face is the surface
                size, depth = (0.2, 0.06) if kind == "body_region" else (1.0, 0.02)
                centre = np.asarray(c.surface_m, float) - n * depth / 2
                rgba = _REGION_RGBA if kind == "body_region" else _WALL_RGBA
                from foxglove.messages import Vector3
                cubes.append(CubePrimitive(pose=_pose(centre, R), size=Vector3(x=size, y=size, z=depth),
                                           color=_color(rgba)))
                if kind == "body_region":
                    r = c.region
                    label = (f"{c.name}: {r.label}, {r.force_transient_N:g} N transient, "
                             f"{r.force_qs_N:g} N quasi-static")
                    texts.append(TextPrimitive(pose=_pose(c.surface_m + n * 0.05, np.eye(3)), billboard=True,
                                               font_size=12.0, scale_invariant=True, color=_color((1, 1, 1, 1)),
                                               text=label))
                    meta = [KeyValuePair(key="region", value=r.key), KeyValuePair(key="mode", value=c.mode)]
            elif kind == "sphere":
                from foxglove.messages import Vector3
                d = 2 * float(c.radius_m)
                spheres.append(SpherePrimitive(pose=_pose(c.center_m, np.eye(3)), size=Vector3(x=d, y=d, z=d),
                                               color=_color(_WALL_RGBA)))
            else:
                continue
            entities.append(SceneEntity(timestamp=_stamp(t_s), frame_id=ROOT, id=f"obstacle/{c.name}",
                                        cubes=cubes, spheres=spheres, texts=texts, metadata=meta))
        return SceneUpdate(entities=entities)

    def point_world(self, link: int, offset_m: np.ndarray) -> np.ndarray:
        return np.asarray(self.data.oMi[link].act(np.asarray(offset_m, float)))

    def _arrow(self, t_s: float, eid: str, p: np.ndarray, f: np.ndarray, rgba, label: str):
        fm = _fm()
        mag = math.sqrt(float(np.dot(f, f)))
        length = max(mag * FORCE_SCALE_M_PER_N, 1e-3)
        u = f / mag if mag > 1e-9 else np.array([0.0, 0.0, -1.0])
        head = min(0.04, 0.4 * length)
        tail = p - u * length  # the head touches the point: the arrow pushes on the arm
        life = fm.Duration(sec=0, nsec=int(ESTIMATE_SHOWN_S * 1e9)) if eid.startswith("estimate") else None
        return fm.SceneEntity(timestamp=_stamp(t_s), frame_id=ROOT, id=eid, lifetime=life, arrows=[fm.ArrowPrimitive(
            pose=fm.Pose(position=_vec(tail), orientation=_pointing(u)), shaft_length=length - head,
            shaft_diameter=0.012, head_length=head, head_diameter=0.03, color=_color(rgba))],
            metadata=[fm.KeyValuePair(key="force_N", value=f"{mag:.1f}"), fm.KeyValuePair(key="what", value=label)])

    def forces(self, t_s: float, contacts):
        """The force arrows now: the true force of each touching contact, the latest identification; None
        when nothing changed (no arrow shown, none to remove)."""
        fm = _fm()
        SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate = (fm.SceneEntityDeletion, fm.SceneEntityDeletionType,
                                                                     fm.SceneUpdate)
        entities, deletions, shown = [], [], set()
        for c in contacts:
            if c.in_contact and c.name in self.points:
                link, off = self.points[c.name]
                eid = f"force/{c.name}"
                entities.append(self._arrow(t_s, eid, self.point_world(link, off), np.asarray(c.force_N, float),
                                            _TRUE_RGBA, f"true force of {c.name}"))
                shown.add(eid)
        est = self._estimate
        if est is not None and t_s - est[0] <= ESTIMATE_SHOWN_S and 1 <= est[1] < self.model.njoints:
            _, link, point, force = est
            entities.append(self._arrow(t_s, "estimate", self.point_world(link, point), force, _EST_RGBA,
                                        f"firmware's identification: link {link}"))
        for eid in sorted(self._shown - shown):
            deletions.append(SceneEntityDeletion(timestamp=_stamp(t_s), type=SceneEntityDeletionType.MatchingId, id=eid))
        self._shown = shown
        if not entities and not deletions:
            return None
        return SceneUpdate(entities=entities, deletions=deletions)
