"""Double-encoder sensing: raw counts to angles, and the joint torque from the two angles.

The constants live here; the per-tick unwrapping of the rotor counter and the angles run in the
firmware's compiled front end (kernels.front), which keeps the counters' state.

theta (link-side motor angle) = unwrapped rotor counts * 2 pi / (N * CPR); q from the
single-turn absolute link encoder mapped into the turn centred on the joint's range;
tau_J = K_cal (theta - q). The damping term of the real spring torque is not measured:
an error source the observer sees.
"""
from __future__ import annotations

import math

import numpy as np

from .config import FirmwareConfig


class EncoderSensing:
    def __init__(self, cfg: FirmwareConfig):
        n = cfg.n
        self.n = n
        self.motor_scale = 2 * math.pi / (cfg.array("gear_ratio") * cfg.array("motor_cpr"))
        self.link_scale = np.array([2 * math.pi / (1 << j.link_bits) for j in cfg.joints])
        self.link_offset = cfg.array("link_offset_rad")
        self.centre = 0.5 * (cfg.array("q_min_rad") + cfg.array("q_max_rad"))
        self.K = cfg.array("stiffness_Nm_rad")
