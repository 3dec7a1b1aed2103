"""The velocity estimator's steady-state Kalman gain: designed by filterpy, equal to the solution of the
discrete algebraic Riccati equation, and kept beside the compiled kernels so that a later start does
not import filterpy (and scipy.stats) again, without ever serving another design's gain."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from joint_firmware import estimator

ROOT = Path(__file__).resolve().parent.parent
DT, PSD = 1e-3, 1000.0


def _dare_gain(dt_s: float, jerk_psd: float, meas_var: float) -> np.ndarray:
    """K = P H^T (H P H^T + R)^-1 with P the a-priori covariance solving the filtering DARE."""
    from filterpy.common import Q_discrete_white_noise
    F = np.array([[1.0, dt_s, 0.5 * dt_s ** 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0]])
    Q = Q_discrete_white_noise(dim=3, dt=dt_s, var=jerk_psd * dt_s)
    P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, np.array([[meas_var]]))
    return (P @ H.T / (H @ P @ H.T + meas_var))[:, 0]


@pytest.mark.parametrize("meas_var", [6.2e-12, 3.7e-9, 1e-6])
def test_the_designed_gain_solves_the_riccati_equation(meas_var):
    k = estimator.steady_state_gain(DT, PSD, meas_var, cache=None)
    np.testing.assert_allclose(k, _dare_gain(DT, PSD, meas_var), rtol=1e-9)
    # and the filter it gives is stable: the error dynamics (I - K H) F have every pole inside the unit circle
    F = np.array([[1.0, DT, 0.5 * DT ** 2], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    assert max(abs(np.linalg.eigvals(F - np.outer(k, [1.0, 0.0, 0.0]) @ F))) < 1.0


def test_a_cached_gain_is_the_designed_one_bit_for_bit_and_a_damaged_cache_is_designed_again(tmp_path):
    cache = tmp_path / "kalman_gains.json"
    designed = estimator.steady_state_gain(DT, PSD, 3.7e-9, cache=None)
    first = estimator.steady_state_gain(DT, PSD, 3.7e-9, cache=cache)
    assert cache.exists() and len(json.loads(cache.read_text())) == 1
    again = estimator.steady_state_gain(DT, PSD, 3.7e-9, cache=cache)
    assert first.tobytes() == designed.tobytes() == again.tobytes()
    # another input is another design, beside the first
    other = estimator.steady_state_gain(DT, PSD, 1e-6, cache=cache)
    assert other[0] != first[0] and len(json.loads(cache.read_text())) == 2
    # a damaged file (cut off, or not a table of gains) costs a design, never a wrong gain or an error
    for junk in ('{"x": [1.0', '[1, 2, 3]', "not json"):
        cache.write_text(junk)
        assert estimator.steady_state_gain(DT, PSD, 3.7e-9, cache=cache).tobytes() == designed.tobytes()
    key = next(iter(json.loads(cache.read_text())))
    cache.write_text(json.dumps({key: [1.0, "2", 3.0]}))  # an entry of the wrong kind
    assert estimator.steady_state_gain(DT, PSD, 3.7e-9, cache=cache).tobytes() == designed.tobytes()


START = """
import sys
from hil_sim import scenario
from hil_sim.loop import firmware_config
from joint_firmware.core import Firmware
fw = Firmware(firmware_config(scenario.load("hand_impact", {NOISE})))
print("filterpy" in sys.modules, fw.estimator.K.tobytes().hex())
"""


def _start(cache_dir: Path, noise: str | None) -> tuple[bool, str]:
    env = dict(os.environ, JCS_CACHE_DIR=str(cache_dir), PYTHONPATH=str(ROOT))
    code = START.replace("{NOISE}", "{}" if noise is None else f"{{'sensors.encoder_noise_counts': '{noise}'}}")
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    imported, k = p.stdout.split()
    return imported == "True", k


def test_a_later_start_takes_the_gains_from_the_cache_without_importing_filterpy(tmp_path):
    """GIVEN an empty cache WHEN a firmware core is configured twice, then with another encoder noise
    THEN the first designs (filterpy imported), the second reads the same gains back (filterpy never
    imported), and the changed noise is a new design."""
    first = _start(tmp_path, None)
    second = _start(tmp_path, None)
    changed = _start(tmp_path, "0.7")
    assert first[0] is True and second[0] is False and second[1] == first[1]
    assert changed[0] is True and changed[1] != first[1]
