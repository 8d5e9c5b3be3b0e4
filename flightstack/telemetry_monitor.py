"""An autopilot's state estimate, checked sample by sample before the position loop sees it (pure).

``ycable offboard`` feeds every LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ODOMETRY it receives
(as plain numbers, with its own receive time) and reads back one :class:`Measurements` and a
health verdict per tick (positions in the formation frame: ``fill`` adds the EKF origin's offset,
:mod:`flightstack.frame`). Checks:

* a sample with a NaN/inf, or a quaternion far from unit norm, is rejected (the last good one stays);
* a position further than ``max_jump_m`` from the last good one advanced by its velocity is
  rejected as a jump; ``max_bad`` rejections in a row make the stream unhealthy (an estimator reset
  or a glitching source: not something to fly a formation on). The verdict is latched for
  ``stale_timeout_s`` after the run's last bad sample: a burst that arrives and ends between two
  control ticks (a buffered serial link) is still seen by the next tick's ``health``;
* staleness: no accepted position or attitude for ``stale_timeout_s`` (receive time);
* rate: each requested stream must deliver at least ``min_rate_fraction`` of its requested rate over
  the last ``rate_window_s`` (checked once a full window has passed since its first sample).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from flightstack.frame import FormationFrame
from flightstack.vehicle import Measurements
from ground.kinematics import euler_from_quat, rot_body_to_ned

QUAT_NORM_TOL = 0.1  # |q| outside 1 +- this is corrupt, not rounding
POSITION = "LOCAL_POSITION_NED"
ATTITUDE = "ATTITUDE_QUATERNION"
ODOMETRY = "ODOMETRY"
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12


class TelemetryMonitor:
    """State estimate of one vehicle from its telemetry, with health checks (module docstring)."""

    def __init__(
        self,
        requested_hz: dict[str, float],
        stale_timeout_s: float,
        rate_window_s: float,
        min_rate_fraction: float,
        max_jump_m: float,
        max_bad: int,
    ) -> None:
        self.requested_hz = dict(requested_hz)
        self.stale_timeout_s = stale_timeout_s
        self.rate_window_s = rate_window_s
        self.min_rate_fraction = min_rate_fraction
        self.max_jump_m = max_jump_m
        self.max_bad = max_bad
        self.pos_ned_m = np.zeros(3)
        self.vel_ned_m_s = np.zeros(3)
        self.euler_rad = np.zeros(3)
        self.omega_b_rad_s = np.zeros(3)
        self.pos_rx_s = -math.inf  # receive time of the last accepted position
        self.att_rx_s = -math.inf
        self.pos_boot_s = math.nan  # the vehicle's time_boot of the last accepted position
        self.bad_in_row = {"position": 0, "attitude": 0}  # consecutive rejections per kind of sample
        self._bad_run: dict[str, tuple[int, float]] = {}  # kind -> (length, rx time of its last sample)
        self.counts = dict.fromkeys(("accepted", "non_finite", "bad_quaternion", "jump", "bad_frame"), 0)
        self._arrivals: dict[str, deque[float]] = {name: deque() for name in (POSITION, ATTITUDE, ODOMETRY)}
        self._first_rx: dict[str, float] = {}
        self._rot = np.zeros((3, 3))
        self.frame: FormationFrame | None = None  # set by the offboard controller: the EKF -> formation mapping

    # --- samples ------------------------------------------------------------------------------------
    def on_position(self, rx_s: float, boot_s: float, pos: tuple[float, ...], vel: tuple[float, ...]) -> bool:
        """A LOCAL_POSITION_NED sample; False if rejected."""
        self._arrived(POSITION, rx_s)
        return self._position(rx_s, boot_s, pos, vel)

    def on_attitude(self, rx_s: float, q: tuple[float, ...], rates: tuple[float, ...]) -> bool:
        """An ATTITUDE_QUATERNION sample (q = w, x, y, z, body rates p, q, r); False if rejected."""
        self._arrived(ATTITUDE, rx_s)
        return self._attitude(rx_s, q, rates)

    def on_odometry(
        self,
        rx_s: float,
        boot_s: float,
        frame: int,
        child_frame: int,
        pos: tuple[float, ...],
        q: tuple[float, ...],
        vel: tuple[float, ...],
        rates: tuple[float, ...],
    ) -> bool:
        """An ODOMETRY sample: pose in the local NED frame, velocity in it or in the body frame (FRD).

        MAV_FRAME_LOCAL_FRD is refused: it is earth-fixed but turned by the vehicle's heading at its
        origin, a turn the message does not carry, so its x, y (and velocity) are not NED.
        """
        self._arrived(ODOMETRY, rx_s)
        if frame != MAV_FRAME_LOCAL_NED or child_frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD):
            self.counts["bad_frame"] += 1
            return False
        if not self._attitude(rx_s, q, rates):
            return False
        v = tuple(vel)
        if child_frame == MAV_FRAME_BODY_FRD and all(math.isfinite(c) for c in v):
            rot_body_to_ned(*map(float, self.euler_rad), self._rot)
            v = tuple(float(c) for c in self._rot @ np.array(v))
        return self._position(rx_s, boot_s, pos, v)

    # --- verdict ------------------------------------------------------------------------------------
    def health(self, now_s: float) -> tuple[bool, str]:
        """(ok, problem): fresh, at rate, not glitching."""
        if now_s - self.pos_rx_s > self.stale_timeout_s:
            return False, "no position" if self.pos_rx_s == -math.inf else "position stale"
        if now_s - self.att_rx_s > self.stale_timeout_s:
            return False, "no attitude" if self.att_rx_s == -math.inf else "attitude stale"
        for kind, (n, last_rx_s) in self._bad_run.items():
            if self.bad_in_row[kind] >= self.max_bad or now_s - last_rx_s <= self.stale_timeout_s:
                return False, f"{max(n, self.bad_in_row[kind])} bad {kind} samples in a row"
        for name, hz in self.requested_hz.items():
            rate = self.rate_hz(name, now_s)
            if rate is not None and rate < self.min_rate_fraction * hz:
                return False, f"{name} at {rate:.1f} Hz of {hz:g} requested"
        return True, ""

    def rate_hz(self, name: str, now_s: float) -> float | None:
        """Arrivals per second over the last window, or None before a full window has passed."""
        first = self._first_rx.get(name)
        if first is None or now_s - first < self.rate_window_s:
            return None
        q = self._arrivals[name]
        while q and q[0] < now_s - self.rate_window_s:
            q.popleft()
        return len(q) / self.rate_window_s

    def fill(self, meas: Measurements, t_s: float) -> Measurements:
        """The latest accepted state; the position mapped from the EKF's frame into the formation frame.

        This is the one place the frame mapping is applied (:mod:`flightstack.frame`): ``pos_ned_m`` and
        the checks above stay in the autopilot's own local frame, like its HOME_POSITION.
        """
        meas.t_s = t_s
        meas.pos_ned_m[:] = self.pos_ned_m
        if self.frame is not None:
            meas.pos_ned_m += self.frame.offset_ned_m
        meas.vel_ned_m_s[:] = self.vel_ned_m_s
        meas.euler_rad[:] = self.euler_rad
        meas.omega_b_rad_s[:] = self.omega_b_rad_s
        return meas

    # --- checks -------------------------------------------------------------------------------------
    def _arrived(self, name: str, rx_s: float) -> None:
        """Count an arrival; only the last window is kept (a stream nobody checks must not grow)."""
        self._first_rx.setdefault(name, rx_s)
        q = self._arrivals[name]
        q.append(rx_s)
        while q and q[0] < rx_s - self.rate_window_s:
            q.popleft()

    def _reject(self, kind: str, why: str, rx_s: float) -> bool:
        self.counts[why] += 1
        n = self.bad_in_row[kind] = self.bad_in_row[kind] + 1
        if n >= self.max_bad:
            self._bad_run[kind] = (n, rx_s)  # latched: see the module docstring
        return False

    def _accept(self, kind: str) -> bool:
        self.counts["accepted"] += 1
        self.bad_in_row[kind] = 0
        return True

    def _position(self, rx_s: float, boot_s: float, pos: tuple[float, ...], vel: tuple[float, ...]) -> bool:
        if len(pos) != 3 or len(vel) != 3 or not all(math.isfinite(v) for v in (*pos, *vel)):
            return self._reject("position", "non_finite", rx_s)
        p = np.array(pos, dtype=float)
        if self.pos_rx_s > -math.inf and self.bad_in_row["position"] < self.max_bad:
            predicted = self.pos_ned_m + self.vel_ned_m_s * max(0.0, rx_s - self.pos_rx_s)
            if float(np.linalg.norm(p - predicted)) > self.max_jump_m:
                return self._reject("position", "jump", rx_s)
        # after max_bad rejections in a row the new value is taken as the new baseline (an estimator
        # reset); health() stayed false meanwhile, so the supervisor has already handed back
        self.pos_ned_m[:] = p
        self.vel_ned_m_s[:] = vel
        self.pos_rx_s = rx_s
        self.pos_boot_s = boot_s
        return self._accept("position")

    def _attitude(self, rx_s: float, q: tuple[float, ...], rates: tuple[float, ...]) -> bool:
        if len(q) != 4 or len(rates) != 3 or not all(math.isfinite(v) for v in (*q, *rates)):
            return self._reject("attitude", "non_finite", rx_s)
        n = math.sqrt(sum(v * v for v in q))
        if abs(n - 1.0) > QUAT_NORM_TOL:
            return self._reject("attitude", "bad_quaternion", rx_s)
        self.euler_rad[:] = euler_from_quat(*q)
        self.omega_b_rad_s[:] = rates
        self.att_rx_s = rx_s
        return self._accept("attitude")
