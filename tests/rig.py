"""Test rig: a real Firmware fed by the real emulated joint electronics at chosen true angles.

No plant: the arm stands where the test puts it. A static arm with spring
deflection theta - q = K^-1 (g(q) - tau_ext) is in equilibrium under an external
torque tau_ext, which the observer must then report.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from arm_description import load_builtin
from hil_sim.electronics import JointElectronics, SensorSettings
from joint_firmware import protocol
from joint_firmware.config import FirmwareConfig
from joint_firmware.core import Firmware
from joint_firmware.protocol import State

READY_Q = np.deg2rad([0, -45, 0, -135, 0, 90, 45])


class Rig:
    def __init__(self, robot: str = "lwr7", params: dict | None = None, command_frames: str = "classic",
                 sensors: SensorSettings | None = None, q=None):
        self.robot = load_builtin(robot)
        self.n = self.robot.n
        self.sensors = sensors or SensorSettings(encoder_noise_counts=0.0, sg_noise_counts=0.0,
                                                 sg_gain_drift_per_K=0.0)
        self.elec = JointElectronics(self.robot, self.sensors, seed=0)
        self.cfg = FirmwareConfig.from_description(self.robot, self.sensors, command_frames=command_frames,
                                                   param_values=params or {})
        self.fw = Firmware(self.cfg)
        self.k = 0
        self.K = self.robot.array("stiffness_Nm_rad")
        self.model = self.robot.model
        self.data = self.model.createData()
        self.pending: list = []
        self.set_pose(READY_Q[: self.n] if q is None else np.asarray(q, float))

    def gravity(self, q) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, float)).copy()

    def set_pose(self, q, tau_ext=None) -> None:
        """Hold the arm at q in equilibrium with an external torque tau_ext (default none)."""
        self.q = np.asarray(q, float)
        ext = np.zeros(self.n) if tau_ext is None else np.asarray(tau_ext, float)
        self.theta = self.q + (self.gravity(self.q) - ext) / self.K

    def send(self, *msgs) -> None:
        self.pending.extend(msgs)

    def sensor_frames(self) -> list:
        t = self.k * self.cfg.dt_s
        return self.elec.on_sync(t, self.q, self.theta, np.zeros(self.n), np.zeros(self.n))

    def tick(self, frames=None, extra=()) -> list:
        rx = (self.sensor_frames() if frames is None else list(frames)) + self.pending + list(extra)
        self.pending = []
        tx = self.fw.step(rx, self.k)
        for m in tx:
            self.elec.on_frame(m)
        self.elec.end_cycle(self.cfg.dt_s)
        self.k += 1
        self.last_tx = tx
        return tx

    def run(self, ticks: int) -> list:
        tx = []
        for _ in range(ticks):
            tx = self.tick()
        return tx

    def to_operational(self) -> None:
        from host_tools import builders
        self.run(3)
        assert self.fw.state is State.DISABLED, self.fw.state
        self.send(builders.enable(0))
        self.run(2)
        assert self.fw.state is State.OPERATIONAL, self.fw.state

    @staticmethod
    def decoded(tx, name: str) -> list[dict]:
        out = []
        for m in tx:
            c = protocol.CODECS_BY_ID.get(m.arbitration_id)
            if c is not None and c.name == name:
                out.append(c.decode(m.data))
        return out

    def commands(self, tx=None) -> tuple[np.ndarray, list[int], list[int]]:
        """Decoded torque commands (classic frames): (tau, enable bits, brake bits)."""
        tx = self.last_tx if tx is None else tx
        tau, en, br = np.zeros(self.n), [0] * self.n, [0] * self.n
        for j in range(self.n):
            (v,) = self.decoded(tx, f"JOINT_CMD_{j + 1}")
            tau[j], en[j], br[j] = v["TAU_CMD"], v["ENABLE"], v["BRAKE"]
        return tau, en, br

    def response(self, tx=None, name: str = "HOST_RESP") -> dict:
        tx = self.last_tx if tx is None else tx
        (v,) = self.decoded(tx, name)
        return v
