"""The paper's scenarios (Table 4) run in-process: the claims of Section 4 and Theorem 1, as numbers."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from ground.config import load_gains, load_vehicle
from ground.scenario import load_scenario
from ycable.harness.sim import Simulation
from ycable.outputs.result import RunResult

EPSILONS = (0.5, 1.0, 2.0, 5.0)
TURN_CENTRE_NED = (0.0, 10.0)  # scenario 2: (0, 5) + R y_L1 at delta = 0
TURN_RADIUS_M = 5.0


@cache
def run(scenario: str, epsilon: float = 1.0, ude: bool = True, rate_scale: float = 1.0) -> RunResult:
    """One run per case for the whole session (runs are deterministic)."""
    sim = Simulation(load_scenario(scenario), load_vehicle(), load_gains().with_epsilon(epsilon), ude, rate_scale)
    return sim.run()


def window(res: RunResult, name: str, t0: float, t1: float = math.inf) -> np.ndarray:
    t = res.col("t_s")
    return res.col(name)[(t >= t0) & (t <= t1)]


# --- Scenario 4 and Theorem 1 -------------------------------------------------------------------


def test_scenario4_without_ude_the_formation_size_is_not_kept() -> None:
    """No compensation: the payload's lateral pull m_p g/2 tan(lambda/2) shrinks L by >= 3 cm for good."""
    s = run("scenario4", ude=False).summary
    assert s["formation_size_error_steady_m"] <= -0.03
    # the feedback alone balances f_2 = 0.245 m/s^2 with alpha_2 = 5: about f_2 / alpha_2 = 4.9 cm
    assert s["formation_size_error_steady_m"] == pytest.approx(-0.045, abs=0.005)


def test_scenario4_max_deviation_grows_strictly_with_epsilon() -> None:
    """Theorem 1 (ii): the maximum deviation of L from 1 m is monotonic in epsilon over {0.5, 1, 2, 5}."""
    devs = [run("scenario4", eps).summary["formation_size_error_max_m"] for eps in EPSILONS]
    assert all(a < b for a, b in zip(devs, devs[1:], strict=False)), devs
    no_ude = run("scenario4", ude=False).summary["formation_size_error_max_m"]
    assert devs[-1] < no_ude


@pytest.mark.parametrize("eps", EPSILONS)
def test_scenario4_steady_state_deviation_goes_to_zero(eps: float) -> None:
    """The UDE removes the constant cable force: L returns to 1 m (|L - 1| < 0.1 mm at the end)."""
    s = run("scenario4", eps).summary
    assert abs(s["formation_size_error_final_m"]) < 1e-4
    assert abs(s["formation_size_error_steady_m"]) < 1e-4


@pytest.mark.parametrize(("eps", "ude"), [(e, True) for e in EPSILONS] + [(1.0, False)])
def test_doubling_every_rate_changes_scenario4_figures_by_less_than_one_percent(eps: float, ude: bool) -> None:
    """Discretisation: plant, attitude and position rates x2 move the figures < 1 %."""
    a = run("scenario4", eps, ude).summary
    b = run("scenario4", eps, ude, rate_scale=2.0).summary
    assert b["attitude_hz"] == 2 * a["attitude_hz"] and b["plant_hz"] == 2 * a["plant_hz"]
    for key in ("formation_size_error_max_m", "q1_position_error_max_m", "q2_position_error_max_m"):
        assert b[key] == pytest.approx(a[key], rel=0.01), key
    if not ude:
        assert b["formation_size_error_steady_m"] == pytest.approx(a["formation_size_error_steady_m"], rel=0.01)


# --- Scenarios 1-3 ------------------------------------------------------------------------------


def test_scenario1_formation_size_follows_the_shrink() -> None:
    """L follows L_d from 1 m to 0.5 m over 40-60 s within 3 mm, and ends at 0.5 m within 0.1 mm."""
    res = run("scenario1")
    err = window(res, "L_m", 39.0, 62.0) - window(res, "L_d_m", 39.0, 62.0)
    assert np.max(np.abs(err)) < 3e-3
    assert res.col("L_m")[-1] == pytest.approx(0.5, abs=1e-4)
    # the climb to -4 m and the 0.1 m/s cruise are tracked
    assert res.col("q1_z_m")[-1] == pytest.approx(-4.0, abs=0.01)
    assert res.col("q1_x_m")[-1] == pytest.approx(res.col("ref_x_m")[-1], abs=0.01)


