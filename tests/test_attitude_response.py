"""The simulated PX4's attitude response against real PX4's (tests/data/px4_attitude_reference.toml).

Flies the real bench's pattern (bench/px4_attitude_response.py: steps of 5 and 10 deg in roll and
pitch, roll sinusoids of 4 deg) in process on the plant with the vehicle's own attitude loop (no
sockets), and checks it against the figures measured on real PX4 v1.16 SIH. Tolerances:

* step medians (roll and pitch): delay to 5 % and rise 10-90 % within 20 %, overshoot within 5 points;
* roll sinusoids at 0.5, 1 and 2 Hz: gain within 2 dB, phase lag within 20 deg.

The PX4-structure stand-in is within them (its worst: 2 Hz, +1.8 dB and 16 deg less lag than real
PX4); the project's own attitude loop (the stand-in before, ``autopilot="legacy"``) is not (delay
-46 %, overshoot 0 against 11 %, 64 deg too little lag at 2 Hz), which the last test checks.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ground.autopilot_attitude import load_ardupilot_attitude, load_px4_attitude
from ground.config import load_vehicle
from ground.config_file import ConfigError
from ground.kinematics import quat_from_euler
from sim_plant.px4_attitude_control import Px4AttitudeControl, normalized_mix, sih_effectiveness, torque_scale
from ycable.tools.attitude_response import Response, load_reference, response_of

DELAY_RISE_REL = 0.20
OVERSHOOT_POINTS = 5.0
GAIN_DB = 2.0
PHASE_DEG = 20.0
FREQS_HZ = (0.5, 1.0, 2.0)


def disagreements(r: Response) -> list[str]:
    """What of ``r`` is outside the tolerances against real PX4; empty when it agrees."""
    ref = load_reference()
    bad = []
    for axis in ("roll", "pitch"):
        rs = ref["steps"][axis]
        for name, key in (("delay_s", "delay_ms"), ("rise_s", "rise_ms")):
            got, want = 1e3 * r.median(axis, name), float(rs[key])
            if not abs(got - want) <= DELAY_RISE_REL * want:
                bad.append(f"{axis} {name} {got:.1f} ms vs {want:g}")
        got = r.median(axis, "overshoot_pct")
        if not abs(got - float(rs["overshoot_pct"])) <= OVERSHOOT_POINTS:
            bad.append(f"{axis} overshoot {got:.1f} % vs {rs['overshoot_pct']:g}")
    ref_sines = {float(s["freq_hz"]): s for s in ref["sines"]}
    for f, gain_db, lag_deg in r.sines:
        s = ref_sines[f]
        if not abs(gain_db - float(s["gain_db"])) <= GAIN_DB:
            bad.append(f"{f:g} Hz gain {gain_db:+.2f} dB vs {s['gain_db']:+.2f}")
        if not abs(lag_deg - float(s["phase_lag_deg"])) <= PHASE_DEG:
            bad.append(f"{f:g} Hz lag {lag_deg:.1f} deg vs {s['phase_lag_deg']:.1f}")
    return bad


def test_px4_standin_matches_real_px4() -> None:
    r = response_of("px4", FREQS_HZ)
    assert len(r.steps) == 16 and len(r.sines) == 3
    assert disagreements(r) == []


def test_legacy_attitude_loop_fails_the_same_check() -> None:
    """The check discriminates: the project's own (fast) attitude loop is far from PX4."""
    bad = disagreements(response_of("legacy", FREQS_HZ))
    assert any("delay_s" in b for b in bad) and any("overshoot" in b for b in bad) and any("lag" in b for b in bad)


def test_normalized_mix_is_px4s_quad_x() -> None:
    mix = normalized_mix(sih_effectiveness(load_px4_attitude()))
    assert np.allclose(np.abs(mix[:, :2]), math.sqrt(0.5)) and np.allclose(np.abs(mix[:, 2]), 1.0)
    assert np.allclose(mix[:, 3], -1.0)
    # motor 1 (front right) lifts for a negative roll and a positive pitch torque (PX4 quad-X order)
    assert mix[0, 0] < 0 < mix[0, 1]


