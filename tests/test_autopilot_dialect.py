"""Tests of :mod:`mavlink_bridge.autopilot`: PX4 and ArduPilot mode encodings, SET_ATTITUDE_TARGET, COMMAND_LONG."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.autopilot import TYPE_MASK_ATTITUDE_THRUST, Dialect, command_long, set_attitude_target
from mavlink_bridge.modes import COPTER_GUIDED_NOGPS as ARDUPILOT_GUIDED_NOGPS

PX4 = Dialect("px4")
APM = Dialect("ardupilot")


def px4_mode(main: int, sub: int = 0) -> int:
    return main << 16 | sub << 24


def roundtrip(msg):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    return mav.decode(bytearray(msg.pack(mav)))


# --- modes --------------------------------------------------------------------------------------
def test_autopilot_ids() -> None:
    assert PX4.autopilot_id == mavlink.MAV_AUTOPILOT_PX4
    assert APM.autopilot_id == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    with pytest.raises(KeyError):
        _ = Dialect("betaflight").autopilot_id


def test_px4_mode_params() -> None:
    enabled = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    assert enabled == 1.0
    assert PX4.offboard_params() == (enabled, 6.0, 0.0)
    assert PX4.hold_params() == (enabled, 4.0, 3.0)  # AUTO.LOITER
    assert Dialect("px4", hold_mode=17).hold_params() == (enabled, 4.0, 3.0)  # hold_mode is ArduPilot's only


def test_ardupilot_mode_params() -> None:
    assert APM.offboard_params() == (1.0, 20.0, 0.0)
    assert APM.hold_params() == (1.0, 17.0, 0.0)  # BRAKE by default (LOITER descends without a pilot)
    assert Dialect("ardupilot", hold_mode=4).hold_params() == (1.0, 4.0, 0.0)  # GUIDED
    assert APM.guided_params() == (1.0, 4.0, 0.0)
    assert not APM.streams_before_switch and PX4.streams_before_switch
    assert APM.heartbeat_rate_settable and not PX4.heartbeat_rate_settable  # PX4 v1.16 refuses the interval


@pytest.mark.parametrize(
    ("custom_mode", "offboard", "name"),
    [
        (px4_mode(6), True, "OFFBOARD"),
        (393216, True, "OFFBOARD"),
        (px4_mode(6, 1), True, "OFFBOARD"),  # a sub mode does not change the main mode
        (px4_mode(4, 3), False, "AUTO.LOITER"),
        (50593792, False, "AUTO.LOITER"),
        (px4_mode(4, 4), False, "AUTO.MISSION"),
        (px4_mode(4, 6), False, "AUTO.LAND"),
        (px4_mode(4, 9), False, "AUTO.9"),
        (px4_mode(3), False, "POSCTL"),
        (px4_mode(1), False, "MANUAL"),
        (px4_mode(7), False, "STABILIZED"),
        (px4_mode(9), False, "main 9"),
        (6, False, "main 0"),  # 6 in the low bits is not OFFBOARD
        (0, False, "main 0"),
    ],
)
def test_px4_custom_mode(custom_mode: int, offboard: bool, name: str) -> None:
    assert PX4.is_offboard(custom_mode) is offboard
    assert PX4.mode_name(custom_mode) == name


@pytest.mark.parametrize(
    ("custom_mode", "offboard", "name"),
    [
        (20, True, "GUIDED_NOGPS"),
        (4, False, "GUIDED"),
        (5, False, "LOITER"),
        (17, False, "BRAKE"),
        (0, False, "STABILIZE"),
        (99, False, "mode 99"),
        (px4_mode(6), False, "mode 393216"),
    ],
)
def test_ardupilot_custom_mode(custom_mode: int, offboard: bool, name: str) -> None:
    assert APM.is_offboard(custom_mode) is offboard
    assert APM.mode_name(custom_mode) == name
    assert ARDUPILOT_GUIDED_NOGPS == 20


# --- SET_ATTITUDE_TARGET ------------------------------------------------------------------------
def test_set_attitude_target_fields_and_normalized_quaternion() -> None:
    msg = set_attitude_target(12345, 1, 1, (2.0, 0.0, 0.0, 0.0), 0.4)
    assert msg.get_type() == "SET_ATTITUDE_TARGET"
    assert msg.type_mask == TYPE_MASK_ATTITUDE_THRUST == 7
    assert list(msg.q) == [1.0, 0.0, 0.0, 0.0]
    assert (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate) == (0.0, 0.0, 0.0)
    assert (msg.time_boot_ms, msg.target_system, msg.target_component, msg.thrust) == (12345, 1, 1, 0.4)
    q = (0.9, 0.1, -0.2, 0.3)
    n = math.sqrt(sum(v * v for v in q))
    msg = set_attitude_target(0, 2, 1, q, 0.0)
    assert list(msg.q) == pytest.approx([v / n for v in q], abs=1e-15)
    back = roundtrip(msg)  # what ArduPilot checks: unit to 1e-3 after float32 packing
    assert abs(math.sqrt(sum(v * v for v in back.q)) - 1.0) < 1e-6
    assert back.type_mask == 7 and back.target_system == 2 and back.thrust == 0.0


def test_set_attitude_target_time_wraps_to_uint32() -> None:
    msg = set_attitude_target(2**32 + 5, 1, 1, (1.0, 0.0, 0.0, 0.0), 1.0)
    assert msg.time_boot_ms == 5
    assert roundtrip(msg).thrust == 1.0


@pytest.mark.parametrize(
    ("q", "thrust"),
    [
        ((math.nan, 0.0, 0.0, 0.0), 0.5),
        ((1.0, math.inf, 0.0, 0.0), 0.5),
        ((1.0, 0.0, 0.0, 0.0), math.nan),
        ((1.0, 0.0, 0.0, 0.0), math.inf),
        ((1.0, 0.0, 0.0, 0.0), 1.5),
        ((1.0, 0.0, 0.0, 0.0), -0.01),
        ((0.0, 0.0, 0.0, 0.0), 0.5),  # no attitude at all
        ((0.3, 0.0, 0.0, 0.0), 0.5),  # far from unit: corrupt, not rounding
    ],
)
def test_set_attitude_target_refuses_bad_values(q: tuple[float, ...], thrust: float) -> None:
    with pytest.raises(ValueError, match="refusing"):
        set_attitude_target(0, 1, 1, q, thrust)


# --- COMMAND_LONG -------------------------------------------------------------------------------
def test_command_long_pads_params() -> None:
    msg = command_long(1, 1, mavlink.MAV_CMD_DO_SET_MODE, PX4.hold_params())
    params = [getattr(msg, f"param{i}") for i in range(1, 8)]
    assert params == [1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0]
    assert (msg.target_system, msg.target_component, msg.command, msg.confirmation) == (1, 1, 176, 0)
    back = roundtrip(command_long(3, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), confirmation=2))
    assert back.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and back.param1 == 1.0 and back.confirmation == 2
    assert back.target_system == 3
