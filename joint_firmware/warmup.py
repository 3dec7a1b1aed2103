"""Call every firmware kernel once with the types it gets at run time, so that `jit.ensure_compiled`
compiles (or loads) them before the first tick instead of inside it."""
from __future__ import annotations

import numpy as np


def warm_firmware() -> None:
    from arm_description import load_builtin
    from .config import FirmwareConfig
    from .core import Firmware
    from . import kernels
    from .e2e import E2eResult

    robot = load_builtin("sea1")
    fw = Firmware(FirmwareConfig.from_description(robot))
    n = fw.n
    fw.step([], 0)  # the compiled front end, with no frames
    fw.step_rows(0, fw._rx_rows, fw._rx_data, fw._rx_late, 1)  # ... and on rows
    fw.sens_mon[0].accept_counter(0)
    fw.sens_mon[0].report(E2eResult.CRC)
    q = theta = np.zeros(n)
    fw.estimator.reset(np.concatenate([q, theta]))
    fw.estimator.step(np.concatenate([q, theta]))
    fw.estimator.predict()
    fw.observer.step(q, np.zeros(n), np.zeros(n))  # the reset
    fw.observer.step(q, np.zeros(n), np.zeros(n))  # and a step
    fw._pd(q, np.zeros(n))
    fw._gravity(q)
    fw._sense(q, theta)
    fw._encode_commands(np.zeros(n), True, False)
    fw._telemetry()
    fw.detector.step(np.zeros(n), np.ones(n), np.ones(n), 2, 0.5)
    # the flange wrench kernel, called as _cartesian calls it (which returns early while the thresholds are
    # off, the default: without this the first run that sets them would compile in the middle of the loop)
    fm = fw.observer.flat
    kernels.flange_wrench(fm.mi, fm.mf, fw.q, fw.r, *fw._cart_work.arrays[:3], fw._cart_J, fw._cart_A, fw.wrench)
    # the speed limiter (off by default: pfl_region NONE), called as _pfl_scale calls it
    kernels.pfl_scale(fm.mi, fm.mf, q, np.zeros(n) + 0.1, *fw._pfl_work.arrays[:3], fw._pfl_M, fw._pfl_L, fw._pfl_J,
                      fw._pfl_y, 130.0, 1.5e5, 4.4)
    # the identification's fit, called as _identify_tick calls it (only after a detection: without this its
    # first call in a served loop loads it from the cache at the impact, a 7.5 ms tick measured)
    st = fw._id_start
    kernels.identify_link(fm.mi, fm.mf, fw._id_q, fw._id_dq, fw._id_r, 0, fw._id_pts, fw._id_nrm, int(st[0]),
                          int(st[1]), fw.pv["ident_mu"], fw._id_lam(), *fw._id_work.arrays[:3], fw._id_J, fw._id_best[0])
    kernels.point_force_along(fm.mi, fm.mf, fw.q, fw.r, 0, np.zeros(3), np.ones(3), *fw._id_work.arrays[:3], fw._id_J)
    kernels.contact_force(fm.mi, fm.mf, fw._id_q, fw._id_rs, fw._id_rows, np.ones(n), 0, np.zeros(3), np.ones(3),
                          *fw._id_work.arrays[:3], fw._id_J, fw._id_force)
    from .iso15066 import REGIONS
    next(iter(REGIONS.values())).permissible_speed_m_s(5.0)  # a contact's onset (the run's collector, PFL)
    kernels.limit_torque(np.zeros(n), np.zeros(n), np.ones(n), np.ones(n), 0.001, True, False, np.zeros(n))
    fw.traj.sample(0.001)
    # the quiet tick, as step_rows calls it (it stops at once here: no frames), and through step
    fw._quiet_tick(0, fw._rx_rows, fw._rx_data, fw._rx_late, None)