def test_torque_scale_is_the_ratio_of_angular_authority() -> None:
    p, v = load_px4_attitude(), load_vehicle()
    s = torque_scale(p, v)
    # SIH: 4 x 0.707 x 0.2 m x 5 N / 0.025 kg m^2; ours: 4 x 0.707 x (0.17 / sqrt 2) m x (24.5 / 4) N / 0.01 kg m^2
    sih = 4 * math.sqrt(0.5) * 0.2 * 5.0 / 0.025
    ours = 4 * math.sqrt(0.5) * v.rotor.arm_length_m * math.sqrt(0.5) * v.rotor.max_rotor_thrust_n / v.inertia_kg_m2[0]
    assert s[0] == pytest.approx(sih / ours) and s[1] == pytest.approx(sih / ours)
    heavier = replace(v, inertia_kg_m2=(0.02, 0.02, 0.02))
    assert torque_scale(p, heavier)[0] == pytest.approx(2 * s[0])


def test_attitude_error_gives_a_limited_rate_setpoint() -> None:
    c = Px4AttitudeControl(load_px4_attitude(), load_vehicle())
    level = (1.0, 0.0, 0.0, 0.0)
    small = c.attitude_control(level, quat_from_euler(math.radians(2.0), 0.0, 0.0))
    assert small[0] == pytest.approx(6.5 * 2 * math.sin(math.radians(1.0)), rel=1e-6)
    assert abs(small[1]) < 1e-9 and abs(small[2]) < 1e-9
    big = c.attitude_control(level, quat_from_euler(math.radians(60.0), 0.0, 0.0))
    assert big[0] == pytest.approx(math.radians(220.0))  # MC_ROLLRATE_MAX
    yaw = c.attitude_control(level, quat_from_euler(0.0, 0.0, math.radians(10.0)))
    assert yaw[2] > 0 and yaw[2] < 2.8 * math.radians(10.0) / 0.4  # reduced-priority yaw


def test_mixer_saturation_keeps_outputs_in_range_and_flags_the_integrator() -> None:
    c = Px4AttitudeControl(load_px4_attitude(), load_vehicle())
    c.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.9)
    c.rates_sp = [20.0, 0.0, 0.0]  # a huge roll-rate demand at high thrust
    for _ in range(5):
        assert c.update((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.9, delayed=False)
        c.rates_sp = [20.0, 0.0, 0.0]
    assert np.all(c.u >= 0.0) and np.all(c.u <= 1.0)
    assert c.sat_pos[0]
    out = np.zeros(4)
    c.plant_commands(out)
    assert np.all(np.isfinite(out)) and np.all(out <= 1.0)


def test_non_finite_input_is_refused_and_leaves_the_motors() -> None:
    c = Px4AttitudeControl(load_px4_attitude(), load_vehicle())
    c.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.4)
    before = c.u_motor.copy()
    assert not c.update((1.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.4)
    assert not c.update((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.4)
    assert np.array_equal(c.u_motor, before)


def test_config_errors_name_file_and_key(tmp_path) -> None:
    text = (load_px4_attitude.__globals__["CONFIG_DIR"] / "autopilot_attitude.toml").read_text()
    bad = tmp_path / "a.toml"
    bad.write_text(text.replace("MC_ROLL_P = 6.5", "MC_ROLL_P = -1.0"))
    with pytest.raises(ConfigError, match=r"a\.toml: px4\.MC_ROLL_P: must be > 0"):
        load_px4_attitude(bad)
    bad.write_text(text.replace("setpoint_delay_s = 0.0\n", "setpoint_delay_s = 0.005\n", 1))
    with pytest.raises(ConfigError, match=r"px4\.setpoint_delay_s: must be a multiple"):
        load_px4_attitude(bad)
    bad.write_text(text.replace("ATC_INPUT_TC = 0.15", "ATC_INPUT_TC = 0.15\nATC_TYPO = 1"))
    with pytest.raises(ConfigError, match=r"ardupilot\.ATC_TYPO: unknown key"):
        load_ardupilot_attitude(bad)
