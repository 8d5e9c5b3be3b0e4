"""Model mismatch: the plant's true vehicle, cable and payload from the values the controllers are told."""

from __future__ import annotations

from dataclasses import replace

from ground.config import VehicleParams
from ground.disturbances import Mismatch


def true_vehicle(told: VehicleParams, m: Mismatch) -> VehicleParams:
    """The parameters the plant integrates: each of vehicle.toml's values times its ``[mismatch]`` factor.

    Both vehicles get the same factors (the plant's kernels hold one vehicle description). The
    controllers keep ``told``; the difference is the uncertainty the UDE has to absorb."""
    if not m.active:
        return told
    r = told.rotor
    return replace(
        told,
        mass_kg=told.mass_kg * m.vehicle_mass,
        inertia_kg_m2=tuple(j * m.inertia for j in told.inertia_kg_m2),  # type: ignore[arg-type]
        drag_coeff_kg_m=told.drag_coeff_kg_m * m.drag,
        payload_mass_kg=told.payload_mass_kg * m.payload_mass,
        lower_cable_m=told.lower_cable_m * m.lower_cable,
        upper_cable_m=told.upper_cable_m * m.upper_cable,
        payload_drag_coeff_kg_m=told.payload_drag_coeff_kg_m * m.payload_drag,
        rotor=replace(r, thrust_coeff=r.thrust_coeff * m.thrust_coeff, torque_coeff=r.torque_coeff * m.torque_coeff),
    )
