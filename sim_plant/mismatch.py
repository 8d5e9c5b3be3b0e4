"""Model mismatch: the plant's true vehicles, cable and payload from the values the controllers are told."""

from __future__ import annotations

from dataclasses import replace

from ground.config import VehicleParams
from ground.disturbances import Mismatch, VehicleFactors


def true_vehicles(told: VehicleParams, m: Mismatch) -> tuple[VehicleParams, VehicleParams]:
    """The parameters the plant integrates for vehicles 1 and 2: each of vehicle.toml's values times its
    ``[mismatch]`` factor, and a vehicle's own factor (``vehicle1`` / ``vehicle2``) on top. The payload and
    the cables are one for both (vehicle 1's entry carries them). The controllers keep ``told``; the
    difference is the uncertainty the UDE has to absorb."""
    if not m.active:
        return told, told
    return _vehicle(told, m, m.vehicle1), _vehicle(told, m, m.vehicle2)


def _vehicle(told: VehicleParams, m: Mismatch, own: VehicleFactors) -> VehicleParams:
    r = told.rotor
    return replace(
        told,
        mass_kg=told.mass_kg * m.vehicle_mass * own.vehicle_mass,
        inertia_kg_m2=tuple(j * m.inertia * own.inertia for j in told.inertia_kg_m2),  # type: ignore[arg-type]
        drag_coeff_kg_m=told.drag_coeff_kg_m * m.drag * own.drag,
        payload_mass_kg=told.payload_mass_kg * m.payload_mass,
        lower_cable_m=told.lower_cable_m * m.lower_cable,
        upper_cable_m=told.upper_cable_m * m.upper_cable,
        payload_drag_coeff_kg_m=told.payload_drag_coeff_kg_m * m.payload_drag,
        rotor=replace(
            r,
            thrust_coeff=r.thrust_coeff * m.thrust_coeff * own.thrust_coeff,
            torque_coeff=r.torque_coeff * m.torque_coeff * own.torque_coeff,
        ),
    )
