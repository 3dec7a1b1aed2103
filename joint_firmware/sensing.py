"""Double-encoder sensing: raw counts to angles, and the joint torque from the two angles.

theta (link-side motor angle) = unwrapped rotor counts * 2 pi / (N * CPR); q from the
single-turn absolute link encoder mapped into the turn centred on the joint's range;
tau_J = K_cal (theta - q). The damping term of the real spring torque is not measured:
an error source the observer sees.
"""
from __future__ import annotations

import math

import numpy as np

from . import kernels
from .config import FirmwareConfig
from .protocol import MOTOR_COUNTS_MODULO as MOTOR_MOD

MOTOR_HALF = MOTOR_MOD >> 1


class EncoderSensing:
    def __init__(self, cfg: FirmwareConfig):
        n = cfg.n
        self.n = n
        self.motor_scale = 2 * math.pi / (cfg.array("gear_ratio") * cfg.array("motor_cpr"))
        self.link_scale = np.array([2 * math.pi / (1 << j.link_bits) for j in cfg.joints])
        self.zero = [j.motor_zero_counts for j in cfg.joints]
        self.link_offset = cfg.array("link_offset_rad")
        self.centre = 0.5 * (cfg.array("q_min_rad") + cfg.array("q_max_rad"))
        self.K = cfg.array("stiffness_Nm_rad")
        self.reset()

    def reset(self) -> None:
        self.prev_raw: list[int | None] = [None] * self.n
        self.acc = [0] * self.n  # unwrapped rotor counts relative to the zero reference

    def unwrap(self, j: int, raw: int) -> int:
        prev = self.prev_raw[j]
        if prev is None:
            # first reading after start/reset: the counter is within +-2^23 of its zero reference
            d = (raw - self.zero[j]) % MOTOR_MOD
            self.acc[j] = d - MOTOR_MOD if d >= MOTOR_HALF else d
        else:
            d = (raw - prev) % MOTOR_MOD
            self.acc[j] += d - MOTOR_MOD if d >= MOTOR_HALF else d
        self.prev_raw[j] = raw
        return self.acc[j]

    def angles(self, motor_acc: np.ndarray, link_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta, q) in rad from unwrapped rotor counts and raw link counts."""
        theta = motor_acc * self.motor_scale
        q = np.empty(self.n)
        kernels.link_angles(np.ascontiguousarray(link_raw, dtype=float), self.link_scale, self.link_offset,
                            self.centre, q)
        return theta, q

    def torque_Nm(self, theta: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.K * (theta - q)
