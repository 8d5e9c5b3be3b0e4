"""Tests of :mod:`ground.px4_airframe` (our airframe as PX4 parameters) and of the validation of its config and of
configs/px4_sim.toml: the hover thrust, PX4's control-allocation effectiveness rebuilt from the CA_* parameters
against the plant's allocation matrix, the scaled rate gains, and config errors naming file and key."""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ground.airframe import allocation_matrix
from ground.config import RotorParams, VehicleParams, load_vehicle
from ground.config_file import CONFIG_DIR, ConfigError
from ground.px4_airframe import geometry_params, hover_thrust, load_px4_airframe, roll_authority_rad_s2
from ground.px4_sim_config import load_px4_sim

AIRFRAME_TOML = CONFIG_DIR / "px4_airframe.toml"
SIM_TOML = CONFIG_DIR / "px4_sim.toml"
# PX4 v1.16's defaults of the multicopter rate-loop gains (src/modules/mc_rate_control/mc_rate_control_params.c)
PX4_RATE_DEFAULTS = {
    "MC_ROLLRATE_P": 0.15,
    "MC_ROLLRATE_I": 0.2,
    "MC_ROLLRATE_D": 0.003,
    "MC_PITCHRATE_P": 0.15,
    "MC_PITCHRATE_I": 0.2,
    "MC_PITCHRATE_D": 0.003,
}


def vehicles() -> list[VehicleParams]:
    """The repo's vehicle and a heavier, differently built one (so a formula cannot match by coincidence)."""
    v = load_vehicle()
    other = replace(
        v,
        mass_kg=1.7,
        payload_mass_kg=0.4,
        inertia_kg_m2=(0.02, 0.025, 0.04),
        rotor=RotorParams(arm_length_m=0.23, thrust_coeff=8.0e-6, torque_coeff=1.6e-7, max_speed_rad_s=1100.0),
    )
    return [v, other]


def px4_effectiveness(p: dict[str, float]) -> np.ndarray:
    """PX4's ActuatorEffectivenessRotors from the CA_* parameters: rotor i at (PX, PY, 0), thrust axis -z body,
    force CT u along it, moment CT (r x axis) - CT KM axis; rows (Mx, My, Mz, Fx, Fy, Fz), one column per motor."""
    axis = np.array([0.0, 0.0, -1.0])
    cols = []
    for i in range(int(p["CA_ROTOR_COUNT"])):
        r = np.array([p[f"CA_ROTOR{i}_PX"], p[f"CA_ROTOR{i}_PY"], 0.0])
        ct, km = p[f"CA_ROTOR{i}_CT"], p[f"CA_ROTOR{i}_KM"]
        moment = ct * np.cross(r, axis) - ct * km * axis
        cols.append(np.concatenate([moment, ct * axis]))
    return np.array(cols).T


# -- derived parameters -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("vehicle", vehicles())
def test_hover_thrust_holds_vehicle_and_half_payload(vehicle: VehicleParams) -> None:
    """MPC_THR_HOVER times the full collective thrust 4 k_f w_max^2 is the weight of one quadrotor and half the
    payload (each vehicle carries half), and the parameter is that value to its 4 decimals."""
    r = vehicle.rotor
    weight = (vehicle.mass_kg + vehicle.payload_mass_kg / 2.0) * vehicle.gravity_m_s2
    assert hover_thrust(vehicle) * 4.0 * r.thrust_coeff * r.max_speed_rad_s**2 == pytest.approx(weight, rel=1e-12)
    assert geometry_params(vehicle)["MPC_THR_HOVER"] == pytest.approx(hover_thrust(vehicle), abs=5e-5)


def test_rotor_layout_is_px4_quad_x() -> None:
    """PX4's quad-X order: motor 1 (CA_ROTOR0) front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW;
    PX (forward) and PY (right) in FRD, KM positive for a CCW rotor."""
    v = load_vehicle()
    p = geometry_params(v)
    expected = [(+1, +1, +1), (-1, -1, +1), (+1, -1, -1), (-1, +1, -1)]  # sign of PX, PY, KM
    arm = v.rotor.arm_length_m / math.sqrt(2.0)
    for i, (sx, sy, sk) in enumerate(expected):
        assert p[f"CA_ROTOR{i}_PX"] == pytest.approx(sx * arm, abs=1e-5)
        assert p[f"CA_ROTOR{i}_PY"] == pytest.approx(sy * arm, abs=1e-5)
        assert p[f"CA_ROTOR{i}_KM"] == pytest.approx(sk * v.rotor.torque_coeff / v.rotor.thrust_coeff, abs=1e-5)
        assert p[f"CA_ROTOR{i}_CT"] == pytest.approx(v.rotor.max_rotor_thrust_n, abs=1e-4)
    assert p["CA_ROTOR_COUNT"] == 4 and p["THR_MDL_FAC"] == 1.0


