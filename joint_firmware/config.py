"""What the firmware is told at configuration: its arm model, calibration, and parameter values.

The firmware's model (`model`) is its own Pinocchio model, which may differ from
the plant's (model error is a test case). Calibration per joint: gear ratio,
encoder resolutions and zero references, the stiffness K_cal it believes, and
the strain-gauge scale.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from . import params as P


@dataclass
class JointCalibration:
    gear_ratio: float
    motor_cpr: int
    link_bits: int
    stiffness_Nm_rad: float  # K_cal, the firmware's belief
    q_min_rad: float
    q_max_rad: float
    motor_zero_counts: int = 0
    link_offset_rad: float = 0.0
    sg_gain_counts_per_Nm: float = 0.0  # 0: no strain gauge
    sg_offset_counts: float = 32768.0
    damping_Nms_rad: float = 0.0  # the joint's damping D_cal: tau_J = K (theta - q) + D (theta' - q')


@dataclass
class FirmwareConfig:
    model: pin.Model
    joints: list[JointCalibration]
    dt_s: float = 0.001
    command_frames: str = "classic"  # or "fd"
    param_values: dict[str, float] = field(default_factory=dict)  # overrides of the table defaults
    # white-jerk spectral density of the velocity estimator, (rad/s^3)^2 s. 1e3 measured on free_motion
    # (2026-12-14): residual noise at rest 9-17 % of the collision thresholds with 0.3-count encoder noise,
    # against 33-48 % at 1e5; no visible lag along the 4 rad/s^2 trajectories down to 1e2.
    kalman_jerk_psd: float = 1.0e3
    encoder_noise_counts: float = 0.3  # expected encoder noise (sigma), for the estimator's R
    aux_stream: bool = True  # the joint modules send JOINT_AUX (every aux_period_ticks): supervise it
    # the links' surface points (arm_description.surfaces.Samples) identification fits forces on; None: none
    surface: object = None

    @property
    def n(self) -> int:
        return len(self.joints)

    def values(self) -> dict[str, float]:
        v = P.defaults(self.n)
        v["sensor_deadline_us"] = P.sensor_deadline_default_us(self.dt_s)
        for k, x in self.param_values.items():
            p = P.BY_NAME[k]
            reason = p.check(x)
            if reason:
                raise ValueError(reason)
            v[k] = float(x)
        limit = P.sensor_deadline_max_us(self.dt_s)
        if v["sensor_deadline_us"] > limit:
            raise ValueError(f"sensor_deadline_us: {v['sensor_deadline_us']:g} us does not fit a {self.dt_s * 1e6:g} us "
                             f"cycle; allowed up to {limit:g} us ({P.DEADLINE_CYCLE_FRACTION:g} of the cycle)")
        return v

    @staticmethod
    def from_description(robot, sensors=None, mass_scale: float = 1.0, dt_s: float = 0.001,
                         command_frames: str = "classic", param_values: dict | None = None) -> "FirmwareConfig":
        """Build from an arm_description.Robot and the joint modules' calibration (SensorSettings-like)."""
        model_robot = robot.with_mass_scale(mass_scale) if mass_scale != 1.0 else robot
        err = getattr(sensors, "stiffness_cal_error", 0.0) if sensors else 0.0
        joints = []
        for d in robot.drives:
            sg_gain = 0.0
            if sensors is None or getattr(sensors, "strain_gauge", True):
                factor = getattr(sensors, "sg_full_scale_factor", 1.5) if sensors else 1.5
                sg_gain = 32767.0 / (factor * d.tau_max_Nm)
            joints.append(JointCalibration(
                gear_ratio=d.gear_ratio, motor_cpr=int(d.motor_encoder_cpr), link_bits=int(d.link_encoder_bits),
                stiffness_Nm_rad=d.stiffness_Nm_rad * (1.0 + err), q_min_rad=d.q_min_rad, q_max_rad=d.q_max_rad,
                motor_zero_counts=int(getattr(sensors, "motor_zero_counts", 0)) if sensors else 0,
                link_offset_rad=float(getattr(sensors, "link_offset_rad", 0.0)) if sensors else 0.0,
                sg_gain_counts_per_Nm=sg_gain, damping_Nms_rad=d.damping_Nms_rad))
        noise = float(getattr(sensors, "encoder_noise_counts", 0.3)) if sensors else 0.3
        values = dict(param_values or {})
        aux = int(getattr(sensors, "aux_period_ticks", 10)) if sensors else 10
        if aux > 0:
            values.setdefault("aux_period_ticks", aux)  # the modules' own period (read-only to the host)
        for j, d in enumerate(robot.drives, start=1):  # the arm's identified link friction, unless set
            values.setdefault(f"friction_viscous_Nms_rad_j{j}", d.friction_viscous_link_Nms_rad)
            values.setdefault(f"friction_coulomb_Nm_j{j}", d.friction_coulomb_link_Nm)
        from arm_description import surfaces
        surface = surfaces.sample(robot.surfaces) if getattr(robot, "surfaces", None) else None
        return FirmwareConfig(model=model_robot.model, joints=joints, dt_s=dt_s, command_frames=command_frames,
                              param_values=values, encoder_noise_counts=noise, aux_stream=aux > 0, surface=surface)

    def array(self, attr: str) -> np.ndarray:
        return np.array([getattr(j, attr) for j in self.joints], dtype=float)
