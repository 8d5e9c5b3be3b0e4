"""Our airframe (configs/vehicle.toml) as PX4 v1.16 parameters, from ``configs/px4_airframe.toml``.

PX4's control allocation needs the rotor geometry (CA_ROTORi_PX/PY), each rotor's moment coefficient
(CA_ROTORi_KM, positive for counter-clockwise rotors) and thrust coefficient (CA_ROTORi_CT), the thrust
model (THR_MDL_FAC) and the hover thrust (MPC_THR_HOVER). All follow from the plant's rotor model:
speed = w_max u, thrust = k_f w^2, so thrust = k_f w_max^2 u^2 (THR_MDL_FAC = 1) and a collective command
T_n gives T_n * 4 k_f w_max^2 of thrust. Each vehicle carries its own weight and half the payload's.
The rate-loop gains are scaled by torque authority (configs/px4_airframe.toml [rate_gains]); the limits
(tilt, thrust range, speeds) are offboard.toml's [limits], which already carry PX4's names.
"""

from __future__ import annotations

import math
from pathlib import Path

from ground.airframe import MOTOR_DIR_X, MOTOR_DIR_Y, MOTOR_YAW_SIGN
from ground.config import VehicleParams
from ground.config_file import CONFIG_DIR, Table, read_toml
from ground.offboard_config import OffboardConfig

PARAM_NAME_MAX = 16


def roll_authority_rad_s2(vehicle: VehicleParams) -> float:
    """The largest roll acceleration: two rotors at full thrust, two at none, over J_x."""
    r = vehicle.rotor
    t_max = r.thrust_coeff * r.max_speed_rad_s**2
    torque = sum(abs(r.arm_length_m * MOTOR_DIR_Y[j]) for j in range(2)) * t_max  # one side full, the other off
    return torque / vehicle.inertia_kg_m2[0]


def hover_thrust(vehicle: VehicleParams) -> float:
    """MPC_THR_HOVER: the collective command that holds the vehicle and half the payload."""
    r = vehicle.rotor
    weight = (vehicle.mass_kg + 0.5 * vehicle.payload_mass_kg) * vehicle.gravity_m_s2
    return weight / (4.0 * r.thrust_coeff * r.max_speed_rad_s**2)


def geometry_params(vehicle: VehicleParams) -> dict[str, float]:
    """CA_* and THR_MDL_FAC of the airframe, MPC_THR_HOVER of the loaded vehicle."""
    r = vehicle.rotor
    out: dict[str, float] = {"CA_ROTOR_COUNT": 4, "THR_MDL_FAC": 1.0, "MPC_THR_HOVER": round(hover_thrust(vehicle), 4)}
    for j in range(4):
        out[f"CA_ROTOR{j}_PX"] = round(r.arm_length_m * float(MOTOR_DIR_X[j]), 5)
        out[f"CA_ROTOR{j}_PY"] = round(r.arm_length_m * float(MOTOR_DIR_Y[j]), 5)
        out[f"CA_ROTOR{j}_KM"] = round(float(MOTOR_YAW_SIGN[j]) * r.torque_coeff / r.thrust_coeff, 5)
        out[f"CA_ROTOR{j}_CT"] = round(r.thrust_coeff * r.max_speed_rad_s**2, 4)
    return out


def limit_params(ocfg: OffboardConfig) -> dict[str, float]:
    """offboard.toml's [limits] for PX4's own loops: the same names, the same meaning (tilt, thrust range,
    speeds), so PX4's take-off, hold and position control stay inside what the offboard path allows."""
    return {
        "MPC_TILTMAX_AIR": round(math.degrees(ocfg.tilt_max_rad), 4),
        "MPC_THR_MIN": ocfg.thrust_min,
        "MPC_THR_MAX": ocfg.thrust_max,
        "MPC_XY_VEL_MAX": ocfg.vel_xy_max_m_s,
        "MPC_Z_VEL_MAX_UP": ocfg.vel_z_max_up_m_s,
        "MPC_Z_VEL_MAX_DN": ocfg.vel_z_max_dn_m_s,
    }


def load_px4_airframe(
    vehicle: VehicleParams, path: str | Path | None = None, ocfg: OffboardConfig | None = None
) -> dict[str, float]:
    """Every parameter PX4 gets for our airframe: the derived ones, the scaled rate gains, the file's [params],
    and (given ``ocfg``) the offboard path's limits."""
    path = Path(path) if path else CONFIG_DIR / "px4_airframe.toml"
    root = Table(read_toml(path), path)
    fixed, rates = root.table("params"), root.table("rate_gains")
    params = geometry_params(vehicle)
    for name in fixed.data:
        if len(name) > PARAM_NAME_MAX or not name.replace("_", "").isalnum() or name != name.upper():
            raise fixed.error(name, "is not a PX4 parameter name (upper case, at most 16 characters)")
        params[name] = fixed.number(name)
    ref = rates.number("reference_authority_rad_s2", gt=0)
    names = rates.raw("scaled")
    defaults = rates.numbers("defaults")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or len(names) != len(defaults):
        raise rates.error("scaled", "must be a list of parameter names, one per entry of defaults")
    scale = ref / roll_authority_rad_s2(vehicle)
    for name, value in zip(names, defaults, strict=True):
        params[name] = round(value * scale, 5)
    for t in (root, fixed, rates):
        t.done()
    if ocfg is not None:
        params.update(limit_params(ocfg))
    if not all(math.isfinite(v) for v in params.values()):
        raise root.error("params", "a derived parameter is not finite (check vehicle.toml)")
    return params
