"""Contact models and scripted external loads acting on the arm.

Each contact acts at a point fixed on a link (offset in the link's joint
frame) and produces a world-frame force on the robot there. All contacts are
compliant: force = stiffness * penetration + damping * penetration rate,
never pulling (unilateral).

- `BodyRegionContact`: a human body region with ISO/TS 15066 presets. In
  `transient` mode the region is a free mass (its effective mass) held by a
  weak return spring, so an impact pushes it away; in `clamping` mode it is
  backed by a rigid wall and cannot move (quasi-static, clamped contact).
- `WallContact`: a rigid-world plane; `SphereContact`: a rigid-world sphere.
- `ForceProfile`: a scripted joint torque or link-point force (step, ramp,
  pulse), the clean input for observer tests.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .iso15066 import BodyRegion


@dataclass
class LinkPoint:
    link: int  # 1..n, the link moved by joint `link`
    offset_m: np.ndarray  # in that joint's frame
    frame_id: int = -1  # filled in by the plant (an operational frame at the point)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@dataclass
class BodyRegionContact:
    name: str
    point: LinkPoint
    region: BodyRegion
    surface_m: np.ndarray  # a point of the body surface (at rest), world
    normal: np.ndarray  # outward surface normal, pointing toward the robot, world
    mode: str = "transient"  # or "clamping"
    damping_ratio: float = 0.2
    return_stiffness_N_m: float = 200.0  # muscles bringing the region back after a transient hit
    robot_mass_kg: float = 2.0  # effective robot mass for the contact damping and permissible speed

    kind = "body_region"

    def __post_init__(self):
        self.normal = _unit(self.normal)
        self.surface_m = np.asarray(self.surface_m, dtype=float)

    @property
    def has_state(self) -> bool:
        return self.mode == "transient"

    @property
    def stiffness_N_m(self) -> float:
        return self.region.stiffness_N_m

    @property
    def return_damping_Ns_m(self) -> float:
        return 2.0 * math.sqrt(self.return_stiffness_N_m * self.region.mass_kg)  # critically damped

    @property
    def damping_Ns_m(self) -> float:
        mu = 1.0 / (1.0 / self.region.mass_kg + 1.0 / self.robot_mass_kg)
        return 2.0 * self.damping_ratio * math.sqrt(self.region.stiffness_N_m * mu)

    def gap_m(self, p: np.ndarray, s_m: float = 0.0) -> float:
        """Distance from the robot point to the (displaced) body surface; < 0 is penetration."""
        return float((p - self.surface_m) @ self.normal) - s_m


@dataclass
class WallContact:
    name: str
    point: LinkPoint
    surface_m: np.ndarray
    normal: np.ndarray
    stiffness_N_m: float = 1.0e5
    damping_Ns_m: float = 200.0

    kind = "wall"
    has_state = False

    def __post_init__(self):
        self.normal = _unit(self.normal)
        self.surface_m = np.asarray(self.surface_m, dtype=float)

    def gap_m(self, p: np.ndarray, s_m: float = 0.0) -> float:
        return float((p - self.surface_m) @ self.normal)


@dataclass
class SphereContact:
    name: str
    point: LinkPoint
    center_m: np.ndarray
    radius_m: float
    stiffness_N_m: float = 1.0e5
    damping_Ns_m: float = 200.0

    kind = "sphere"
    has_state = False

    def __post_init__(self):
        self.center_m = np.asarray(self.center_m, dtype=float)

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        d = p - self.center_m
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])

    def gap_m(self, p: np.ndarray, s_m: float = 0.0) -> float:
        return float(np.linalg.norm(p - self.center_m)) - self.radius_m


@dataclass
class ForceProfile:
    """Scripted load: on a joint (Nm) or at a link point along a world direction (N)."""

    name: str
    shape: str  # "step" | "ramp" | "pulse"
    start_s: float
    amplitude: float
    duration_s: float = 0.0
    joint: int = 0  # 1..n for a joint torque
    point: LinkPoint | None = None
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))

    def value(self, t_s: float) -> float:
        dt = t_s - self.start_s
        if dt < 0:
            return 0.0
        if self.shape == "step":
            return self.amplitude
        if self.shape == "ramp":
            return self.amplitude * min(1.0, dt / self.duration_s) if self.duration_s > 0 else self.amplitude
        if self.shape == "pulse":
            return self.amplitude if dt < self.duration_s else 0.0
        raise ValueError(self.shape)


Contact = BodyRegionContact | WallContact | SphereContact
