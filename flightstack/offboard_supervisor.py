"""When an offboard controller may fly its vehicle, and when it must give it back (pure state machine).

``ycable offboard`` calls :meth:`OffboardSupervisor.step` once per setpoint tick with what it knows
(own telemetry health, the peer's packet and status bits, the ground station, the autopilot's
HEARTBEAT) and carries out the returned :class:`Actions`. No sockets and no clock: time comes in as
an argument, so every rule below is unit-tested without a vehicle.

Phases::

    WAIT_HEALTHY --both vehicles healthy--> STREAMING --armed and streamed > pre_offboard_s--> SWITCHING
    SWITCHING --autopilot in OFFBOARD--> ENGAGED
    any phase from SWITCHING on --trip--> HANDED_BACK   (terminal: restart the process to fly again)

* Healthy = own telemetry fresh and at rate, the autopilot's safety parameters read and acceptable
  (:mod:`flightstack.autopilot_checks`), and a fresh peer packet whose sender reports the same
  (STATUS_READY).
* STREAMING sends setpoints (PX4 wants > 2 Hz for > 1 s before OFFBOARD; ArduCopter gets none here:
  ``pre_stream`` False) and, only when arming was
  requested (``--arm`` or a ground station's ARM), arms; without a request it waits for the pilot.
  With a take-off requested (``--takeoff``) it then asks the autopilot for its own vertical take-off
  (MAV_CMD_NAV_TAKEOFF) and waits while ``takeoff_problem`` says the vehicle is not yet steady at the
  take-off height. It switches only airborne: below the minimum height above the autopilot's home
  (``height_problem``) it waits for a take-off, so the formation never opens on the ground; and only
  on a shared frame good enough for the formation (``frame_problem``, :mod:`flightstack.frame`):
  otherwise it waits and says why.
* A trip (frames that no longer agree: ``frame_fault``; stale or bad telemetry, lost peer, the peer
  handing back or dropping out of the formation, a lost ground station, a velocity limit, a stop
  request, the mission's end) hands the vehicle back: setpoints stop and the autopilot's hold mode is
  requested until the HEARTBEAT shows it has left OFFBOARD. If the autopilot left OFFBOARD itself
  (pilot, failsafe), nothing is commanded over it. A disarm (the autopilot's landed auto-disarm, a
  failsafe, a pilot's kill switch) hands back at once from SWITCHING or ENGAGED, and also during the
  take-off: the tick that sees it sends nothing more, and its reason is not a clean end
  (:func:`clean_end`).
* Before SWITCHING nothing is in our hands, so a problem there only returns to WAIT_HEALTHY.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum

from ground.peer_packet import STATUS_ARMED, STATUS_ENGAGED, STATUS_HANDED_BACK, STATUS_READY

log = logging.getLogger(__name__)

CMD_ARM = "arm"
CMD_OFFBOARD = "offboard"
CMD_HOLD = "hold"
CMD_TAKEOFF = "takeoff"
DISARMED = "the autopilot disarmed"
MISSION_COMPLETE = "mission complete"
STOPPED = "stopped (Ctrl-C / SIGTERM)"
PEER_HANDED_BACK = "peer handed its vehicle back"


def clean_end(reason: str) -> bool:
    """A hand-back that is no failure of this vehicle: the mission flown, a stop asked for, or the peer's own
    hand-back (which its own controller reports); "" is a controller that never got that far."""
    return reason in ("", MISSION_COMPLETE, STOPPED, PEER_HANDED_BACK)


class Phase(Enum):
    WAIT_HEALTHY = "wait_healthy"
    STREAMING = "streaming"
    SWITCHING = "switching"
    ENGAGED = "engaged"
    HANDED_BACK = "handed_back"


@dataclass
class Inputs:
    """What the harness knows this tick (it fills a reused object)."""

    now_s: float = 0.0
    telemetry_ok: bool = False
    telemetry_problem: str = "no telemetry yet"
    peer_fresh: bool = False
    peer_status: int = 0
    gcs_lost: bool = False
    velocity_problem: str = ""  # non-empty: a measured speed above its limit
    autopilot_armed: bool = False
    autopilot_offboard: bool = False
    arm_requested: bool = False
    stop_requested: str = ""  # non-empty: hand back with this reason (Ctrl-C, mission end)
    autopilot_problem: str = ""  # non-empty: the autopilot's safety parameters are unread or unsafe
    height_problem: str = ""  # non-empty: too low (or no home yet) to open the formation
    frame_problem: str = ""  # non-empty: no shared frame yet, or its accuracy fails the gate (flightstack.frame)
    frame_fault: str = ""  # non-empty: the two vehicles' frames no longer agree: trips in any phase
    takeoff_requested: bool = False  # take off with the autopilot's own take-off before engaging
    takeoff_accepted: bool = False  # the autopilot ACKed MAV_CMD_NAV_TAKEOFF with ACCEPTED
    takeoff_problem: str = ""  # non-empty: not yet steady at the take-off height


@dataclass
class Actions:
    """What the harness must do this tick."""

    stream: bool = False  # send this tick's setpoint
    neutral_setpoint: bool = True  # the setpoint is proof of life only (level, hover), not the law's
    commands: list[str] = field(default_factory=list)  # CMD_* to send now
    engaged_now: bool = False  # the autopilot just took our setpoints: reset the flight stack's state
    status: int = 0  # PeerPacket.status bits for the peer
    messages: list[tuple[str, str]] = field(default_factory=list)  # (level, text) to log and STATUSTEXT


class OffboardSupervisor:
    """Phase logic of one vehicle (see the module docstring)."""

    def __init__(self, pre_offboard_s: float, retry_s: float, attempts: int, pre_stream: bool = True) -> None:
        if not pre_offboard_s > 1.0:
            raise ValueError("PX4 needs the setpoint stream for more than 1 s before OFFBOARD")
        if not (retry_s > 0 and attempts >= 1):
            raise ValueError("retry_s must be > 0 and attempts >= 1")
        self.pre_offboard_s = pre_offboard_s
        self.retry_s = retry_s
        self.attempts = attempts
        self.pre_stream = pre_stream  # stream (neutral) setpoints before the switch (PX4's rule)
        self.phase = Phase.WAIT_HEALTHY
        self.reason = ""  # why the vehicle was handed back
        self.peer_was_engaged = False
        self.hold_confirmed = False
        self._stream_start_s = 0.0
        self._cmd_last_s: dict[str, float] = {}
        self._cmd_count: dict[str, int] = {}
        self._waiting_note = ""

    # ------------------------------------------------------------------------------------------
    @property
    def engaged(self) -> bool:
        return self.phase == Phase.ENGAGED

    def both_engaged(self, inp: Inputs) -> bool:
        """The formation flies: this vehicle and its peer are both following their controllers."""
        return self.phase == Phase.ENGAGED and inp.peer_fresh and bool(inp.peer_status & STATUS_ENGAGED)

    def step(self, inp: Inputs) -> Actions:
        act = Actions()
        if self.phase == Phase.HANDED_BACK:
            self._handed_back(inp, act)
        else:
            trip = self._trip(inp)
            if self._disarmed(inp):
                self._hand_back(inp, act, DISARMED, command_hold=False)
            elif self.phase in (Phase.SWITCHING, Phase.ENGAGED) and trip:
                self._hand_back(inp, act, trip, command_hold=not self._autopilot_left(inp))
            elif self.phase in (Phase.SWITCHING, Phase.ENGAGED) and self._autopilot_left(inp):
                self._hand_back(inp, act, "the autopilot left OFFBOARD", command_hold=False)
            elif self.phase in (Phase.WAIT_HEALTHY, Phase.STREAMING):
                self._before_control(inp, act, trip)
            elif self.phase == Phase.SWITCHING:
                self._switching(inp, act)
            else:
                act.stream, act.neutral_setpoint = True, False
        if inp.peer_fresh and inp.peer_status & STATUS_ENGAGED:
            self.peer_was_engaged = True
        act.status = self._status(inp)
        return act

    # ------------------------------------------------------------------------------------------
    def _trip(self, inp: Inputs) -> str:
        """The reason this vehicle must not (keep) fly(ing) its formation, or ''."""
        if inp.stop_requested:
            return inp.stop_requested
        if inp.autopilot_problem:
            return f"autopilot: {inp.autopilot_problem}"
        if inp.frame_fault:
            return f"frame: {inp.frame_fault}"
        if not inp.telemetry_ok:
            return f"telemetry: {inp.telemetry_problem}"
        if not inp.peer_fresh:
            return "peer lost"
        if inp.peer_status & STATUS_HANDED_BACK:
            return PEER_HANDED_BACK
        if not inp.peer_status & STATUS_READY:
            return "peer not ready"
        if self.peer_was_engaged and not inp.peer_status & STATUS_ENGAGED:
            return "peer left the formation"
        if inp.gcs_lost:
            return "ground station lost"
        if inp.velocity_problem:
            return inp.velocity_problem
        return ""

    def _disarmed(self, inp: Inputs) -> bool:
        """Disarmed while in our hands, or after its take-off was accepted: nothing to fly any more."""
        in_hands = self.phase in (Phase.SWITCHING, Phase.ENGAGED) or (
            self.phase == Phase.STREAMING and inp.takeoff_requested and inp.takeoff_accepted
        )
        return in_hands and not inp.autopilot_armed

    def _autopilot_left(self, inp: Inputs) -> bool:
        return self.phase == Phase.ENGAGED and not inp.autopilot_offboard

    def _before_control(self, inp: Inputs, act: Actions, trip: str) -> None:
        if inp.stop_requested:
            self._hand_back(inp, act, inp.stop_requested, command_hold=False)
            return
        if trip:
            if self.phase == Phase.STREAMING:
                act.messages.append(("warning", f"not starting: {trip}"))
            self.phase = Phase.WAIT_HEALTHY
            self._note(act, f"waiting: {trip}")
            return
        if self.phase == Phase.WAIT_HEALTHY:
            self.phase = Phase.STREAMING
            self._stream_start_s = inp.now_s
            act.messages.append(("info", "both vehicles healthy: streaming setpoints"))
        act.stream = self.pre_stream
        if not inp.autopilot_armed:
            if inp.arm_requested:
                self._command(inp, act, CMD_ARM)
            else:
                self._note(act, "healthy, waiting for arming (request it with --arm or from the ground station)")
            return
        if inp.takeoff_requested and inp.takeoff_problem:
            if inp.takeoff_accepted:
                self._note(act, f"taking off: {inp.takeoff_problem}")
            elif not self._command(inp, act, CMD_TAKEOFF):
                self._hand_back(inp, act, "the autopilot did not accept the take-off", command_hold=False)
            return
        if inp.height_problem:
            self._note(act, f"waiting: {inp.height_problem}")
            return
        if inp.frame_problem:
            self._note(act, f"waiting, not engaging: frame: {inp.frame_problem}")
            return
        if inp.now_s - self._stream_start_s > self.pre_offboard_s:
            self.phase = Phase.SWITCHING
            self._cmd_count.pop(CMD_OFFBOARD, None)
            self._switching(inp, act)

    def _switching(self, inp: Inputs, act: Actions) -> None:
        act.stream = True
        if inp.autopilot_offboard:
            self.phase = Phase.ENGAGED
            act.engaged_now = True
            act.neutral_setpoint = False
            act.messages.append(("info", "OFFBOARD: flying the formation"))
            return
        if not self._command(inp, act, CMD_OFFBOARD):
            self._hand_back(inp, act, "the autopilot did not switch to OFFBOARD", command_hold=True)

    def _hand_back(self, inp: Inputs, act: Actions, reason: str, command_hold: bool) -> None:
        was = self.phase
        self.phase = Phase.HANDED_BACK
        self.reason = reason
        act.stream = False
        self.hold_confirmed = not command_hold
        self._cmd_count.pop(CMD_HOLD, None)
        self._cmd_last_s.pop(CMD_HOLD, None)
        if was in (Phase.SWITCHING, Phase.ENGAGED):
            act.messages.append(("warning", f"handing back to the autopilot's hold: {reason}"))
        else:
            act.messages.append(("info", f"stopping: {reason}"))
        if command_hold:
            self._command(inp, act, CMD_HOLD)

    def _handed_back(self, inp: Inputs, act: Actions) -> None:
        """Keep asking for hold until the autopilot has left OFFBOARD (PX4's own failsafe backs this up)."""
        if self.hold_confirmed:
            return
        if not inp.autopilot_offboard:
            self.hold_confirmed = True
            act.messages.append(("info", "the autopilot holds"))
            return
        if not self._command(inp, act, CMD_HOLD):
            self.hold_confirmed = True  # give up asking; the stopped stream triggers the offboard-loss failsafe
            act.messages.append(("error", "hold not confirmed: relying on the autopilot's offboard-loss failsafe"))

    def _command(self, inp: Inputs, act: Actions, cmd: str) -> bool:
        """Send ``cmd`` now if due (first time or after ``retry_s``); False once the attempts are used up."""
        last = self._cmd_last_s.get(cmd)
        if last is not None and inp.now_s - last < self.retry_s:
            return True
        n = self._cmd_count.get(cmd, 0)
        if n >= self.attempts:
            return False
        self._cmd_count[cmd] = n + 1
        self._cmd_last_s[cmd] = inp.now_s
        act.commands.append(cmd)
        return True

    def _note(self, act: Actions, text: str) -> None:
        if text != self._waiting_note:
            self._waiting_note = text
            act.messages.append(("info", text))

    def _status(self, inp: Inputs) -> int:
        s = STATUS_READY if inp.telemetry_ok and not inp.autopilot_problem else 0
        if inp.autopilot_armed:
            s |= STATUS_ARMED
        if self.phase == Phase.ENGAGED:
            s |= STATUS_ENGAGED
        if self.phase == Phase.HANDED_BACK:
            s |= STATUS_HANDED_BACK
        return s
