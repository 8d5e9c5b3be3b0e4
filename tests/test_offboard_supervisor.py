"""Tests of :class:`flightstack.offboard_supervisor.OffboardSupervisor`: a pure state machine on a fake clock."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from flightstack.offboard_supervisor import (
    CMD_ARM,
    CMD_HOLD,
    CMD_OFFBOARD,
    CMD_TAKEOFF,
    DISARMED,
    MISSION_COMPLETE,
    PEER_HANDED_BACK,
    STOPPED,
    Actions,
    Inputs,
    OffboardSupervisor,
    Phase,
    clean_end,
)
from ground.peer_packet import STATUS_ARMED, STATUS_ENGAGED, STATUS_HANDED_BACK, STATUS_READY

PRE_S = 1.5  # configs/offboard.toml's pre_offboard_stream_s
RETRY_S = 1.0
ATTEMPTS = 3
DT = 0.01  # 100 Hz setpoint ticks
PEER_OK = STATUS_READY
PEER_ENGAGED = STATUS_READY | STATUS_ARMED | STATUS_ENGAGED


def healthy(**overrides: object) -> Inputs:
    """Everything fine: own telemetry, a fresh healthy peer, arming requested."""
    inp = Inputs(
        telemetry_ok=True, telemetry_problem="", peer_fresh=True, peer_status=PEER_OK, arm_requested=True
    )  # fmt: skip
    for name, value in overrides.items():
        assert hasattr(inp, name), name
        setattr(inp, name, value)
    return inp


@dataclass
class FakeAutopilot:
    """Arms on CMD_ARM, enters OFFBOARD on CMD_OFFBOARD (if armed), leaves it on CMD_HOLD (each optional)."""

    accept_arm: bool = True
    accept_offboard: bool = True
    accept_hold: bool = True
    armed: bool = False
    offboard: bool = False

    def apply(self, commands: list[str]) -> None:
        for cmd in commands:
            if cmd == CMD_ARM and self.accept_arm:
                self.armed = True
            elif cmd == CMD_OFFBOARD and self.accept_offboard and self.armed:
                self.offboard = True
            elif cmd == CMD_HOLD and self.accept_hold:
                self.offboard = False


@dataclass
class Rig:
    """Supervisor + fake autopilot + fake clock (ticks of DT), with a record of every tick."""

    sup: OffboardSupervisor = field(default_factory=lambda: OffboardSupervisor(PRE_S, RETRY_S, ATTEMPTS))
    ap: FakeAutopilot = field(default_factory=FakeAutopilot)
    k: int = 0
    log: list[tuple[float, Actions]] = field(default_factory=list)

    @property
    def t(self) -> float:
        return self.k * DT

    def step(self, inp: Inputs) -> Actions:
        inp.now_s = self.t
        inp.autopilot_armed = self.ap.armed
        inp.autopilot_offboard = self.ap.offboard
        act = self.sup.step(inp)
        self.log.append((inp.now_s, act))
        self.ap.apply(act.commands)
        self.k += 1
        return act

    def run(self, seconds: float, **overrides: object) -> list[Actions]:
        return [self.step(healthy(**overrides)) for _ in range(int(round(seconds / DT)))]

    def commands(self, cmd: str, since_s: float = -1.0) -> list[float]:
        """Times at which ``cmd`` was sent."""
        return [t for t, a in self.log if t >= since_s and cmd in a.commands]


def engaged_rig(peer_status: int = PEER_ENGAGED) -> Rig:
    rig = Rig()
    for _ in range(400):
        rig.step(healthy(peer_status=peer_status))
        if rig.sup.phase == Phase.ENGAGED:
            break
    assert rig.sup.phase == Phase.ENGAGED
    return rig


# ------------------------------------------------------------------------------------------------
def test_constructor_rejects_px4_unsafe_settings() -> None:
    with pytest.raises(ValueError):
        OffboardSupervisor(1.0, RETRY_S, ATTEMPTS)  # PX4 needs MORE than 1 s of stream
    with pytest.raises(ValueError):
        OffboardSupervisor(PRE_S, 0.0, ATTEMPTS)
    with pytest.raises(ValueError):
        OffboardSupervisor(PRE_S, RETRY_S, 0)


def test_happy_path_px4_timing() -> None:
    rig = Rig()
    first = rig.step(healthy())
    assert rig.sup.phase == Phase.STREAMING
    assert first.stream and first.neutral_setpoint
    assert first.commands == [CMD_ARM]
    assert not first.engaged_now
    rig.run(3.0)
    assert rig.sup.phase == Phase.ENGAGED

    offboard_times = rig.commands(CMD_OFFBOARD)
    assert offboard_times, "OFFBOARD never requested"
    t_req = offboard_times[0]
    # PX4: more than 1 s (here pre_offboard_s) of > 2 Hz setpoints before OFFBOARD is requested
    assert t_req > PRE_S
    assert t_req <= PRE_S + 2 * DT + 1e-9  # ... and not much later
    before = [a for t, a in rig.log if t <= t_req]
    assert all(a.stream for a in before), "the stream must not pause before OFFBOARD"
    assert all(a.neutral_setpoint for t, a in rig.log if t < t_req)
    assert rig.commands(CMD_ARM) == [0.0]  # armed on the first request, never again
    assert rig.commands(CMD_HOLD) == []

    engaged = [t for t, a in rig.log if a.engaged_now]
    assert len(engaged) == 1, "engaged_now must fire exactly once"
    t_eng = engaged[0]
    assert t_eng > t_req
    for t, a in rig.log:
        if t >= t_eng:
            assert a.stream and not a.neutral_setpoint
            assert a.status & STATUS_ENGAGED and a.status & STATUS_READY and a.status & STATUS_ARMED
            assert not a.status & STATUS_HANDED_BACK
            assert a.commands == []
        else:
            assert not a.status & STATUS_ENGAGED
    assert any(level == "info" and "OFFBOARD" in text for _, a in rig.log for level, text in a.messages)


def test_status_bits_follow_inputs() -> None:
    sup = OffboardSupervisor(PRE_S, RETRY_S, ATTEMPTS)
    act = sup.step(healthy(telemetry_ok=False, telemetry_problem="no position", now_s=0.0))
    assert act.status == 0
    act = sup.step(healthy(now_s=0.01, autopilot_armed=True))
    assert act.status == STATUS_READY | STATUS_ARMED


def test_no_arm_without_request_but_pilot_may_arm() -> None:
    rig = Rig()
    acts = rig.run(3.0, arm_requested=False)
    assert rig.sup.phase == Phase.STREAMING
    assert all(a.stream and a.neutral_setpoint and a.commands == [] for a in acts)
    waiting = [text for a in acts for _, text in a.messages if "waiting for arming" in text]
    assert len(waiting) == 1, "the waiting note is logged once, not every tick"
    # the pilot arms: OFFBOARD follows at once (the stream has run for > pre_offboard_s already)
    rig.ap.armed = True
    act = rig.step(healthy(arm_requested=False))
    assert act.commands == [CMD_OFFBOARD]
    assert rig.commands(CMD_ARM) == []


@pytest.mark.parametrize(
    "overrides",
    [
        {"telemetry_ok": False, "telemetry_problem": "no position"},
        {"peer_fresh": False},
        {"peer_status": 0},  # peer telemetry not ok
        {"peer_status": STATUS_READY | STATUS_HANDED_BACK},
        {"gcs_lost": True},
        {"velocity_problem": "horizontal speed 4.00 m/s above MPC_XY_VEL_MAX 3"},
    ],
    ids=["telemetry", "peer_lost", "peer_unhealthy", "peer_handed_back", "gcs_lost", "velocity"],
)
def test_never_streams_or_arms_unless_both_healthy(overrides: dict[str, object]) -> None:
    rig = Rig()
    acts = rig.run(3.0, **overrides)
    assert rig.sup.phase == Phase.WAIT_HEALTHY
    assert all(not a.stream and a.commands == [] for a in acts)
    assert not rig.ap.armed


def test_arm_retried_every_retry_s_up_to_attempts() -> None:
    rig = Rig(ap=FakeAutopilot(accept_arm=False))
    rig.run(ATTEMPTS * RETRY_S + 3.0)
    times = rig.commands(CMD_ARM)
    assert len(times) == ATTEMPTS
    assert times == pytest.approx([k * RETRY_S for k in range(ATTEMPTS)], abs=DT + 1e-9)
    assert rig.commands(CMD_OFFBOARD) == [] and rig.commands(CMD_HOLD) == []
    assert rig.sup.phase == Phase.STREAMING


TRIPS = [
    ({"telemetry_ok": False, "telemetry_problem": "position stale"}, "telemetry: position stale"),
    ({"peer_fresh": False}, "peer lost"),
    ({"peer_status": PEER_ENGAGED | STATUS_HANDED_BACK}, "peer handed its vehicle back"),
    ({"peer_status": STATUS_ENGAGED}, "peer not ready"),
    ({"peer_status": STATUS_READY | STATUS_ARMED}, "peer left the formation"),
    ({"gcs_lost": True}, "ground station lost"),
    ({"velocity_problem": "climb rate 2.50 m/s above MPC_Z_VEL_MAX_UP 2"}, "climb rate 2.50 m/s"),
    ({"stop_requested": "stopped (Ctrl-C / SIGTERM)"}, "stopped (Ctrl-C / SIGTERM)"),
]
TRIP_IDS = ["telemetry", "peer_lost", "peer_handed_back", "peer_unhealthy", "peer_left", "gcs", "velocity", "stop"]


@pytest.mark.parametrize(("overrides", "reason"), TRIPS, ids=TRIP_IDS)
def test_trip_while_engaged_hands_back_with_hold_retried(overrides: dict[str, object], reason: str) -> None:
    rig = engaged_rig()
    rig.ap.accept_hold = False  # the autopilot stays in OFFBOARD: hold must be asked again and again
    t_trip = rig.t
    act = rig.step(healthy(**{"peer_status": PEER_ENGAGED, **overrides}))
    assert rig.sup.phase == Phase.HANDED_BACK
    assert reason in rig.sup.reason
    assert act.commands == [CMD_HOLD]
    assert not act.stream
    assert act.status & STATUS_HANDED_BACK and not act.status & STATUS_ENGAGED
    assert any(level == "warning" and reason in text for level, text in act.messages)
    assert not rig.sup.hold_confirmed

    # the trip condition may clear again: HANDED_BACK is terminal and the stream stays off
    acts = rig.run(ATTEMPTS * RETRY_S + 2.0, peer_status=PEER_ENGAGED)
    assert rig.sup.phase == Phase.HANDED_BACK
    assert all(not a.stream and not a.engaged_now for a in acts)
    assert all(a.status & STATUS_HANDED_BACK for a in acts)
    holds = rig.commands(CMD_HOLD, since_s=t_trip)
    assert len(holds) == ATTEMPTS
    assert holds == pytest.approx([t_trip + k * RETRY_S for k in range(ATTEMPTS)], abs=DT + 1e-9)
    assert rig.commands(CMD_OFFBOARD, since_s=t_trip) == [] and rig.commands(CMD_ARM, since_s=t_trip) == []
    # after the last attempt: given up, with an error that says so
    assert rig.sup.hold_confirmed
    errors = [text for a in acts for level, text in a.messages if level == "error"]
    assert len(errors) == 1 and "hold not confirmed" in errors[0]


@pytest.mark.parametrize(("overrides", "reason"), TRIPS, ids=TRIP_IDS)
def test_trip_while_engaged_hold_confirmed_when_autopilot_leaves(overrides: dict[str, object], reason: str) -> None:
    rig = engaged_rig()
    t_trip = rig.t
    rig.step(healthy(**{"peer_status": PEER_ENGAGED, **overrides}))
    assert rig.sup.phase == Phase.HANDED_BACK and not rig.ap.offboard  # FakeAutopilot obeyed the hold
    act = rig.step(healthy(**{"peer_status": PEER_ENGAGED, **overrides}))
    assert rig.sup.hold_confirmed
    assert act.commands == [] and not act.stream
    assert any("holds" in text for _, text in act.messages)
    rig.run(3 * RETRY_S, peer_status=PEER_ENGAGED)
    assert rig.commands(CMD_HOLD, since_s=t_trip) == [t_trip]


def test_autopilot_leaving_offboard_itself_hands_back_without_hold() -> None:
    rig = engaged_rig()
    t_left = rig.t
    rig.ap.offboard = False  # pilot switch or failsafe
    act = rig.step(healthy(peer_status=PEER_ENGAGED))
    assert rig.sup.phase == Phase.HANDED_BACK
    assert "left OFFBOARD" in rig.sup.reason
    assert act.commands == [] and not act.stream
    assert rig.sup.hold_confirmed
    rig.run(3.0, peer_status=PEER_ENGAGED)
    assert rig.commands(CMD_HOLD, since_s=t_left) == []
    assert all(not a.stream for t, a in rig.log if t >= t_left)


def test_trip_and_autopilot_left_in_the_same_tick_commands_nothing() -> None:
    rig = engaged_rig()
    rig.ap.offboard = False
    act = rig.step(healthy(peer_status=PEER_ENGAGED, peer_fresh=False))
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == "peer lost"
    assert act.commands == [] and rig.sup.hold_confirmed


@pytest.mark.parametrize(("overrides", "reason"), TRIPS[:-1], ids=TRIP_IDS[:-1])
def test_problem_before_switching_only_returns_to_wait_healthy(overrides: dict[str, object], reason: str) -> None:
    rig = Rig()
    # the peer is engaged already (peer_was_engaged), this vehicle streams and is armed, 1 s into the stream
    rig.run(1.0, peer_status=PEER_ENGAGED)
    assert rig.sup.phase == Phase.STREAMING and rig.ap.armed
    act = rig.step(healthy(**{"peer_status": PEER_ENGAGED, **overrides}))
    assert rig.sup.phase == Phase.WAIT_HEALTHY
    assert not act.stream and act.commands == []
    assert any(reason in text for _, text in act.messages)
    rig.run(1.0, **{"peer_status": PEER_ENGAGED, **overrides})
    assert rig.sup.phase == Phase.WAIT_HEALTHY
    assert rig.commands(CMD_HOLD) == [] and rig.commands(CMD_OFFBOARD) == []
    assert not rig.sup.hold_confirmed and rig.sup.reason == ""


def test_recovery_before_switching_restarts_the_stream_timer() -> None:
    rig = Rig()
    rig.run(1.2)  # streaming and armed, 1.2 s in
    rig.run(0.1, peer_fresh=False)  # the peer drops out briefly
    assert rig.sup.phase == Phase.WAIT_HEALTHY
    t_back = rig.t
    rig.run(3.0)
    t_req = rig.commands(CMD_OFFBOARD)[0]
    assert t_req - t_back > PRE_S, "a fresh pre_offboard_s of streaming is needed after an interruption"
    assert rig.sup.phase == Phase.ENGAGED


def test_stop_request_before_switching_stops_without_hold() -> None:
    rig = Rig()
    rig.run(0.5)
    act = rig.step(healthy(stop_requested="mission complete"))
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == "mission complete"
    assert act.commands == [] and not act.stream
    assert rig.sup.hold_confirmed
    rig.run(2.0)
    assert rig.commands(CMD_HOLD) == [] and rig.commands(CMD_OFFBOARD) == []


def test_offboard_never_acknowledged_hands_back_after_attempts() -> None:
    rig = Rig(ap=FakeAutopilot(accept_offboard=False))
    rig.run(PRE_S + ATTEMPTS * RETRY_S + 2.0)
    req = rig.commands(CMD_OFFBOARD)
    assert len(req) == ATTEMPTS
    assert req == pytest.approx([req[0] + k * RETRY_S for k in range(ATTEMPTS)], abs=DT + 1e-9)
    assert rig.sup.phase == Phase.HANDED_BACK
    assert "did not switch" in rig.sup.reason
    holds = rig.commands(CMD_HOLD)
    assert len(holds) == 1 and holds[0] == pytest.approx(req[-1] + RETRY_S, abs=DT + 1e-9)
    assert rig.sup.hold_confirmed  # the autopilot is not in OFFBOARD: confirmed on the next tick
    assert not any(a.engaged_now for _, a in rig.log)
    assert all(not a.stream for t, a in rig.log if t >= holds[0])


def test_trip_while_switching_hands_back_with_hold() -> None:
    rig = Rig(ap=FakeAutopilot(accept_offboard=False))
    rig.run(PRE_S + 0.1)
    assert rig.sup.phase == Phase.SWITCHING
    act = rig.step(healthy(gcs_lost=True))
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == "ground station lost"
    assert act.commands == [CMD_HOLD]  # an OFFBOARD request is in flight: ask for hold
    act = rig.step(healthy())
    assert rig.sup.hold_confirmed and act.commands == []


def test_both_engaged_needs_the_peers_engaged_bit() -> None:
    rig = engaged_rig(peer_status=PEER_OK)
    assert rig.sup.engaged
    assert not rig.sup.both_engaged(healthy(peer_status=PEER_OK))
    assert rig.sup.both_engaged(healthy(peer_status=PEER_ENGAGED))
    assert not rig.sup.both_engaged(healthy(peer_status=PEER_ENGAGED, peer_fresh=False))
    # the peer engages: the formation flies, and from then on its leaving is a trip
    rig.step(healthy(peer_status=PEER_ENGAGED))
    assert rig.sup.peer_was_engaged and rig.sup.engaged
    rig.step(healthy(peer_status=PEER_OK))
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == "peer left the formation"
    assert not rig.sup.both_engaged(healthy(peer_status=PEER_ENGAGED))


def test_both_engaged_false_before_engaging() -> None:
    rig = Rig()
    rig.run(0.5, peer_status=PEER_ENGAGED)
    assert rig.sup.phase == Phase.STREAMING
    assert not rig.sup.both_engaged(healthy(peer_status=PEER_ENGAGED))


def test_engaged_without_peer_engaged_is_not_a_trip() -> None:
    """The peer may still be switching: this vehicle flies (its controller holds the formation) until it joins."""
    rig = engaged_rig(peer_status=PEER_OK)
    acts = rig.run(2.0, peer_status=PEER_OK)
    assert rig.sup.phase == Phase.ENGAGED
    assert all(a.stream and not a.neutral_setpoint and a.commands == [] for a in acts)


# --- take-off ------------------------------------------------------------------------------------
def test_takeoff_requested_after_arming_and_engaged_only_once_at_height() -> None:
    """--takeoff: arm, ask for the autopilot's take-off (retried until ACCEPTED), wait while it climbs,
    then switch to OFFBOARD; never OFFBOARD while the take-off problem stands."""
    rig = Rig()
    climbing = dict(takeoff_requested=True, takeoff_problem="climbing to 2.5 m", height_problem="too low")
    rig.run(2.5, **climbing)  # not accepted: the take-off is re-sent every retry_s
    sent = rig.commands(CMD_TAKEOFF)
    assert sent and sent[0] > 0.0  # only after arming
    assert sent == pytest.approx([sent[0] + i * RETRY_S for i in range(len(sent))])
    assert rig.commands(CMD_OFFBOARD) == []
    t_acc = rig.t
    rig.run(3.0, takeoff_accepted=True, **climbing)  # accepted, still climbing: no more commands
    assert rig.commands(CMD_TAKEOFF, since_s=t_acc + DT) == []
    assert rig.commands(CMD_OFFBOARD) == [] and rig.sup.phase == Phase.STREAMING
    rig.run(1.0, takeoff_requested=True, takeoff_accepted=True)  # at height, steady
    assert rig.sup.phase == Phase.ENGAGED


def test_takeoff_never_accepted_stops_without_engaging() -> None:
    rig = Rig()
    rig.run(ATTEMPTS * RETRY_S + 1.0, takeoff_requested=True, takeoff_problem="climbing", height_problem="low")
    assert len(rig.commands(CMD_TAKEOFF)) == ATTEMPTS
    assert rig.sup.phase == Phase.HANDED_BACK and "take-off" in rig.sup.reason
    assert rig.commands(CMD_OFFBOARD) == []


def test_no_takeoff_command_when_already_at_height_or_not_requested() -> None:
    for overrides in ({"takeoff_requested": True}, {"takeoff_problem": "climbing"}):
        rig = Rig()
        rig.run(3.0, **overrides)
        assert rig.commands(CMD_TAKEOFF) == [] and rig.sup.phase == Phase.ENGAGED


def test_a_disarm_while_engaged_hands_back_in_that_tick_and_is_no_clean_end() -> None:
    """Real ArduCopter disarmed vehicle 1 by its landed auto-disarm and ycable streamed on to it, then reported
    "mission complete" (issue 15): the tick that sees the disarm sends nothing, commands nothing (a disarmed
    vehicle has no hold to go to), and the reason is a failure."""
    rig = engaged_rig()
    t_disarm = rig.t
    rig.ap.armed = False  # still in GUIDED_NOGPS: ArduCopter keeps the mode when it disarms
    act = rig.step(healthy(peer_status=PEER_ENGAGED))
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == DISARMED
    assert not act.stream and act.commands == [] and rig.sup.hold_confirmed
    assert act.status & STATUS_HANDED_BACK  # the peer learns it from this tick's packet
    rig.run(2.0, peer_status=PEER_ENGAGED)
    assert all(not a.stream and not a.commands for t, a in rig.log if t >= t_disarm)
    assert not clean_end(rig.sup.reason)
    assert all(clean_end(r) for r in ("", MISSION_COMPLETE, STOPPED, PEER_HANDED_BACK))


def test_a_disarm_while_switching_or_during_the_take_off_hands_back() -> None:
    rig = Rig()
    rig.ap.accept_offboard = False  # stays in SWITCHING
    rig.run(PRE_S + 0.2)
    assert rig.sup.phase == Phase.SWITCHING
    rig.ap.armed = False
    rig.run(0.02)
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == DISARMED
    rig = Rig()  # accepted take-off, then the autopilot disarms (ArduCopter: no climb within DISARM_DELAY)
    climbing = dict(takeoff_requested=True, takeoff_problem="climbing to 2.5 m", height_problem="too low")
    rig.run(1.0, takeoff_accepted=True, **climbing)
    assert rig.sup.phase == Phase.STREAMING and rig.ap.armed
    rig.ap.armed = False
    rig.run(0.02, takeoff_accepted=True, **climbing)
    assert rig.sup.phase == Phase.HANDED_BACK and rig.sup.reason == DISARMED
    assert rig.commands(CMD_ARM, since_s=1.0) == []  # not armed again: the take-off ended


def test_without_the_pre_stream_nothing_is_sent_before_the_switch() -> None:
    """ArduCopter (pre_stream False): no setpoint while it arms and climbs in GUIDED (where it would fly one)."""
    rig = Rig(sup=OffboardSupervisor(PRE_S, RETRY_S, ATTEMPTS, pre_stream=False))
    climbing = dict(takeoff_requested=True, takeoff_problem="climbing to 2.5 m", height_problem="too low")
    rig.run(2.0, takeoff_accepted=True, **climbing)
    assert rig.commands(CMD_ARM) and not any(a.stream for _, a in rig.log)
    rig.run(2.0, takeoff_requested=True, takeoff_accepted=True)
    assert rig.sup.phase == Phase.ENGAGED
    first = next(t for t, a in rig.log if a.stream)
    assert first >= rig.commands(CMD_OFFBOARD)[0]  # the first setpoint goes with the switch
