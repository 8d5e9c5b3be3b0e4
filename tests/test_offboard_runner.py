"""The offboard loop on the wall clock, in process against the plant in vehicle mode (a real process):
a failure of the loop itself still leaves both autopilots in their own hold."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from processes import stop, vehicle_mode_plant

from flightstack.offboard_supervisor import Phase
from ground.offboard_config import load_offboard
from ground.runconfig import load_run_configs
from ycable.offboard.controller import VehicleController, VehicleOptions
from ycable.offboard.runner import run_controllers

pytestmark = pytest.mark.processes  # the plant in vehicle mode as a real process; the controllers in this one
HOST = "127.0.0.1"
COM_OF_LOSS_T_S = 30.0  # longer than the test: a hold the vehicles report can only be the one we asked for
ENGAGED_TICKS_BEFORE_FAILURE = 50  # half a second of formation flight at 100 Hz
STOP_AFTER_S = 60.0  # the loop's own bound if the injected failure never came (a generous start-up allowance)


def test_an_unexpected_error_in_the_loop_hands_both_vehicles_back_to_hold(tmp_path: Path) -> None:
    with vehicle_mode_plant(tmp_path, COM_OF_LOSS_T_S) as plant:
        cfgs = load_run_configs("scenario1")
        cfgs = replace(cfgs, sitl=cfgs.sitl.with_all_ports(plant.ports))
        # the check at connect refuses a COM_OF_LOSS_T that long; this test wants it long on purpose
        ocfg = replace(load_offboard(), px4_offboard_loss_max_s=2 * COM_OF_LOSS_T_S)
        out = tmp_path / "offboard"
        out.mkdir()
        controllers = [
            VehicleController(
                VehicleOptions(i, f"udpin:{HOST}:{cfgs.sitl.api_remote_ports[i]}", arm=True), cfgs, ocfg, out
            )  # fmt: skip
            for i in (0, 1)
        ]
        engaged_ticks = [0]
        tick = controllers[0].tick

        def failing_tick(now_s: float, peer_age_scale: float = 1.0) -> None:
            tick(now_s, peer_age_scale)
            if controllers[0].sup.phase == Phase.ENGAGED and controllers[1].sup.phase == Phase.ENGAGED:
                engaged_ticks[0] += 1
                if engaged_ticks[0] == ENGAGED_TICKS_BEFORE_FAILURE:
                    raise RuntimeError("injected failure in the control loop")

        controllers[0].tick = failing_tick  # type: ignore[method-assign]
        try:
            assert run_controllers(controllers, ocfg, stop_after_s=STOP_AFTER_S) == 1
            assert engaged_ticks[0] == ENGAGED_TICKS_BEFORE_FAILURE, plant.log()
            for c in controllers:  # what each autopilot's HEARTBEAT said last
                assert c.link.mode_name == "AUTO.LOITER", (c.vehicle_id, c.link.mode_name)
        finally:
            for c in controllers:
                c.finish()
        assert stop(plant.proc) == 0, plant.log()
    stats = json.loads((plant.out / "plant_stats.json").read_text())
    for v in stats["vehicles"]:
        assert v["mode"] == "AUTO.LOITER" and v["offboard_losses"] == 0, v


def test_a_stop_signal_waits_for_the_end_of_the_tick() -> None:
    """A SIGTERM arriving inside a tick is only a request, taken between ticks, never an exception in the tick's
    middle (a hand-back torn between the supervisor's decision and its hold command once left a vehicle on its
    last setpoint for a retry period, and the pair drifted apart); also with other threads running, as Zenoh's
    are (a signal mask in the main thread did not defer the handler then). A second signal leaves at once."""
    import os
    import signal as sig
    import threading

    from ycable.offboard.runner import StopRequests

    busy = threading.Event()
    worker = threading.Thread(target=busy.wait, daemon=True)  # a thread the kernel may hand the signal to
    worker.start()
    previous = sig.getsignal(sig.SIGTERM)
    try:
        with StopRequests() as stops:
            os.kill(os.getpid(), sig.SIGTERM)
            for _ in range(100_000):  # bytecode after the signal: a raising handler would have run by now
                pass
            assert stops.requested  # asked for, nothing raised inside the "tick"
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), sig.SIGTERM)
                for _ in range(100_000):
                    pass
        assert sig.getsignal(sig.SIGTERM) is previous  # the process's own handlers are back
    finally:
        busy.set()