def test_scenario2_yaw_synchronises_with_delta_d_and_the_turn_radius_is_held() -> None:
    """Coordinated turn: |psi_i - delta_d| < 2 mrad during the turn, vehicle 1 on the 5 m circle within 5 mm."""
    res = run("scenario2")
    for i in (1, 2):
        err = np.angle(np.exp(1j * (window(res, f"q{i}_yaw_rad", 30.0) - window(res, "ref_yaw_rad", 30.0))))
        assert np.max(np.abs(err)) < 2e-3
    radius = np.hypot(
        window(res, "q1_x_m", 36.0) - TURN_CENTRE_NED[0], window(res, "q1_y_m", 36.0) - TURN_CENTRE_NED[1]
    )
    assert np.max(np.abs(radius - TURN_RADIUS_M)) < 5e-3
    assert res.col("ref_yaw_rad")[-1] > 2 * math.pi  # a full turn was flown


def test_scenario3_passes_the_corridor_without_touching_its_walls() -> None:
    """Shrink, lateral flight and restore keep every vehicle disc and the payload off the walls."""
    res = run("scenario3")
    assert res.summary["corridor_clearance_min_m"] > 0.05
    assert res.col("q1_x_m")[-1] > 22.0  # it actually went through
    assert res.col("L_m")[-1] == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("scenario", ["scenario1", "scenario2", "scenario3", "scenario4"])
def test_every_scenario_stays_bounded_finite_and_taut(scenario: str) -> None:
    """Theorem 1 (i): bounded states, no NaN anywhere, the cable never goes slack."""
    res = run(scenario)
    s = res.summary
    assert s["all_finite"] and s["nan_rejects"] == 0 and s["peer_packets_missing"] == 0
    assert set(s["limit_ticks"]) == {"thrust", "tilt", "collective", "roll_pitch", "yaw"}
    assert not any(s["limit_ticks"].values()), s["limit_ticks"]  # the paper's scenarios fly inside every limit
    assert s["slack_events"] == 0 and s["tension_min_n"] > 0.4
    for i in (1, 2):
        assert np.max(np.abs(res.col(f"q{i}_roll_rad"))) < 0.3
        assert np.max(np.abs(res.col(f"q{i}_pitch_rad"))) < 0.3
    assert s["alpha_max_rad"] < 0.3 and s["beta_max_rad"] < 0.3
    assert s["q1_position_error_max_m"] < 0.05 and s["q2_position_error_max_m"] < 0.05


def test_runs_are_deterministic() -> None:
    """Two in-process runs of the same case give identical time series."""
    a = Simulation(load_scenario("scenario4").with_duration(3.0), load_vehicle(), load_gains()).run()
    b = Simulation(load_scenario("scenario4").with_duration(3.0), load_vehicle(), load_gains()).run()
    assert np.array_equal(a.data, b.data)


def test_after_a_payload_release_the_ude_re_estimates_and_the_formation_holds() -> None:
    """Release at 20 s in hover: the cable force vanishes; L is back within 1 cm of L_d in < 3 s (epsilon 1)."""
    sc = replace(load_scenario("scenario4"), release_s=20.0, duration_s=40.0)
    res = Simulation(sc, load_vehicle(), load_gains()).run()
    t = res.col("t_s")
    err = np.abs(res.col("L_m") - res.col("L_d_m"))
    late = np.where((t > 20.0) & (err >= 0.01))[0]
    recovery_s = t[late[-1]] - 20.0 if len(late) else 0.0
    assert 0.5 < recovery_s < 3.0  # measured 2.45 s: the estimate has time constant epsilon T* = 1 s
    assert err[-1] < 1e-4
    assert np.all(res.col("tension_n")[t > 20.01] == 0.0)
    # the UDE estimate of the y channel follows the vanished lateral pull to zero
    assert abs(res.col("q1_fhat_y_m_s2")[-1]) < 1e-3 < abs(window(res, "q1_fhat_y_m_s2", 19.0, 19.9)[-1])
