"""What the autopilot makes of a commanded acceleration: the model the lag-aware UDE compares against.

Under an autopilot's own attitude loop the acceleration (55)-(58) asks for arrives late: roll and
pitch follow the setpoint with a delay and a second order, the collective thrust with a delay and
the motors' first order (``configs/offboard_gains.toml [model.*]``, measured for PX4 in
docs/px4.md). The UDE (54) integrates what the loop commanded, ``u_t + u_c``, and reads the
difference from the measured velocity as the disturbance; with the lag in between, the lag itself
looks like a disturbance and the estimator fights it, which is what limits the plain UDE's time
constant (docs/offboard.md, "Gains of the offboard path"). The lag-aware UDE integrates instead what
this model says the autopilot has delivered of the commands so far, so that only true disturbances
(cable force, wind, thrust and attitude biases) are left to estimate.

Per xi channel (psi, x, y, z), discretised at the position-loop period with a zero-order hold:
psi passes through (the autopilot flies yaw); x and y: ``exp(-tau_a s) w^2 / (s^2 + 2 zeta w s + w^2)``;
z: ``exp(-tau_t s) / (tau_m s + 1)``. Each delay is a whole number of ticks (rounded, the measured
delay plus half a tick for the position sample's age, plus ``estimate_delay_s``: the estimate the UDE
reads shows the vehicle's motion that much later). The vehicle's linear drag (``drag_per_s``)
is subtracted from x, y, z at the measured velocity: the drag is the vehicle's own damping, known,
so the UDE should neither estimate nor cancel it.
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.loop_gains import second_order_zoh
from ground.offboard_gains import AutopilotModel


def delay_ticks(delay_s: float, dt_s: float) -> int:
    """Ticks of pure delay the model applies: ``delay_s`` plus half a tick, rounded."""
    return max(0, int(math.floor((delay_s + 0.5 * dt_s) / dt_s + 0.5 + 1e-9)))  # 1e-9: 3.4999... is 3.5


class AutopilotResponse:
    """The four channels' delivered acceleration, one tick at a time (module docstring)."""

    def __init__(self, model: AutopilotModel, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        w, z = model.attitude_natural_freq_rad_s, model.attitude_damping
        self.att_a, self.att_b = second_order_zoh(w, z, dt_s)
        tau = model.thrust_time_constant_s
        self.thr_a = math.exp(-dt_s / tau) if tau > 0 else 0.0
        # the measured velocity the UDE compares with lags by the estimate's delay: so must the model
        self.n_att = delay_ticks(model.attitude_delay_s + model.estimate_delay_s, dt_s)
        self.n_thr = delay_ticks(model.thrust_delay_s + model.estimate_delay_s, dt_s)
        self.line = np.zeros((max(self.n_att, self.n_thr) + 1, 4))  # the commands of the last ticks
        self.head = 0
        self.att = np.zeros((2, 2))  # x, y: (acceleration, its rate)
        self.thr = 0.0  # z: delivered acceleration
        self.drag_per_s = model.drag_per_s

    def reset(self, u: np.ndarray | None = None) -> None:
        """Start from steady state at command ``u`` (zero when None)."""
        u0 = np.zeros(4) if u is None else np.asarray(u, dtype=float)
        self.line[:] = u0
        self.att[:, 0] = u0[1:3]
        self.att[:, 1] = 0.0
        self.thr = float(u0[3])

    def step(self, u: np.ndarray, vel_ned_m_s: np.ndarray, out: np.ndarray) -> None:
        """Take this tick's command ``u`` (xi order) and the measured velocity; write into ``out`` the
        acceleration expected over this tick (delivered command less the drag)."""
        n = self.line.shape[0]
        self.head = (self.head + 1) % n
        self.line[self.head] = u
        u_att = self.line[(self.head - self.n_att) % n]
        u_thr = self.line[(self.head - self.n_thr) % n]
        out[0] = u[0]
        for i in range(2):
            out[1 + i] = self.att[i, 0]
            y, dy = self.att[i]
            self.att[i, 0] = self.att_a[0, 0] * y + self.att_a[0, 1] * dy + self.att_b[0] * u_att[1 + i]
            self.att[i, 1] = self.att_a[1, 0] * y + self.att_a[1, 1] * dy + self.att_b[1] * u_att[1 + i]
        out[3] = self.thr
        self.thr = self.thr_a * self.thr + (1.0 - self.thr_a) * float(u_thr[3])
        for k in range(3):
            out[1 + k] -= self.drag_per_s * float(vel_ned_m_s[k])
