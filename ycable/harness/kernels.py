"""Compile every numba kernel of the harnesses into numba's on-disk cache: ``python -m ycable.harness.kernels``.

``make``'s install step runs it once, so that the first ``make run`` or ``make test`` on a fresh machine
does not compile inside a run: a SITL process that compiles its kernels at start-up makes the others wait
for it (the plant's connect timeout), and the in-process loop would time the compilation as simulation.
It runs two one-tick in-process runs of scenario 4, nominal and with every disturbance on (the same
kernels specialise to the same argument types whatever the values), once through the compiled loop and
once tick by tick as the SITL processes run the same flight-stack and plant classes.
"""

from __future__ import annotations

import logging
import time

from ground.config import load_gains, load_vehicle
from ground.scenario import load_scenario
from ycable.harness.sim import Simulation

EVERY_DISTURBANCE = {
    "wind.speed_m_s": 2.0,
    "wind.w20_m_s": 5.0,
    "mismatch.payload_mass": 1.1,
    "measurement.pos_noise_m": 0.001,
    "measurement.corr_s": 0.5,
    "measurement.delay_s": 0.008,
    "measurement.actuation_delay_s": 0.004,
    "link.loss": 0.01,
    "link.delay_s": 0.004,
}


def compile_all() -> float:
    """Run the one-tick cases; returns the wall time it took (seconds)."""
    t0 = time.perf_counter()
    vehicle, gains = load_vehicle(), load_gains()
    logging.disable(logging.WARNING)  # the delayed link's one-tick hold is no news
    try:
        for disturb in ({}, EVERY_DISTURBANCE):
            scenario = load_scenario("scenario4", disturb).with_duration(1.0 / gains.attitude_hz)
            for compiled in (True, False):
                Simulation(scenario, vehicle, gains).run(compiled=compiled)
    finally:
        logging.disable(logging.NOTSET)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"numba kernels compiled or loaded from the cache in {compile_all():.1f} s")
