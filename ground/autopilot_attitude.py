"""Typed parameters of the simulated autopilots' attitude loops, from ``configs/autopilot_attitude.toml``.

Each field is one key of the file, named there as the autopilot names it (``MC_ROLL_P``,
``ATC_RAT_RLL_P``, ...); the field is the same name in lower case. Every key is required, every
value finite and in its range, and an unknown key is an error: a typo must not fall back silently
to a default (errors name the file and the key, :class:`~ground.config_file.ConfigError`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, TypeVar

from ground.config_file import CONFIG_DIR, Table, read_toml

FILE_NAME = "autopilot_attitude.toml"
POS = {"gt": 0.0}  # strictly positive
NONNEG = {"ge": 0.0}


@dataclass(frozen=True)
class Px4AttitudeParams:
    """PX4 v1.16 multicopter attitude + rate control and the SIH airframe its stock gains fly."""

    mc_roll_p: float
    mc_pitch_p: float
    mc_yaw_p: float
    mc_yaw_weight: float
    mc_rollrate_max: float  # deg/s
    mc_pitchrate_max: float
    mc_yawrate_max: float
    mc_rollrate_p: float
    mc_rollrate_i: float
    mc_rollrate_d: float
    mc_rollrate_ff: float
    mc_rollrate_k: float
    mc_rr_int_lim: float
    mc_pitchrate_p: float
    mc_pitchrate_i: float
    mc_pitchrate_d: float
    mc_pitchrate_ff: float
    mc_pitchrate_k: float
    mc_pr_int_lim: float
    mc_yawrate_p: float
    mc_yawrate_i: float
    mc_yawrate_d: float
    mc_yawrate_ff: float
    mc_yawrate_k: float
    mc_yr_int_lim: float
    mc_yaw_tq_cutoff: float  # Hz
    imu_gyro_cutoff: float  # Hz
    imu_dgyro_cutoff: float  # Hz
    loop_rate_hz: float
    setpoint_delay_s: float
    output_delay_s: float
    sih_mass: float
    sih_ixx: float
    sih_iyy: float
    sih_izz: float
    sih_t_max: float
    sih_q_max: float
    sih_l_roll: float
    sih_l_pitch: float
    sih_t_tau: float


@dataclass(frozen=True)
class ArduCopterAttitudeParams:
    """ArduCopter's AC_AttitudeControl_Multi stock defaults (angles in the parameters' cdeg)."""

    atc_ang_rll_p: float
    atc_ang_pit_p: float
    atc_ang_yaw_p: float
    atc_rat_rll_p: float
    atc_rat_rll_i: float
    atc_rat_rll_d: float
    atc_rat_rll_imax: float
    atc_rat_rll_fltt: float
    atc_rat_rll_flte: float
    atc_rat_rll_fltd: float
    atc_rat_pit_p: float
    atc_rat_pit_i: float
    atc_rat_pit_d: float
    atc_rat_pit_imax: float
    atc_rat_pit_fltt: float
    atc_rat_pit_flte: float
    atc_rat_pit_fltd: float
    atc_rat_yaw_p: float
    atc_rat_yaw_i: float
    atc_rat_yaw_d: float
    atc_rat_yaw_imax: float
    atc_rat_yaw_fltt: float
    atc_rat_yaw_flte: float
    atc_rat_yaw_fltd: float
    atc_accel_r_max: float  # cdeg/s^2
    atc_accel_p_max: float
    atc_accel_y_max: float
    atc_input_tc: float  # s
    atc_rate_ff_enab: float
    atc_ang_lim_tc: float
    mot_thst_hover: float
    setpoint_delay_s: float
    motor_tau_s: float


# Ranges beyond "finite": strictly positive, or at most a bound.
_PX4_POSITIVE = {"mc_roll_p", "mc_pitch_p", "mc_yaw_p", "mc_rollrate_max", "mc_pitchrate_max", "mc_yawrate_max",
                 "mc_rollrate_k", "mc_pitchrate_k", "mc_yawrate_k", "imu_gyro_cutoff", "imu_dgyro_cutoff",
                 "mc_yaw_tq_cutoff", "loop_rate_hz", "sih_mass", "sih_ixx", "sih_iyy", "sih_izz", "sih_t_max",
                 "sih_q_max", "sih_l_roll", "sih_l_pitch", "sih_t_tau"}  # fmt: skip
_ARDU_POSITIVE = {"atc_ang_rll_p", "atc_ang_pit_p", "atc_ang_yaw_p", "atc_accel_r_max", "atc_accel_p_max",
                  "atc_accel_y_max", "mot_thst_hover", "motor_tau_s"}  # fmt: skip

T = TypeVar("T")


def _toml_key(name: str) -> str:
    """The file's key of a field: the autopilot's parameter name in upper case, our own keys as they are."""
    return name if name in ("loop_rate_hz", "setpoint_delay_s", "output_delay_s", "motor_tau_s") else name.upper()


def _read(t: Table, cls: type[T], positive: set[str], extra: dict[str, dict[str, float]]) -> T:
    values: dict[str, Any] = {}
    for f in fields(cls):  # type: ignore[arg-type]
        key = _toml_key(f.name)
        bounds = dict(POS if f.name in positive else NONNEG)
        bounds.update(extra.get(f.name, {}))
        values[f.name] = t.number(key, **bounds)
    t.done()
    return cls(**values)


def _check_delay(t: Table, delay_s: float, rate_hz: float, key: str = "setpoint_delay_s") -> None:
    steps = delay_s * rate_hz
    if abs(steps - round(steps)) > 1e-6:
        raise t.error(key, f"must be a multiple of 1 / loop_rate_hz ({1e3 / rate_hz:g} ms), "
                                          f"got {delay_s:g} s")  # fmt: skip


def load_px4_attitude(path: str | Path | None = None) -> Px4AttitudeParams:
    """The ``[px4]`` table (file: ``configs/autopilot_attitude.toml`` unless given)."""
    path = Path(path) if path else CONFIG_DIR / FILE_NAME
    root = Table(read_toml(path), path)
    t = root.table("px4")
    limits = {"mc_yaw_weight": {"le": 1.0}, "setpoint_delay_s": {"le": 0.5}, "output_delay_s": {"le": 0.1}}
    p = _read(t, Px4AttitudeParams, _PX4_POSITIVE, limits)
    _check_delay(t, p.setpoint_delay_s, p.loop_rate_hz)
    _check_delay(t, p.output_delay_s, p.loop_rate_hz, "output_delay_s")
    root.table("ardupilot", required=False)
    root.done()
    if not p.imu_gyro_cutoff < 0.5 * p.loop_rate_hz:
        raise t.error("IMU_GYRO_CUTOFF", f"must be below half the loop rate ({0.5 * p.loop_rate_hz:g} Hz)")
    return p


def load_ardupilot_attitude(path: str | Path | None = None) -> ArduCopterAttitudeParams:
    """The ``[ardupilot]`` table (file: ``configs/autopilot_attitude.toml`` unless given)."""
    path = Path(path) if path else CONFIG_DIR / FILE_NAME
    root = Table(read_toml(path), path)
    t = root.table("ardupilot")
    limits = {"mot_thst_hover": {"lt": 1.0}, "setpoint_delay_s": {"le": 0.5}, "atc_input_tc": {"le": 1.0}}
    p = _read(t, ArduCopterAttitudeParams, _ARDU_POSITIVE, limits)
    root.table("px4", required=False)
    root.done()
    if not math.isfinite(p.atc_rate_ff_enab) or p.atc_rate_ff_enab not in (0.0, 1.0):
        raise t.error("ATC_RATE_FF_ENAB", f"must be 0 or 1, got {p.atc_rate_ff_enab:g}")
    return p
