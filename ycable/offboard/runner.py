"""Ticks one or both offboard controllers on the wall clock until each has handed back.

The loop runs at ``setpoint_hz`` on ``time.monotonic`` (times ``speed`` in a sped-up SITL) and records
each controller's worst lateness while engaged. The first Ctrl-C or SIGTERM asks each controller to
hand back; the loop then runs until every autopilot has left OFFBOARD (or gave up being asked), so a
clean exit always leaves the vehicles in their own hold. A second one leaves at once.
"""

from __future__ import annotations

import logging
import time

from flightstack.offboard_supervisor import Phase
from ground.offboard_config import OffboardConfig
from ycable.offboard.controller import OffboardError, VehicleController

log = logging.getLogger("offboard")


def run_controllers(
    controllers: list[VehicleController], ocfg: OffboardConfig, speed: float = 1.0, stop_after_s: float | None = None
) -> int:
    """Tick every controller at ``setpoint_hz`` until each has handed back (or Ctrl-C / SIGTERM).

    The first Ctrl-C or SIGTERM asks each controller to hand back; the loop then runs until every
    autopilot has left OFFBOARD (or gave up being asked), so a clean exit always leaves the vehicles
    in their own hold. Returns the exit code.
    """
    period = 1.0 / ocfg.setpoint_hz
    stop_grace_s = 2.0 * ocfg.mode_retry_s * ocfg.mode_attempts
    wall0 = time.monotonic()
    k = 0
    stopping_since: float | None = None
    code = 0
    while True:
        now_s = (time.monotonic() - wall0) * speed
        try:
            for c in controllers:
                if c.link.fatal:
                    raise OffboardError(c.link.fatal)
                if c.link.target is None and now_s > ocfg.heartbeat_wait_s:
                    raise OffboardError(f"vehicle {c.vehicle_id}: no autopilot HEARTBEAT on {c.opts.vehicle_url} "
                                        f"from system {c.link.sysid} within {ocfg.heartbeat_wait_s:g} s")  # fmt: skip
                c.tick(now_s, speed)
            stopping = stopping_since is not None
            done = all(
                (c.sup.phase == Phase.HANDED_BACK and c.sup.hold_confirmed) or (stopping and c.link.target is None)
                for c in controllers
            )
            if done and (stopping_since is not None or any(c.opts.exit_at_end for c in controllers)):
                break
            if stop_after_s is not None and now_s > stop_after_s and stopping_since is None:
                raise KeyboardInterrupt
            if stopping_since is not None and time.monotonic() - stopping_since > stop_grace_s:
                log.error("hand-back not confirmed in time; exiting (the autopilots' offboard-loss failsafe remains)")
                code = 1
                break
            k += 1
            delay = wall0 + k * period / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                for c in controllers:
                    if c.sup.phase == Phase.ENGAGED and -delay > c.max_tick_late_wall_s:
                        c.max_tick_late_wall_s, c.max_tick_late_at_s = -delay, now_s
        except (KeyboardInterrupt, SystemExit):
            if stopping_since is not None:
                code = 1
                break  # a second Ctrl-C: leave now
            stopping_since = time.monotonic()
            for c in controllers:
                c.settings.stop("stopped (Ctrl-C / SIGTERM)")
            log.warning("stopping: handing the vehicles back to their hold")
    return code
