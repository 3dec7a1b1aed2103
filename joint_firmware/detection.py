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


@dataclass
class Detection:
    contact_mask: int  # bit j-1 set: joint j above its contact threshold (debounced)
    collision_mask: int  # same for the collision threshold
    isolated_link: int  # 0: none
    first_collision_joint: int  # joint with the largest residual/threshold ratio among colliding ones


class Detector:
    """Debounced two-level detection per joint. Plain Python over the joints: for 7 values a loop of
    comparisons costs less than the dozen small numpy calls it replaces (0.4 to 0.7 us each here)."""

    def __init__(self, n: int):
        self.n = n
        self.above_contact = [0] * n  # consecutive samples above the contact threshold
        self.above_collision = [0] * n
        self.below_contact = [0] * n
        self.contact = [False] * n  # the debounced contact level

    def reset(self) -> None:
        n = self.n
        self.above_contact, self.above_collision, self.below_contact = [0] * n, [0] * n, [0] * n
        self.contact = [False] * n

    def step(self, r: np.ndarray, contact_thr: np.ndarray, collision_thr: np.ndarray, debounce: int,
             isolation_fraction: float) -> Detection:
        a = np.abs(r).tolist()
        c_thr, x_thr = contact_thr.tolist(), collision_thr.tolist()
        up_c, up_x, down_c, contact = self.above_contact, self.above_collision, self.below_contact, self.contact
        cmask = xmask = 0
        for j in range(self.n):
            if a[j] > c_thr[j]:
                up_c[j] += 1
                down_c[j] = 0
            else:
                up_c[j] = 0
                down_c[j] += 1
            up_x[j] = up_x[j] + 1 if a[j] > x_thr[j] else 0
            contact[j] = (contact[j] or up_c[j] >= debounce) and down_c[j] < debounce
            if contact[j]:
                cmask |= 1 << j
            if up_x[j] >= debounce:
                xmask |= 1 << j
        isolated, first = 0, 0
        if cmask or xmask:
            for j in range(self.n - 1, -1, -1):
                if a[j] > isolation_fraction * c_thr[j]:
                    isolated = j + 1
                    break
        if xmask:
            # the colliding joint with the largest residual/threshold ratio (the first on a tie)
            best = -1.0
            for j in range(self.n):
                if xmask >> j & 1 and a[j] / x_thr[j] > best:
                    best, first = a[j] / x_thr[j], j + 1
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
