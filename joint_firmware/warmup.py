"""Call every firmware kernel once with the types it gets at run time, so that `jit.ensure_compiled`
compiles (or loads) them before the first tick instead of inside it."""
from __future__ import annotations

import numpy as np


def warm_firmware() -> None:
    from arm_description import load_builtin
    from .config import FirmwareConfig
    from .core import Firmware

    robot = load_builtin("sea1")
    fw = Firmware(FirmwareConfig.from_description(robot))
    n = fw.n
    theta, q = fw.sensing.angles(np.zeros(n), np.zeros(n))
    fw.estimator.reset(np.concatenate([q, theta]))
    fw.estimator.step(np.concatenate([q, theta]))
    fw.estimator.predict()
    fw.observer.step(q, np.zeros(n), np.zeros(n))
    fw._pd(q, np.zeros(n))
    fw._gravity(q)
