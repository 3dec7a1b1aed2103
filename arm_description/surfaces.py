"""Link surfaces: simple collision geometry per moving link, and the points on it that identification
fits a contact force to.

Each moving link carries a list of primitives in its joint's frame (the frame `link = k` offsets are
given in): capsules (a segment and a radius), cylinders, spheres and boxes, as URDF collision elements
have them. A built-in robot file gives them per joint (`surface = [{ a_m, b_m, radius_m }, ...]`), a
URDF its `<collision>` elements (meshes are not read: a link with none gets a capsule along the link,
said in `Robot.surface_source`). `sample` turns them into points with outward normals, about 2 cm
apart: what the firmware searches, bounded work per link.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

SPACING_M = 0.02  # between neighbouring sample points: well inside the 5 cm a contact point is asked within
AROUND = 12  # points around a ring (30 degrees apart)
FALLBACK_RADIUS_M = 0.05  # a link without primitives: a capsule of this radius from its joint to its child


@dataclass(frozen=True)
class Primitive:
    """kind: capsule | cylinder | sphere | box; T: placement (4x4) of the primitive in the joint frame (its
    axis z for a cylinder, the segment a -> b for a capsule); dims: (radius, length) for capsule and
    cylinder, (radius,) for a sphere, (x, y, z) sizes for a box. guessed: a stand-in for geometry the
    description does not give (a link with a mesh among its collision elements, or none), where a
    scenario's contact is not moved onto it unasked."""
    kind: str
    T: np.ndarray
    dims: tuple[float, ...]
    guessed: bool = False


