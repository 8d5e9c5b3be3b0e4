"""The autopilot's safety parameters an offboard controller reads back, and the verdict on them (pure logic)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightstack.autopilot_checks import PARAMS, check
from flightstack.offboard_supervisor import Inputs, OffboardSupervisor, Phase
from ground.offboard_config import load_offboard
from ground.peer_packet import STATUS_READY
from mavlink_bridge.autopilot import decode_param_value, encode_param_value

OCFG = load_offboard()
HOVER = 0.4
PX4_OK = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 5.0, "MPC_THR_HOVER": 0.42}
AP_OK = {"GUID_TIMEOUT": 3.0, "GUID_OPTIONS": 0.0, "MOT_THST_HOVER": 0.4}


def test_stock_values_pass() -> None:
    assert check("px4", PX4_OK, OCFG, HOVER, "thrust") == ([], [])
    assert check("px4", {**PX4_OK, "COM_OBL_RC_ACT": 0.0}, OCFG, HOVER, "thrust") == ([], [])  # Position
    assert check("ardupilot", AP_OK, OCFG, HOVER, "climb_rate") == ([], [])
    assert check("ardupilot", {**AP_OK, "GUID_OPTIONS": 8.0}, OCFG, HOVER, "thrust") == ([], [])


@pytest.mark.parametrize(
    ("autopilot", "change", "meaning", "expected"),
    [
        ("px4", {"COM_OF_LOSS_T": 5.0}, "thrust", "COM_OF_LOSS_T 5 s above 1 s"),
        ("px4", {"COM_OBL_RC_ACT": 3.0}, "thrust", "COM_OBL_RC_ACT 3 is not a hold in place"),  # Return
        ("px4", {"COM_OBL_RC_ACT": 4.0}, "thrust", "COM_OBL_RC_ACT 4"),  # Land
        ("px4", {"COM_OF_LOSS_T": math.nan}, "thrust", "COM_OF_LOSS_T not read"),
        ("ardupilot", {"GUID_TIMEOUT": 10.0}, "climb_rate", "GUID_TIMEOUT 10 s above 3 s"),
        ("ardupilot", {"GUID_OPTIONS": 8.0}, "climb_rate", "has bit 3"),
        ("ardupilot", {"GUID_OPTIONS": 1.0}, "thrust", "lacks bit 3"),
    ],
)
def test_unsafe_values_are_refused(autopilot: str, change: dict[str, float], meaning: str, expected: str) -> None:
    base = PX4_OK if autopilot == "px4" else AP_OK
    refusals, _ = check(autopilot, {**base, **change}, OCFG, HOVER, meaning)
    assert len(refusals) == 1 and expected in refusals[0], refusals


def test_a_missing_parameter_is_a_refusal() -> None:
    values = dict(PX4_OK)
    del values["MPC_THR_HOVER"]
    assert check("px4", values, OCFG, HOVER, "thrust")[0] == ["MPC_THR_HOVER not read"]


def test_a_hover_thrust_far_from_the_configured_one_is_a_warning() -> None:
    refusals, warnings = check("px4", {**PX4_OK, "MPC_THR_HOVER": 0.6}, OCFG, HOVER, "thrust")
    assert refusals == [] and len(warnings) == 1 and "MPC_THR_HOVER 0.600" in warnings[0]
    loose = replace(OCFG, hover_thrust_tolerance=0.5)
    assert check("px4", {**PX4_OK, "MPC_THR_HOVER": 0.6}, loose, HOVER, "thrust") == ([], [])


def test_the_limits_come_from_the_config() -> None:
    strict = replace(OCFG, px4_offboard_loss_max_s=0.5, px4_loss_actions=(5,))
    refusals, _ = check("px4", {**PX4_OK, "COM_OBL_RC_ACT": 0.0}, strict, HOVER, "thrust")
    assert len(refusals) == 2
    assert set(PARAMS) == {"px4", "ardupilot"}


@pytest.mark.parametrize("value", [0, 1, 5, 7, 255, 70000])
def test_int32_parameters_round_trip_bytewise_and_by_c_cast(value: int) -> None:
    int32 = mavlink.MAV_PARAM_TYPE_INT32
    assert decode_param_value(encode_param_value(value, int32, True), int32, True) == value
    assert encode_param_value(value, int32, False) == float(value)  # ArduPilot: the number itself
    assert decode_param_value(0.25, mavlink.MAV_PARAM_TYPE_REAL32, True) == 0.25  # floats are floats either way


def test_the_supervisor_does_not_fly_a_vehicle_whose_autopilot_failed_its_checks() -> None:
    sup = OffboardSupervisor(OCFG.pre_offboard_stream_s, OCFG.mode_retry_s, OCFG.mode_attempts)
    inp = Inputs(telemetry_ok=True, peer_fresh=True, peer_status=STATUS_READY, arm_requested=True,
                 autopilot_problem="COM_OF_LOSS_T 5 s above 1 s")  # fmt: skip
    for k in range(300):
        inp.now_s = k * 0.01
        act = sup.step(inp)
        assert not act.stream and not act.commands  # no setpoint, no arming
        assert not act.status & STATUS_READY  # and the peer is told this vehicle is not ready
    assert sup.phase == Phase.WAIT_HEALTHY
    inp.autopilot_problem = ""
    act = sup.step(inp)
    assert act.stream and act.status & STATUS_READY and sup.phase == Phase.STREAMING


def test_the_formation_is_not_opened_below_the_engage_height() -> None:
    """Armed and streamed long enough, but too low above home: no OFFBOARD until the vehicle has taken off."""
    sup = OffboardSupervisor(OCFG.pre_offboard_stream_s, OCFG.mode_retry_s, OCFG.mode_attempts)
    inp = Inputs(telemetry_ok=True, peer_fresh=True, peer_status=STATUS_READY, autopilot_armed=True,
                 height_problem="lower than 0.5 m above home (the engage height): take off first")  # fmt: skip
    for k in range(500):  # 5 s: far past the pre-offboard stream
        inp.now_s = k * 0.01
        act = sup.step(inp)
        assert "offboard" not in act.commands
    assert sup.phase == Phase.STREAMING and act.stream  # still the proof-of-life stream, ready to go
    inp.height_problem = ""
    inp.now_s += 0.01
    act = sup.step(inp)
    assert sup.phase == Phase.SWITCHING and act.commands == ["offboard"]
