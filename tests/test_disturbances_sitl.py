"""Disturbances in the lockstep SITL (three processes): the in-process run within 1e-6 m at every sample,
and a repeat bit for bit; what SITL cannot apply is refused with a clear error."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground.config import load_gains, load_vehicle
from ground.scenario import load_scenario
from ycable.cli import main
from ycable.harness.sim import Simulation
from ycable.launcher.sitl import run_sitl

pytestmark = pytest.mark.processes  # the plant and two flight-stack processes

DURATION_S = 5.0
POSITIONS = [f"q{i}_{a}_m" for i in (1, 2) for a in "xyz"] + ["L_m", "alpha_rad", "beta_rad"]
PLANT_SIDE = {
    "seed": 21,
    "wind.speed_m_s": 3.0,
    "wind.from_deg": 200.0,
    "wind.turbulence": "light",
    "wind.gusts": [{"start_s": 2.0, "amplitude_ned_m_s": [1.0, 0.5, 0.0], "rise_s": 0.5}],
    "mismatch.payload_mass": 1.4,
    "mismatch.thrust_coeff": 0.95,
    "measurement.pos_noise_m": 0.002,
    "measurement.att_noise_rad": 0.002,
    "measurement.rate_noise_rad_s": 0.01,
    "measurement.corr_s": 0.2,
    "measurement.pos_bias_sigma_m": 0.003,
    "measurement.delay_s": 0.008,
    "measurement.actuation_delay_s": 0.004,
}


def test_a_disturbed_sitl_run_is_the_in_process_run_and_repeats_bit_for_bit(tmp_path: Path) -> None:
    sc = load_scenario("scenario4", PLANT_SIDE).with_duration(DURATION_S)
    ref = Simulation(sc, load_vehicle(), load_gains()).run()
    nominal = Simulation(load_scenario("scenario4").with_duration(DURATION_S), load_vehicle(), load_gains()).run()
    a = run_sitl("scenario4", tmp_path / "a", duration_s=DURATION_S, disturb=PLANT_SIDE)
    assert a.data.shape == ref.data.shape
    for name in POSITIONS:
        assert np.max(np.abs(a.col(name) - ref.col(name))) < 1e-6, name
        # the disturbances show: the check compares runs that differ from the nominal one
    assert np.max(np.abs(ref.col("q1_x_m") - nominal.col("q1_x_m"))) > 1e-2
    b = run_sitl("scenario4", tmp_path / "b", duration_s=DURATION_S, disturb=PLANT_SIDE)
    np.testing.assert_array_equal(a.data, b.data)


def test_sitl_refuses_what_it_cannot_apply(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sitl", "scenario4", "--duration", "1", "--no-plots", "--out", str(tmp_path / "x")]
    assert main([*argv, "--disturb", "link.loss=0.1"]) == 2
    assert "in-process only" in capsys.readouterr().err
    assert main([*argv, "--offboard", "--disturb", "wind.speed_m_s=2"]) == 2
    assert "not yet with --offboard" in capsys.readouterr().err
    plant = subprocess.run([sys.executable, "-m", "ycable", "plant", "scenario4", "--out", str(tmp_path / "p"),
                            "--px4-sim", "--disturb", "mismatch.vehicle_mass=1.1"], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    assert plant.returncode == 2 and "disturbances: applies to ycable sim" in plant.stderr
    assert main([*argv, "--disturb", "wind.speed_m_s=fast"]) == 2
    assert "--disturb wind.speed_m_s" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
