"""Vehicle 1's global reference from an offboard stream (SET_POSITION_TARGET_LOCAL_NED), pure logic.

An offboard companion streams setpoints; each one defines, from its arrival time t0, a local
polynomial per axis: p(t) = p0 + v (t - t0) + a (t - t0)^2 / 2, where p0 is the setpoint's position
(or, if the type_mask ignores it, the reference's value at t0 so nothing jumps), v and a its velocity
and acceleration (0 if ignored); yaw likewise with yaw and yaw rate. Without a stream, or when it
goes stale (no setpoint for ``timeout_s``), the reference freezes where it is (v = a = 0). The
formation size L_d still comes from the onboard trajectory (a formation command, not a setpoint).
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.trajectory import Trajectory
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CH_Z

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (MAVLink POSITION_TARGET_TYPEMASK)
IGNORE_X, IGNORE_Y, IGNORE_Z = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE_SETPOINT = 512
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048
_AXES = (
    (CH_X, IGNORE_X, IGNORE_VX, IGNORE_AX),
    (CH_Y, IGNORE_Y, IGNORE_VY, IGNORE_AY),
    (CH_Z, IGNORE_Z, IGNORE_VZ, IGNORE_AZ),
)


class ExternalReference:
    """A Trajectory-compatible reference (``sample(t) -> (5, 3)``) driven by offboard setpoints."""

    def __init__(self, onboard: Trajectory, timeout_s: float = 0.5) -> None:
        self.onboard = onboard
        self.timeout_s = timeout_s
        self.out = np.zeros((5, 3))
        self._coef = np.zeros((4, 3))  # per channel x, y, z, yaw: p0, v, a
        self._t0 = 0.0
        self._last_rx_s = -math.inf
        self.active = False
        self.accepted = 0
        self.rejected = 0

    def update(
        self,
        t_s: float,
        type_mask: int,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        acc: tuple[float, float, float],
        yaw: float,
        yaw_rate: float,
    ) -> bool:
        """Take a setpoint received at t_s; False (and nothing changes) if it is unusable."""
        if type_mask & FORCE_SETPOINT:
            self.rejected += 1  # force setpoints are not supported by this position loop
            return False
        used = []
        for k, (_, ip, iv, ia) in enumerate(_AXES):
            used += [(pos[k], ip), (vel[k], iv), (acc[k], ia)]
        used += [(yaw, IGNORE_YAW), (yaw_rate, IGNORE_YAW_RATE)]
        if any(not (type_mask & bit) and not math.isfinite(v) for v, bit in used):
            self.rejected += 1
            return False
        current = self.sample(t_s).copy()
        for k, (ch, ip, iv, ia) in enumerate(_AXES):
            self._coef[k, 0] = current[ch, 0] if type_mask & ip else pos[k]
            self._coef[k, 1] = 0.0 if type_mask & iv else vel[k]
            self._coef[k, 2] = 0.0 if type_mask & ia else acc[k]
        self._coef[3, 0] = current[CH_YAW, 0] if type_mask & IGNORE_YAW else yaw
        self._coef[3, 1] = 0.0 if type_mask & IGNORE_YAW_RATE else yaw_rate
        self._coef[3, 2] = 0.0
        self._t0 = t_s
        self._last_rx_s = t_s
        self.active = True
        self.accepted += 1
        return True

    def sample(self, t_s: float) -> np.ndarray:
        onboard = self.onboard.sample(t_s)
        if not self.active:
            return onboard
        out = self.out
        out[CH_L] = onboard[CH_L]
        # a stale stream freezes the reference at the point it had reached when it went stale
        dt = min(t_s, self._last_rx_s + self.timeout_s) - self._t0
        stale = t_s > self._last_rx_s + self.timeout_s
        for k, ch in enumerate((CH_X, CH_Y, CH_Z, CH_YAW)):
            p0, v, a = self._coef[k]
            out[ch, 0] = p0 + v * dt + 0.5 * a * dt * dt
            out[ch, 1] = 0.0 if stale else v + a * dt
            out[ch, 2] = 0.0 if stale else a
        return out

    @property
    def spec(self) -> object:
        return self.onboard.spec
