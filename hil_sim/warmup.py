"""Compile (or load from the cache) every kernel of the simulator and the firmware before a run:
`hil-sim run` and `serve` call `ensure()`, which says so on stderr when it is a compile."""
from __future__ import annotations

import numpy as np

from arm_description import jit


def warm_plant() -> None:
    """One tick of a plant with every kind of contact and load, each kernel entry called once."""
    from arm_description import load_builtin
    from .contacts import BodyRegionContact, ForceProfile, LinkPoint, SphereContact, WallContact
    from .iso15066 import REGIONS
    from .plant import FlexibleJointPlant

    robot = load_builtin("sea1")
    pt = LinkPoint(link=1, offset_m=np.array([0.3, 0.0, 0.0]))
    region = next(iter(REGIONS.values()))
    contacts = [WallContact("w", pt, surface_m=np.array([0.0, 0.0, 5.0]), normal=np.array([0.0, 0.0, -1.0])),
                SphereContact("s", pt, center_m=np.array([5.0, 0.0, 0.0]), radius_m=0.1),
                BodyRegionContact("b", pt, region, surface_m=np.array([0.0, 5.0, 0.0]),
                                  normal=np.array([0.0, -1.0, 0.0]))]
    forces = [ForceProfile("j", "step", 0.0, 1.0, joint=1),
              ForceProfile("p", "ramp", 0.0, 1.0, duration_s=0.1, point=pt)]
    plant = FlexibleJointPlant(robot, contacts=contacts, forces=forces)
    plant.set_state(np.zeros(1))
    plant.step(0.001, np.zeros(1), np.zeros(1), 0.0003)
    plant.step(0.001)
    plant.update_truth()
    plant.derivative(0.0, plant.x)
    plant.stability_margins(np.zeros(1), 0.001)
    plant.joint_torques_of_force(1, np.zeros(3), np.ones(3))


def warm_all() -> None:
    from joint_firmware.warmup import warm_firmware
    warm_firmware()
    warm_plant()


def ensure() -> float | None:
    return jit.ensure_compiled(warm_all)