def capsule(a_m, b_m, radius_m: float) -> Primitive:
    """The capsule around segment a -> b (joint-frame coordinates, m)."""
    a, b = np.asarray(a_m, float), np.asarray(b_m, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, 0.5 * (a + b)
    return Primitive("capsule", T, (float(radius_m), length))


def _ring(r: float, z: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    phi = 2 * math.pi * np.arange(count) / count
    n = np.stack([np.cos(phi), np.sin(phi), np.zeros(count)], 1)
    return n * r + np.array([0.0, 0.0, z]), n


def _cap(r: float, z: float, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """A hemisphere of radius r on the axis at z, bulging towards sign * z: latitudes 30 and 60 degrees
    and the pole."""
    pts, nrm = [], []
    for lat in (math.pi / 6, math.pi / 3):
        p, n = _ring(r * math.cos(lat), 0.0, AROUND)
        n = n * math.cos(lat) + np.array([0.0, 0.0, sign * math.sin(lat)])
        pts.append(n * r + np.array([0.0, 0.0, z]))
        nrm.append(n)
    pts.append(np.array([[0.0, 0.0, z + sign * r]]))
    nrm.append(np.array([[0.0, 0.0, sign]]))
    return np.concatenate(pts), np.concatenate(nrm)


def _disc(r: float, z: float, sign: float) -> tuple[np.ndarray, np.ndarray]:
    pts = [np.array([[0.0, 0.0, z]])]
    for frac in (0.5, 1.0):
        p, _ = _ring(r * frac, z, AROUND)
        pts.append(p)
    p = np.concatenate(pts)
    return p, np.tile([0.0, 0.0, sign], (len(p), 1))


def _sample_local(prim: Primitive) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals in the primitive's own frame."""
    if prim.kind in ("capsule", "cylinder"):
        r, length = prim.dims
        rings = max(2, int(math.ceil(length / SPACING_M)) + 1) if length > 1e-9 else 1  # 1: a ball
        parts = [_ring(r, z, AROUND) for z in np.linspace(-length / 2, length / 2, rings)]
        ends = [_cap(r, -length / 2, -1.0), _cap(r, length / 2, 1.0)] if prim.kind == "capsule" \
            else [_disc(r, -length / 2, -1.0), _disc(r, length / 2, 1.0)]
        parts += ends
    elif prim.kind == "sphere":
        (r,) = prim.dims
        parts = [_cap(r, 0.0, -1.0), _cap(r, 0.0, 1.0), _ring(r, 0.0, AROUND)]
    else:  # box: a grid on each face
        half = np.asarray(prim.dims, float) / 2
        parts = []
        for ax in range(3):
            u, v = [k for k in range(3) if k != ax]
            nu, nv = (max(2, int(math.ceil(2 * half[k] / SPACING_M)) + 1) for k in (u, v))
            gu, gv = np.meshgrid(np.linspace(-half[u], half[u], nu), np.linspace(-half[v], half[v], nv))
            for sign in (-1.0, 1.0):
                p = np.zeros((gu.size, 3))
                p[:, u], p[:, v], p[:, ax] = gu.ravel(), gv.ravel(), sign * half[ax]
                n = np.zeros_like(p)
                n[:, ax] = sign
                parts.append((p, n))
    pts = np.concatenate([p for p, _ in parts])
    nrm = np.concatenate([n for _, n in parts])
    return pts, nrm


@dataclass(frozen=True)
class Samples:
    """Every link's surface points: link k's (0-based) are rows start[k]:start[k + 1] of pts and nrm (joint
    frame coordinates; nrm unit, outward)."""
    pts: np.ndarray
    nrm: np.ndarray
    start: np.ndarray


INSIDE_M = 1e-3  # a sample point this far inside another primitive of its link is not on the link's surface


def sample(surfaces: list[list[Primitive]]) -> Samples:
    """The points of each link's surface: of each primitive, those not inside another of the same link
    (where two overlap, the hidden faces are not where a body can touch)."""
    pts, nrm, start = [], [], [0]
    for prims in surfaces:
        count = 0
        for i, prim in enumerate(prims):
            p, n = _sample_local(prim)
            R, o = prim.T[:3, :3], prim.T[:3, 3]
            p, n = p @ R.T + o, n @ R.T
            others = prims[:i] + prims[i + 1:]
            keep = [k for k in range(len(p)) if not others or distance_m(others, p[k]) > -INSIDE_M]
            pts.append(p[keep])
            nrm.append(n[keep])
            count += len(keep)
        start.append(start[-1] + count)
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    N = np.concatenate(nrm) if nrm else np.zeros((0, 3))
    return Samples(np.ascontiguousarray(P), np.ascontiguousarray(N), np.array(start, dtype=np.int64))


def distance_m(prims: list[Primitive], point) -> float:
    """Signed distance of a joint-frame point from the union of the primitives (negative: inside)."""
    best = math.inf
    x = np.asarray(point, float)
    for prim in prims:
        R, o = prim.T[:3, :3], prim.T[:3, 3]
        p = R.T @ (x - o)
        if prim.kind == "capsule":
            r, length = prim.dims
            z = min(max(p[2], -length / 2), length / 2)
            d = float(np.linalg.norm(p - [0.0, 0.0, z])) - r
        elif prim.kind == "cylinder":
            r, length = prim.dims
            dr, dz = math.hypot(p[0], p[1]) - r, abs(p[2]) - length / 2
            d = min(max(dr, dz), 0.0) + math.hypot(max(dr, 0.0), max(dz, 0.0))
        elif prim.kind == "sphere":
            d = float(np.linalg.norm(p)) - prim.dims[0]
        else:
            q = np.abs(p) - np.asarray(prim.dims, float) / 2
            d = float(np.linalg.norm(np.maximum(q, 0.0))) + min(float(np.max(q)), 0.0)
        best = min(best, d)
    return best


def _origin(el) -> np.ndarray:
    T = np.eye(4)
    o = el.find("origin") if el is not None else None
    if o is not None:
        xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
        rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
        T[:3, :3] = pin.rpy.rpyToMatrix(*rpy)
        T[:3, 3] = xyz
    return T


def from_urdf(urdf_path: Path, model: pin.Model) -> tuple[list[list[Primitive]], str]:
    """Each moving link's primitives from the URDF's <collision> elements (cylinder, sphere, box, capsule),
    moved into the joint frame of the joint that carries the link (fixed links, a hand or a tool, included);
    a link without any gets a capsule from its joint to its child joint. Returns (surfaces, source)."""
    root = ET.parse(str(urdf_path)).getroot()
    per, unread = [[] for _ in range(model.nv)], set()
    for link in root.findall("link"):
        name = link.get("name")
        if not model.existFrame(name):
            continue
        fr = model.frames[model.getFrameId(name)]
        if fr.parentJoint == 0:
            continue  # the base: nothing to identify there
        X = fr.placement.homogeneous
        for col in link.findall("collision"):
            g = col.find("geometry")
            if g is None or len(g) == 0:
                continue
            shape, T = g[0], X @ _origin(col)
            if shape.tag == "cylinder":
                per[fr.parentJoint - 1].append(Primitive("cylinder", T, (float(shape.get("radius")),
                                                                         float(shape.get("length")))))
            elif shape.tag == "capsule":
                per[fr.parentJoint - 1].append(Primitive("capsule", T, (float(shape.get("radius")),
                                                                        float(shape.get("length")))))
            elif shape.tag == "sphere":
                per[fr.parentJoint - 1].append(Primitive("sphere", T, (float(shape.get("radius")),)))
            elif shape.tag == "box":
                per[fr.parentJoint - 1].append(Primitive("box", T, tuple(float(v) for v in shape.get("size").split())))
            else:  # a mesh: not read, so what the primitives give of this link is incomplete
                unread.add(fr.parentJoint - 1)
    # a link with no primitive, or with a mesh beside them (UR5's wrist 3 carries a 1 cm box for its
    # ee_link and a mesh for itself): a stand-in capsule, marked guessed
    missing = [k for k, prims in enumerate(per) if not prims or k in unread]
    for k in missing:
        per[k] = per[k] + [fallback_capsule(model, k + 1)]
    names = ", ".join(model.names[k + 1] for k in missing)
    source = f"URDF <collision> primitives" + (f"; a {FALLBACK_RADIUS_M * 100:g} cm capsule along the link for "
                                                 f"{names} (mesh or no collision element)" if missing else "")
    return per, source


def fallback_capsule(model: pin.Model, jid: int) -> Primitive:
    """From the joint's origin to its (first) child joint's origin; for the last joint, to the farthest
    frame fixed on its link (a flange, a tool: where the link reaches), or 10 cm along z without one."""
    children = [c for c in range(1, model.njoints) if model.parents[c] == jid]
    if children:
        tip = model.jointPlacements[children[0]].translation
    else:
        fixed = [f.placement.translation for f in model.frames if f.parentJoint == jid]
        tip = max(fixed, key=np.linalg.norm, default=np.zeros(3))
    if np.linalg.norm(tip) < 1e-6:
        tip = np.array([0.0, 0.0, 0.1])
    prim = capsule([0.0, 0.0, 0.0], tip, FALLBACK_RADIUS_M)
    return Primitive(prim.kind, prim.T, prim.dims, guessed=True)


def project(prims: list[Primitive], point) -> np.ndarray:
    """The point of the primitives' surface nearest to `point` (joint frame, m): where a contact given near
    a link sits on it. A point inside goes out to the nearest surface, one outside comes in."""
    x = np.asarray(point, float)
    best, out = math.inf, x.copy()
    for prim in prims:
        R, o = prim.T[:3, :3], prim.T[:3, 3]
        p = R.T @ (x - o)
        if prim.kind in ("capsule", "sphere"):
            r, length = (prim.dims[0], prim.dims[1] if prim.kind == "capsule" else 0.0)
            axis = np.array([0.0, 0.0, min(max(p[2], -length / 2), length / 2)])
            v = p - axis
            nv = float(np.linalg.norm(v))
            if nv < 1e-12:  # on the axis: any radial direction
                v, nv = np.array([1.0, 0.0, 0.0]), 1.0
            q = axis + v * (r / nv)
        elif prim.kind == "cylinder":
            r, length = prim.dims
            rad = math.hypot(p[0], p[1])
            u = np.array([p[0], p[1], 0.0]) / rad if rad > 1e-12 else np.array([1.0, 0.0, 0.0])
            side = np.array([u[0] * r, u[1] * r, min(max(p[2], -length / 2), length / 2)])
            cap_z = length / 2 if p[2] >= 0 else -length / 2
            cap = np.array([p[0], p[1], cap_z]) if rad <= r else np.array([u[0] * r, u[1] * r, cap_z])
            q = side if np.linalg.norm(side - p) <= np.linalg.norm(cap - p) else cap
        else:
            half = np.asarray(prim.dims, float) / 2
            q = np.clip(p, -half, half)
            if np.all(np.abs(p) <= half):  # inside: out through the nearest face
                k = int(np.argmin(half - np.abs(p)))
                q[k] = half[k] if p[k] >= 0 else -half[k]
        d = float(np.linalg.norm(q - p))
        if d < best:
            best, out = d, R @ q + o
    return out


def support(prims: list[Primitive], point, u) -> np.ndarray:
    """Where a plane that comes in along -u (joint-frame unit vector u: from the link toward the plane) first
    touches the primitive nearest to `point`: the surface point whose outward normal is u, near `point`
    (a capsule's or a cylinder's side where u is across the axis: at the point's place along it). A contact
    there is physical: the body's surface is tangent to the link's, and its force pushes into the link."""
    x, u = np.asarray(point, float), np.asarray(u, float) / np.linalg.norm(u)
    prim = min(prims, key=lambda p: abs(distance_m([p], x)))
    R, o = prim.T[:3, :3], prim.T[:3, 3]
    p, w = R.T @ (x - o), R.T @ u
    if prim.kind in ("capsule", "sphere", "cylinder"):
        r = prim.dims[0]
        length = prim.dims[1] if prim.kind != "sphere" else 0.0
        radial = np.array([w[0], w[1], 0.0])
        if prim.kind == "cylinder" and abs(w[2]) > np.linalg.norm(radial):
            q = np.array([p[0], p[1], math.copysign(length / 2, w[2])])  # the flat end faces the plane
        elif prim.kind == "cylinder":
            q = radial / np.linalg.norm(radial) * r + [0.0, 0.0, min(max(p[2], -length / 2), length / 2)]
        else:
            # the segment point that is extreme along w (the point's own place where w is across the axis)
            z = min(max(p[2], -length / 2), length / 2) if abs(w[2]) < 1e-6 else math.copysign(length / 2, w[2])
            q = np.array([0.0, 0.0, z]) + r * w
    else:
        half = np.asarray(prim.dims, float) / 2
        k = int(np.argmax(np.abs(w)))
        q = np.clip(p, -half, half)
        q[k] = math.copysign(half[k], w[k])
    return R @ q + o
