"""The simulated autopilots' motor stage: a first-order lag topped up over the plant's own rotor lag, then
the plant's speed command (one place for the PX4 and the ArduCopter stand-in).

The autopilot allocates thrust fractions u in [0, 1]; the vehicle's motors answer with a time constant
(SIH_T_TAU for PX4, ``motor_tau_s`` for ArduCopter). The plant's rotors already lag by their own
time constant, so this stage adds the difference (the sum of two first-order lags' time constants is
the composite's). Our rotors' thrust goes with speed squared, the autopilots' normalized thrust is
linear in u (a fitted thrust curve): the plant is sent sqrt(u).
"""

from __future__ import annotations

import math

import numpy as np

from ground.config import VehicleParams


class MotorOutput:
    """Thrust fractions -> lagged thrust fractions ``u_motor`` -> the plant's rotor-speed commands."""

    def __init__(self, vehicle: VehicleParams, total_tau_s: float, dt_s: float) -> None:
        plant_tau = 0.0 if vehicle.rotor.ideal else vehicle.rotor.time_constant_s
        self.tau_s = max(total_tau_s - plant_tau, 0.0)
        self.alpha = 1.0 if self.tau_s == 0.0 else 1.0 - math.exp(-dt_s / self.tau_s)
        self.u_motor = np.zeros(4)

    def reset(self, thrust: float) -> None:
        self.u_motor[:] = thrust

    def step(self, u: np.ndarray) -> None:
        """One tick of the lag towards the allocated fractions ``u``."""
        self.u_motor += self.alpha * (u - self.u_motor)

    def plant_commands(self, out: np.ndarray) -> None:
        """The plant's normalized rotor-speed commands: sqrt of the thrust fractions (thrust ~ speed^2)."""
        np.sqrt(np.clip(self.u_motor, 0.0, 1.0), out=out)
