"""A scenario's ``[disturbances]`` made into the parts that apply them, the same for every harness.

The in-process harness and the SITL plant server both build their plant and their measurement path
here, so a seeded disturbance gives the same run in one process and in lockstep SITL."""

from __future__ import annotations

import numpy as np

from ground.config import VehicleParams
from ground.disturbances import whole_ticks
from ground.scenario import Scenario
from sim_plant.measurement_errors import STATE_ROW, MeasurementErrors
from sim_plant.mismatch import true_vehicles
from sim_plant.plant import Plant
from sim_plant.wind import WindField


class DisturbedPlant:
    """The plant with the true (mismatched) vehicles, the wind and the actuation delay, and each vehicle's
    measurement errors (None when the measurement is perfect: the nominal path reads the truth as before)."""

    def __init__(self, plant: Plant, measurement: list[MeasurementErrors] | None) -> None:
        self.plant = plant
        self.measurement = measurement
        self._truth = np.zeros(STATE_ROW)  # the last estimated vehicle's true row, and views of its parts
        self.truth_parts = (self._truth[0:3], self._truth[3:6], self._truth[6:9], self._truth[9:12])

    def estimate(self, i: int, pos: np.ndarray, vel: np.ndarray, eul: np.ndarray, om: np.ndarray) -> None:
        """Vehicle i's estimate now (at the plant's tick) into the given arrays (the truth without errors).

        With errors, ``truth_parts`` then hold vehicle i's true position, velocity, Euler angles and rates
        (read once: the SITL server sends them as the ground truth)."""
        if self.measurement is None:
            self.plant.read_vehicle(i, pos, vel, eul, om)
            return
        self.plant.read_vehicle(i, *self.truth_parts)
        est = self.measurement[i].apply(self.plant.ticks, self._truth)
        pos[:] = est[0:3]
        vel[:] = est[3:6]
        eul[:] = est[6:9]
        om[:] = est[9:12]


def build_plant(scenario: Scenario, vehicle: VehicleParams, attitude_hz: float, plant_hz: float) -> DisturbedPlant:
    """The plant of a run and its measurement path, from the scenario's ``[disturbances]``; ``vehicle`` is
    what the controllers are told (vehicle.toml), the plant integrates the mismatched truth."""
    d = scenario.disturbances
    src = scenario.source or "scenario"
    tick_s = 1.0 / attitude_hz
    wind = None
    if d.wind.active:
        wind = WindField(d.wind, -scenario.pos1_ned_m[2], d.seed, tick_s)
    m = d.measurement
    delay = whole_ticks(m.delay_s, attitude_hz, src, "measurement.delay_s")
    act_delay = whole_ticks(m.actuation_delay_s, attitude_hz, src, "measurement.actuation_delay_s")
    truth1, truth2 = true_vehicles(vehicle, d.mismatch)
    plant = Plant(
        truth1,
        scenario.pos1_ned_m,
        scenario.pos2_ned_m,
        plant_hz,
        wind=wind,
        actuation_delay_ticks=act_delay,
        vehicle2=truth2,
    )
    meas = None
    if m.noisy or delay > 0:
        meas = [MeasurementErrors(m, d.seed, i, tick_s, delay) for i in (0, 1)]
    return DisturbedPlant(plant, meas)
