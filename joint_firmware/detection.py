"""Contact/collision detection on the observer residuals, isolation and identification.

Two levels per joint (Franka's convention): |r_j| above the lower threshold is
contact, above the upper one collision; the thresholds differ for the
accelerating and constant-velocity phases of the commanded motion; a level
is set after `debounce` consecutive samples above it and cleared after
`debounce` consecutive samples below it (so a residual hovering at the
threshold does not chatter).
Isolation: the highest joint whose residual is significant bounds the link in
contact (a force on link i cannot load joints beyond i).
Identification: the residual is the external joint torque estimate; with an
assumed contact point, F = (J_c^T)^+ r.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin


@dataclass
class Detection:
    contact_mask: int  # bit j-1 set: joint j above its contact threshold (debounced)
    collision_mask: int  # same for the collision threshold
    isolated_link: int  # 0: none
    first_collision_joint: int  # joint with the largest residual/threshold ratio among colliding ones


class Detector:
    def __init__(self, n: int):
        self.n = n
        self.above_contact = np.zeros(n, dtype=int)
        self.above_collision = np.zeros(n, dtype=int)
        self.below_contact = np.zeros(n, dtype=int)
        self.contact = np.zeros(n, dtype=bool)
        self.bits = 1 << np.arange(n)

    def reset(self) -> None:
        self.above_contact[:] = 0
        self.above_collision[:] = 0
        self.below_contact[:] = 0
        self.contact[:] = False

    def step(self, r: np.ndarray, contact_thr: np.ndarray, collision_thr: np.ndarray, debounce: int,
             isolation_fraction: float) -> Detection:
        a = np.abs(r)
        over_c = a > contact_thr
        over_x = a > collision_thr
        self.above_contact = (self.above_contact + 1) * over_c
        self.above_collision = (self.above_collision + 1) * over_x
        self.below_contact = (self.below_contact + 1) * ~over_c
        self.contact = (self.contact | (self.above_contact >= debounce)) & (self.below_contact < debounce)
        contact = self.contact
        collision = self.above_collision >= debounce
        cmask = int(self.bits @ contact)
        xmask = int(self.bits @ collision)
        isolated, first = 0, 0
        if cmask or xmask:
            significant = np.nonzero(a > isolation_fraction * contact_thr)[0]
            isolated = int(significant[-1]) + 1 if len(significant) else 0
        if xmask:
            ratio = np.where(collision, a / collision_thr, 0.0)
            first = int(np.argmax(ratio)) + 1
        return Detection(cmask, xmask, isolated, first)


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
