"""A simulated vehicle's state estimate: its own EKF frame and its errors (configs/sim_estimate.toml).

A real autopilot reports LOCAL_POSITION_NED about its own EKF origin, with the errors of its position
source. :class:`EstimateModel` gives a simulated vehicle the same (``ycable offboard`` must reconcile
the frames, :mod:`flightstack.frame`):

* ``source = "mocap"``: motion capture fed to the EKF; the local frame is the plant's (shared by both
  vehicles), white noise of ``mocap.noise_m`` per axis, plus the EKF's own wandering error (a critically
  damped second-order process per axis, 1 sigma ``estimator_sigma_h_m`` / ``_v_m``, autocorrelation
  1/e after ``estimator_corr_s``; its rate is the velocity's error), seeded like the GPS bias, and
  ``estimator_delay_s`` late (the estimate of the state that long ago, as EKF2's output lags);
  ESTIMATOR_STATUS reports ``mocap.accuracy_m``.
  No GPS: no GPS_GLOBAL_ORIGIN or GPS_RAW_INT (REQUEST_MESSAGE of them is DENIED, as on PX4 without GPS).
* ``source = "gps"``: the EKF origin is where the vehicle started (on the ground below its start point),
  as PX4 sets it at its first GPS fix. The GPS error is a bias b(t) per axis, a first-order Gauss-Markov
  process (stationary sigma ``sigma_h_m`` / ``sigma_v_m``, correlation time ``tau_s``), advanced in
  steps of ``step_s`` simulated seconds from a generator seeded by (``seed``, vehicle index): the same
  run gives the same errors. The origin is set from the first fix, so it carries b(0), and the local
  position is ``true - start + b(t) - b(0)``: mapped back through the origin, the vehicle's position
  about the plant origin is wrong by exactly b(t). GPS_GLOBAL_ORIGIN and HOME_POSITION are reported as
  lat/lon/alt about ``plant_origin`` (:func:`ground.geodesy.geodetic_from_ned`); GPS_RAW_INT (fix type,
  satellites, h_acc = sqrt(2) sigma_h, v_acc = sigma_v) and ESTIMATOR_STATUS (the same accuracies,
  absolute-position flags) as PX4 reports them outdoors.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ground.geodesy import geodetic_from_ned
from ground.sim_estimate_config import SimEstimateConfig

# ESTIMATOR_STATUS flags of a healthy EKF with an absolute position (MAVLink ESTIMATOR_STATUS_FLAGS)
ESTIMATOR_HEALTHY_FLAGS = 1 | 2 | 4 | 8 | 16 | 32 | 128 | 256  # attitude, velocity h/v, position rel/abs, pred


class EstimateModel:
    """Vehicle ``index``'s estimate errors and EKF origin, started at ``start_ned_m`` (module docstring)."""

    def __init__(self, cfg: SimEstimateConfig, index: int, start_ned_m: np.ndarray) -> None:
        self.cfg = cfg
        self.gps = cfg.source == "gps"
        self._rng = np.random.default_rng([cfg.seed, index])
        self.sigma = np.array([cfg.gps_sigma_h_m, cfg.gps_sigma_h_m, cfg.gps_sigma_v_m]) if self.gps else np.zeros(3)
        self.bias_ned_m = self.sigma * self._rng.standard_normal(3)  # b(0): stationary from the start
        self._t_s = 0.0
        # the EKF origin: on the ground below the start; with GPS its first fix, so it carries b(0)
        self.origin_plant_ned_m = np.array([start_ned_m[0], start_ned_m[1], 0.0]) if self.gps else np.zeros(3)
        self.origin_bias_ned_m = self.bias_ned_m.copy() if self.gps else np.zeros(3)
        n, e, d = (self.origin_plant_ned_m + self.origin_bias_ned_m).tolist()
        self.origin_geodetic = geodetic_from_ned(n, e, d, *cfg.plant_origin)  # lat deg, lon deg, alt m
        # mocap: the EKF's own error (position, rate), x'' = -2 w x' - w^2 x + q n; autocorrelation
        # (1 + w t) e^(-w t) is 1/e at w t = 2.146; stationary var(x) = q^2 / (4 w^3), var(x') = w^2 var(x)
        self.ekf_sigma = np.array([cfg.mocap_estimator_sigma_h_m] * 2 + [cfg.mocap_estimator_sigma_v_m])
        if self.gps:
            self.ekf_sigma[:] = 0.0
        self._ekf_w = 2.146 / cfg.mocap_estimator_corr_s
        self.ekf_err_ned_m = self.ekf_sigma * self._rng.standard_normal(3)
        self.ekf_rate_ned_m_s = self._ekf_w * self.ekf_sigma * self._rng.standard_normal(3)
        self._ekf_t_s = 0.0
        self._vel = np.zeros(3)
        self._delay_s = 0.0 if self.gps else cfg.mocap_estimator_delay_s
        self._history: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t, position, velocity)
        self._now_s = 0.0
        self.h_acc_m = math.sqrt(2.0) * cfg.gps_sigma_h_m if self.gps else cfg.mocap_accuracy_m
        self.v_acc_m = cfg.gps_sigma_v_m if self.gps else cfg.mocap_accuracy_m
        self._local = np.zeros(3)

    def advance_to(self, t_s: float) -> None:
        """Advance the bias (gps) or the EKF's error (mocap) to simulated time ``t_s`` in whole steps (time
        only moves forward)."""
        if not math.isfinite(t_s):
            return
        self._now_s = max(self._now_s, float(t_s))
        if not self.gps:
            self._advance_ekf_error(t_s)
            return
        step = self.cfg.gps_step_s
        a = math.exp(-step / self.cfg.gps_tau_s)
        w = self.sigma * math.sqrt(1.0 - a * a)
        while self._t_s + step <= t_s + 1e-9:
            self.bias_ned_m[:] = a * self.bias_ned_m + w * self._rng.standard_normal(3)
            self._t_s += step

    def _advance_ekf_error(self, t_s: float) -> None:
        if not self.ekf_sigma.any():
            return
        step, w = self.cfg.mocap_estimator_step_s, self._ekf_w
        q = self.ekf_sigma * math.sqrt(4.0 * w**3)
        x, v = self.ekf_err_ned_m, self.ekf_rate_ned_m_s
        while self._ekf_t_s + step <= t_s + 1e-9:  # semi-implicit Euler (stable for w * step << 1)
            v += step * (-2.0 * w * v - w * w * x) + q * math.sqrt(step) * self._rng.standard_normal(3)
            x += step * v
            self._ekf_t_s += step

    def delayed(self, plant_ned_m: np.ndarray, plant_vel_ned_m_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The plant state ``estimator_delay_s`` ago (the newest sample at least that old; the oldest until
        there is one), given the state now; the same arrays back without a delay."""
        if self._delay_s <= 0:
            return plant_ned_m, plant_vel_ned_m_s
        h = self._history
        h.append((self._now_s, np.array(plant_ned_m, dtype=float), np.array(plant_vel_ned_m_s, dtype=float)))
        cutoff = self._now_s - self._delay_s
        while len(h) > 1 and h[1][0] <= cutoff + 1e-9:
            h.popleft()
        return h[0][1], h[0][2]

    def local_vel_ned_m_s(self, plant_vel_ned_m_s: np.ndarray) -> np.ndarray:
        """The EKF's velocity of a plant velocity (the rate of its position error added; a reused buffer)."""
        self._vel[:] = plant_vel_ned_m_s
        self._vel += self.ekf_rate_ned_m_s
        return self._vel

    def local_ned_m(self, plant_ned_m: np.ndarray) -> np.ndarray:
        """The EKF's local position of a plant-frame position (a reused buffer)."""
        loc = self._local
        loc[:] = plant_ned_m
        loc -= self.origin_plant_ned_m
        if self.gps:
            loc += self.bias_ned_m - self.origin_bias_ned_m
        else:
            loc += self.ekf_err_ned_m
            if self.cfg.mocap_noise_m > 0:
                loc += self.cfg.mocap_noise_m * self._rng.standard_normal(3)
        return loc

    def home_local_ned_m(self, home_plant_ned_m: np.ndarray) -> np.ndarray:
        """The home (a plant-frame point on the ground) in the EKF's local frame, where the EKF believes it is."""
        out = np.array(home_plant_ned_m, dtype=float) - self.origin_plant_ned_m
        return out

    def geodetic_of_local(self, local_ned_m: np.ndarray) -> tuple[float, float, float]:
        """Latitude, longitude [deg], altitude [m] of a point of the EKF's local frame (as the EKF reports it)."""
        n, e, d = (float(c) for c in local_ned_m)
        return geodetic_from_ned(n, e, d, *self.origin_geodetic)
