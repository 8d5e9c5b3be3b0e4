"""Ticks one or both offboard controllers on the wall clock until each has handed back.

The loop runs at ``setpoint_hz`` on ``time.monotonic`` (times ``speed`` in a sped-up SITL) and records
each controller's worst lateness while engaged. The first Ctrl-C or SIGTERM asks each controller to
hand back; the loop then runs until every autopilot has left OFFBOARD (or gave up being asked), so a
clean exit always leaves the vehicles in their own hold. A second one leaves at once.
"""

from __future__ import annotations

import logging
import signal
import threading
import time

from flightstack.offboard_supervisor import CMD_HOLD, STOPPED, Phase, clean_end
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
    with StopRequests() as stops:
        return _loop(controllers, ocfg, speed, stop_after_s, stops)


def _loop(controllers: list[VehicleController], ocfg: OffboardConfig, speed: float, stop_after_s: float | None,
          stops: StopRequests) -> int:  # fmt: skip
    period = 1.0 / ocfg.setpoint_hz
    stop_grace_s = 2.0 * ocfg.mode_retry_s * ocfg.mode_attempts
    wall0 = time.monotonic()
    k = 0
    stopping_since: float | None = None
    code = 0
    while True:
        now_s = (time.monotonic() - wall0) * speed
        try:
            if stops.requested and stopping_since is None:
                raise KeyboardInterrupt  # a Ctrl-C / SIGTERM since the last tick: taken here, between ticks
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
        except OffboardError:
            raise  # nothing to fly (no autopilot, the wrong one): nothing was engaged
        except Exception:
            log.exception("unexpected error in the control loop: handing the vehicles back to their hold")
            emergency_hold(controllers, ocfg)
            return 1
        except (KeyboardInterrupt, SystemExit):
            if stopping_since is not None:
                code = 1
                break  # a second Ctrl-C: leave now
            stopping_since = time.monotonic()
            for c in controllers:
                c.settings.stop(STOPPED)
            log.warning("stopping: handing the vehicles back to their hold")
    for c in controllers:  # a vehicle handed back for a failure (a disarm, a failsafe, lost telemetry) is one
        if not clean_end(c.sup.reason):
            log.error("vehicle %d: the formation ended early: %s", c.vehicle_id, c.sup.reason)
            code = 1
    return code


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequests:
    """While the controllers fly, the first Ctrl-C or SIGTERM only asks for a stop, which the loop takes
    between ticks; a second one leaves at once (KeyboardInterrupt). Raised inside a tick, a stop tore it
    between the supervisor's decision and the command it decided: a hand-back whose hold command then went
    out a retry period late while the vehicle flew its last setpoint. (Masking the signals in the main thread
    does not defer Python's handler: with Zenoh's threads running, the kernel hands the signal to one of
    them and the handler still runs in the main thread at once.) Outside the main thread, where Python
    installs no handlers, nothing changes."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]

    def _on_signal(self, signum: int, frame: object) -> None:
        if self.requested:
            raise KeyboardInterrupt  # the second one: leave now
        self.requested = True


def emergency_hold(controllers: list[VehicleController], ocfg: OffboardConfig) -> None:
    """After a failure of the loop itself: no more setpoints, and each autopilot still following them
    is asked for its own hold (``mode_attempts`` times, every ``mode_retry_s``) until its HEARTBEAT shows
    it left OFFBOARD. Only the links are used, not the (possibly broken) tick; whatever does not
    answer is left to the autopilot's own offboard-loss failsafe (COM_OF_LOSS_T), which the stopped
    stream triggers anyway."""
    t0 = time.monotonic()
    for _ in range(ocfg.mode_attempts):
        pending = []
        for c in controllers:
            link = c.link
            try:
                link.drain(time.monotonic() - t0)
                if link.target is not None and link.offboard:
                    link.send_command(CMD_HOLD)
                    pending.append(c)
            except Exception:
                log.exception("vehicle %d: cannot ask for the hold", c.vehicle_id)
        if not pending:
            return
        deadline = time.monotonic() + ocfg.mode_retry_s
        while time.monotonic() < deadline and any(c.link.offboard for c in pending):
            time.sleep(0.01)
            for c in pending:
                try:
                    c.link.drain(time.monotonic() - t0)
                except Exception:
                    log.exception("vehicle %d: link failed while handing back", c.vehicle_id)
        if not any(c.link.offboard for c in pending):
            for c in pending:
                log.warning("vehicle %d: the autopilot holds (%s)", c.vehicle_id, c.link.mode_name)
            return
    log.error("hold not confirmed: the autopilots' offboard-loss failsafe remains")
