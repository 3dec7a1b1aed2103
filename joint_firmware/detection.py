"""Contact/collision detection on the observer residuals, isolation and identification.

Two levels per joint (Franka's convention): |r_j| above the lower threshold is
contact, above the upper one collision; the thresholds differ for the
accelerating and constant-velocity phases of the commanded motion. Each level
is set after `debounce` consecutive samples above its threshold. The contact
level clears after `debounce` consecutive samples below (a residual hovering
at the threshold does not chatter); the collision level clears on the first
sample below, since the firmware latches a collision itself (until the episode
ends, a reaction's HOLD is acknowledged, or the arm is disabled).
Isolation: the highest joint whose residual is significant bounds the link in
contact (a force on link i cannot load joints beyond i).
Identification: the residual is the external joint torque estimate; with an
assumed contact point, F = (J_c^T)^+ r.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from . import kernels


@dataclass
class Detection:
    contact_mask: int  # bit j-1 set: joint j above its contact threshold (debounced)
    collision_mask: int  # same for the collision threshold
    isolated_link: int  # 0: none
    first_collision_joint: int  # joint with the largest residual/threshold ratio among colliding ones


class Detector:
    """Debounced two-level detection per joint: the compiled kernels.detect over counters kept here."""

    def __init__(self, n: int):
        self.n = n
        self.counters = np.zeros((4, n), dtype=np.int64)  # kernels.DET_* rows
        self.out = np.zeros(4, dtype=np.int64)  # kernels.detect's last outcome

    def reset(self) -> None:
        self.counters[:] = 0

    @property
    def contact(self) -> list[bool]:
        """The debounced contact level per joint."""
        return [bool(x) for x in self.counters[kernels.DET_CONTACT].tolist()]

    def step(self, r: np.ndarray, contact_thr: np.ndarray, collision_thr: np.ndarray, debounce: int,
             isolation_fraction: float) -> Detection:
        kernels.detect(r, contact_thr, collision_thr, int(debounce), float(isolation_fraction), self.counters,
                       self.out)
        return self.last()

    def last(self) -> Detection:
        """The last detection kernels.detect made (here or inside kernels.quiet_tick)."""
        return Detection(*self.out.tolist())


def contact_force_estimate(model: pin.Model, data: pin.Data, q: np.ndarray, r: np.ndarray, link: int,
                           offset_m: np.ndarray | None = None) -> np.ndarray:
    """Least-squares world force at an assumed point of `link` explaining the residual: (J_c^T)^+ r."""
    frame = pin.SE3(np.eye(3), np.zeros(3) if offset_m is None else np.asarray(offset_m, float))
    pin.computeJointJacobians(model, data, q)  # also the placements data.oMi
    # (6, n) even for n = 1, where the binding hands back a flat (6,) array
    J = pin.getJointJacobian(model, data, link, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).reshape(6, model.nv)
    oMi = data.oMi[link]
    p_off = oMi.rotation @ frame.translation
    Jp = J[:3] - pin.skew(p_off) @ J[3:]  # the point's velocity: v_p = v + w x p = v - [p]x w
    return np.linalg.lstsq(Jp.T, r, rcond=None)[0]
