"""Velocity and acceleration estimates from encoder positions: a Kalman filter in steady state.

Per measured angle (q and theta of every joint) a constant-acceleration model
[angle, rate, acceleration] driven by white jerk, measured in angle only. The
filter is built with filterpy at configuration and run until its covariance
converges; at run time only the fixed gain is applied (the steady-state form an
MCU would run):  x = F x;  x += K_ss (z - x[0])  (the compiled kernels.estimator_step).

The designed gains are kept beside the compiled kernels (kalman_gains.json in the
kernel cache directory, keyed by this file's source, filterpy's version and the
design's inputs): importing filterpy pulls in scipy.stats, 0.6 s of every start,
for a design whose answer does not change between runs.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from arm_description import jit

from . import kernels

GAIN_CACHE = Path(jit.CACHE_DIR) / "kalman_gains.json"


def _design_key(dt_s: float, jerk_psd: float, meas_var: float, iterations: int) -> str:
    from importlib.metadata import version
    src = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16]
    return f"{src}|filterpy {version('filterpy')}|{dt_s!r}|{jerk_psd!r}|{meas_var!r}|{iterations}"


def _read_gains(path: Path) -> dict:
    try:
        got = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}  # none yet, or damaged: designed again
    return got if isinstance(got, dict) else {}


def steady_state_gain(dt_s: float, jerk_psd: float, meas_var: float, iterations: int = 20000,
                      cache: Path | None = GAIN_CACHE) -> np.ndarray:
    """Steady-state Kalman gain (3,) of the constant-acceleration model, designed by filterpy (or read
    back from the cache of an earlier design with the same inputs; cache=None: always designed)."""
    key = _design_key(dt_s, jerk_psd, meas_var, iterations) if cache is not None else ""
    if cache is not None:
        k = _read_gains(cache).get(key)
        if isinstance(k, list) and len(k) == 3 and all(isinstance(x, float) for x in k):
            return np.array(k)
    k = _design(dt_s, jerk_psd, meas_var, iterations)
    if cache is not None:
        gains = _read_gains(cache)
        gains[key] = [float(x) for x in k]  # repr round-trips: the same bits come back
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(gains, indent=0), encoding="utf-8")
            os.replace(tmp, cache)  # atomic: a process reading meanwhile sees the old file or the new one
        except OSError:
            pass  # a read-only cache: designed again next time, same answer
    return k


def _design(dt_s: float, jerk_psd: float, meas_var: float, iterations: int) -> np.ndarray:
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, dt_s, 0.5 * dt_s ** 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.Q = Q_discrete_white_noise(dim=3, dt=dt_s, var=jerk_psd * dt_s)  # var per step from the PSD
    kf.R = np.array([[meas_var]])
    kf.P = np.eye(3) * 1.0
    prev = None
    for _ in range(iterations):
        kf.predict()
        kf.update(np.array([0.0]))
        k = kf.K[:, 0].copy()
        if prev is not None and np.allclose(k, prev, rtol=1e-12, atol=0.0):
            break
        prev = k
    return kf.K[:, 0].copy()


class VelocityEstimator:
    """Steady-state Kalman filters for m angles at once (state array of shape (3, m))."""

    def __init__(self, dt_s: float, lsb_rad: np.ndarray, noise_counts: float, jerk_psd: float):
        self.dt = dt_s
        self.F = np.array([[1.0, dt_s, 0.5 * dt_s ** 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
        lsb = np.asarray(lsb_rad, float)
        # quantization (LSB^2/12) plus the expected encoder noise, per angle
        var = lsb ** 2 * (1.0 / 12.0 + noise_counts ** 2)
        gains = {}
        cols = []
        for v in var:
            key = float(v)
            if key not in gains:
                gains[key] = steady_state_gain(dt_s, jerk_psd, key)
            cols.append(gains[key])
        self.K = np.ascontiguousarray(np.array(cols).T)  # (3, m)
        self.x = np.zeros((3, len(var)))
        self._pred = np.zeros(len(var))

    def reset(self, angles: np.ndarray) -> None:
        self.x[:] = 0.0
        self.x[0] = angles

    def step(self, z: np.ndarray) -> np.ndarray:
        """One tick: predict and correct with measured angles z (m,), in place. Returns the state (3, m)."""
        kernels.estimator_step(self.F, self.K, self.x, np.ascontiguousarray(z, dtype=float))
        return self.x

    def predict(self) -> np.ndarray:
        """The angles one tick ahead without a measurement (m,), state unchanged."""
        kernels.estimator_predict(self.F, self.x, self._pred)
        return self._pred.copy()

    @staticmethod
    def bandwidth_hz(dt_s: float, k: np.ndarray) -> float:
        """-3 dB bandwidth of the position loop, from the steady-state gain (for the docs)."""
        f = np.logspace(-1, math.log10(0.5 / dt_s), 2000)
        F = np.array([[1.0, dt_s, 0.5 * dt_s ** 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
        A = F - np.outer(k, [1.0, 0.0, 0.0]) @ F
        for fi in f:
            zi = np.exp(1j * 2 * math.pi * fi * dt_s)
            h = np.array([1.0, 0.0, 0.0]) @ np.linalg.solve(zi * np.eye(3) - A, k * zi)
            if abs(h) < 1 / math.sqrt(2):
                return float(fi)
        return float(f[-1])
