"""What a ground station is shown of a flight stack, and how a gain change reaches it.

:class:`StackTelemetry` is the telemetry source (:class:`mavlink_bridge.gcs.TelemetrySource`) of a
:class:`~flightstack.vehicle.FlightStack`: the attitude and position targets it flies, its
formation references, its UDE estimates, its peer and rejection counters, and its gains. The
ground-station link reads only this, never the flight stack's arrays, so the link serves any
controller that can answer these questions. It is a view: it copies nothing and keeps no state.
"""

from __future__ import annotations

from flightstack.vehicle import FlightStack
from ground.config import Gains


class StackTelemetry:
    """The ground-station view of one flight stack (module docstring)."""

    def __init__(self, fs: FlightStack) -> None:
        self.fs = fs

    @property
    def gains(self) -> Gains:
        return self.fs.gains

    def apply_gains(self, gains: Gains) -> None:
        self.fs.apply_gains(gains)  # bumpless: the flight stack rescales its UDE integrals

    def attitude_target(self) -> tuple[float, float, float, float]:
        """Roll, pitch (the filtered attitude reference), yaw reference [rad] and thrust (0..1 of the maximum)."""
        fs = self.fs
        return (float(fs.eta_ref[0, 0]), float(fs.eta_ref[0, 1]), float(fs.xi_d[0]),
                float(fs.conv[0]) / fs.vehicle.max_thrust_n)  # fmt: skip

    def position_target(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """xi_d and xi_d' ([psi, x, y, z], rad and NED m; per second)."""
        return tuple(map(float, self.fs.xi_d)), tuple(map(float, self.fs.xi_d_dot))

    def formation_reference(self) -> tuple[float, float]:
        """L_d [m] and the formation-yaw reference [rad]: delta_d (vehicle 1), psi_1 (vehicle 2)."""
        return float(self.fs.formation_size[0]), float(self.fs.xi_d[0])

    def ude_estimates(self) -> tuple[float, ...]:
        """The UDE estimates f_hat of psi, x, y, z (rad/s^2, m/s^2) then phi, theta (rad/s^2)."""
        return (*map(float, self.fs.f_hat_xi), *map(float, self.fs.f_hat_eta))

    def peer_state(self) -> tuple[int, bool]:
        """Peer packets missed so far, and whether vehicle 2 holds because vehicle 1's packets stopped."""
        return int(self.fs.peer_missing), bool(self.fs.holding)

    def rejected_measurements(self) -> int:
        """Measurements the flight stack refused (not finite)."""
        return int(self.fs.nan_rejects)