@pytest.mark.parametrize("vehicle", vehicles())
def test_px4_effectiveness_matches_plant_allocation(vehicle: VehicleParams) -> None:
    """PX4's allocation, rebuilt from our CA_* parameters, equals the plant's allocation matrix column by column up
    to the common factor CT (PX4 commands a thrust fraction, the plant a thrust in N): roll, pitch, yaw moments
    and the thrust (PX4's -Fz), so PX4 and the plant agree on which motor does what. rtol 1e-3: 5-decimal rounding."""
    p = geometry_params(vehicle)
    b = px4_effectiveness(p)
    a = allocation_matrix(vehicle.rotor)  # rows F, tau_x, tau_y, tau_z
    np.testing.assert_allclose(b[3:5], 0.0, atol=1e-12)  # no lateral force
    rebuilt = np.vstack([-b[5], b[0], b[1], b[2]])
    factor = rebuilt[0, 0] / a[0, 0]
    assert factor == pytest.approx(vehicle.rotor.max_rotor_thrust_n, rel=1e-3)
    for j in range(4):
        np.testing.assert_allclose(rebuilt[:, j] / factor, a[:, j], rtol=1e-3, err_msg=f"motor {j + 1}")


def test_rate_gains_scaled_by_torque_authority() -> None:
    """The six rate gains are PX4's defaults times reference_authority / roll authority, where the roll authority
    is the largest roll acceleration: the rotors on one side at full thrust, the others off, over J_x."""
    v = load_vehicle()
    ref = tomllib.loads(AIRFRAME_TOML.read_text())["rate_gains"]["reference_authority_rad_s2"]
    a = allocation_matrix(v.rotor)
    authority = float(np.sum(np.clip(a[1], 0.0, None))) * v.rotor.max_rotor_thrust_n / v.inertia_kg_m2[0]
    assert roll_authority_rad_s2(v) == pytest.approx(authority, rel=1e-12)
    params = load_px4_airframe(v)
    for name, default in PX4_RATE_DEFAULTS.items():
        assert params[name] == pytest.approx(default * ref / authority, abs=5e-6), name
    assert params["MC_ROLLRATE_P"] < PX4_RATE_DEFAULTS["MC_ROLLRATE_P"]  # ours has more authority than PX4's SIH
    # and the file's own [params] and the derived geometry are all there
    assert params["PWM_MAIN_FUNC5"] == 430 and params["MPC_THR_HOVER"] == geometry_params(v)["MPC_THR_HOVER"]


# -- config errors --------------------------------------------------------------------------------------------------


def variant(tmp_path: Path, source: Path, old: str, new: str) -> Path:
    """A copy of ``source`` in tmp_path with the one line matching ``old`` (a regex) replaced by ``new``."""
    text = source.read_text()
    pattern = re.compile(old, re.MULTILINE)
    assert len(pattern.findall(text)) == 1, old
    path = tmp_path / source.name
    path.write_text(pattern.sub(new, text))
    return path


def config_error(load: Callable[[Path], object], path: Path) -> ConfigError:
    """The ConfigError ``load(path)`` raises, checked to name the file and the key."""
    with pytest.raises(ConfigError) as info:
        load(path)
    err = info.value
    assert err.file == str(path)
    assert str(path) in str(err) and err.key in str(err)
    return err


def test_airframe_variant_helper_loads_unchanged(tmp_path: Path) -> None:
    """A copy with a no-op edit loads like the repo file: the error tests below fail for their edit alone."""
    path = variant(tmp_path, AIRFRAME_TOML, r"^PD_GRIPPER_TO = 0\.5", "PD_GRIPPER_TO = 0.5")
    v = load_vehicle()
    assert load_px4_airframe(v, path) == load_px4_airframe(v)
    sim = variant(tmp_path, SIM_TOML, r"^accel_noise_density = ([0-9.e+-]+)", r"accel_noise_density = \1")
    assert load_px4_sim(sim) == load_px4_sim()


def test_airframe_rejects_lower_case_parameter(tmp_path: Path) -> None:
    """A lower-case name in [params] is no PX4 parameter (PX4 would not know it): refused, naming params.<name>."""
    path = variant(tmp_path, AIRFRAME_TOML, r"^PD_GRIPPER_TO = ", "pd_gripper_to = ")
    err = config_error(lambda p: load_px4_airframe(load_vehicle(), p), path)
    assert err.key == "params.pd_gripper_to"


def test_airframe_rejects_unknown_rate_gains_key(tmp_path: Path) -> None:
    """A misspelt key in [rate_gains] is refused, not ignored (the gains would silently keep their defaults)."""
    path = variant(tmp_path, AIRFRAME_TOML, r"^\[rate_gains\]$", "[rate_gains]\nreference_authority = 80.0")
    err = config_error(lambda p: load_px4_airframe(load_vehicle(), p), path)
    assert err.key == "rate_gains.reference_authority"


def test_sim_rejects_negative_noise_density(tmp_path: Path) -> None:
    """A negative accelerometer noise density is meaningless and refused, naming imu.accel_noise_density."""
    path = variant(tmp_path, SIM_TOML, r"^accel_noise_density = [0-9.e+-]+", "accel_noise_density = -0.004")
    err = config_error(load_px4_sim, path)
    assert err.key == "imu.accel_noise_density"


def test_sim_rejects_unknown_key(tmp_path: Path) -> None:
    """A misspelt key in [gps] is refused, naming gps.<key>, instead of leaving the real key at its default."""
    path = variant(tmp_path, SIM_TOML, r"^\[gps\]", "[gps]\nsigma_hor_m = 1.0\n#")
    err = config_error(load_px4_sim, path)
    assert err.key == "gps.sigma_hor_m"
