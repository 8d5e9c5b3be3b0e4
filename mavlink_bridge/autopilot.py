"""What differs between PX4 and ArduPilot Copter for an offboard attitude controller (pure, no I/O).

* PX4: HEARTBEAT ``custom_mode`` = main << 16 | sub << 24 (px4_custom_mode.h); OFFBOARD is main 6,
  the hold we hand back to is AUTO.LOITER (main 4, sub 3). MAV_CMD_DO_SET_MODE: param1 =
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main, param3 = sub.
* ArduPilot Copter: ``custom_mode`` is the mode number; GUIDED_NOGPS = 20 takes SET_ATTITUDE_TARGET
  without a position estimate (and GUIDED = 4 flies it as well); the hold is BRAKE = 17 by default (or
  GUIDED; never LOITER, which follows the throttle stick and descends without a pilot).
  MAV_CMD_DO_SET_MODE: param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = the mode number.

Both take SET_ATTITUDE_TARGET with ``type_mask`` = ignore the three body rates (attitude + thrust);
ArduPilot rejects a quaternion that is not unit to 1e-3, so the quaternion is normalized here.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.modes import (
    COPTER_GUIDED,
    COPTER_GUIDED_NOGPS,
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    copter_mode_name,
    px4_main_sub,
    px4_mode_name,
)

GRIPPER_INSTANCE = 1.0  # MAV_CMD_DO_GRIPPER param1: the one gripper (PX4 and ArduPilot have one output)
AUTOPILOT_IDS = {"px4": mavlink.MAV_AUTOPILOT_PX4, "ardupilot": mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}

TYPE_MASK_ATTITUDE_THRUST = 1 | 2 | 4  # ignore roll, pitch and yaw rate: follow q and thrust
CUSTOM_MODE_ENABLED = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
UINT32_MAX = 0xFFFFFFFF


@dataclass(frozen=True)
class Dialect:
    """Mode numbers and names of one autopilot."""

    name: str
    hold_mode: int = 17  # ArduPilot only: the mode number to hand back to (BRAKE; offboard.toml [ardupilot])

    @property
    def autopilot_id(self) -> int:
        return AUTOPILOT_IDS[self.name]

    def offboard_params(self) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 for the mode that follows our setpoints."""
        if self.name == "px4":
            return CUSTOM_MODE_ENABLED, float(PX4_MAIN_MODE_OFFBOARD), 0.0
        return CUSTOM_MODE_ENABLED, float(COPTER_GUIDED_NOGPS), 0.0

    def guided_params(self) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 of ArduCopter's GUIDED (where it arms for a take-off and flies position targets)."""
        if self.name != "ardupilot":
            raise ValueError("GUIDED is ArduCopter's mode")
        return CUSTOM_MODE_ENABLED, float(COPTER_GUIDED), 0.0

    def hold_params(self) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 of the autopilot's own position hold."""
        if self.name == "px4":
            return CUSTOM_MODE_ENABLED, float(PX4_MAIN_MODE_AUTO), float(PX4_AUTO_SUB_MODE_LOITER)
        return CUSTOM_MODE_ENABLED, float(self.hold_mode), 0.0

    @property
    def streams_before_switch(self) -> bool:
        """PX4 refuses OFFBOARD without a setpoint stream for more than 1 s before the switch; ArduCopter needs
        none, and must get none: in GUIDED (its take-off) it flies SET_ATTITUDE_TARGET, which would end the
        take-off it is climbing in."""
        return self.name == "px4"

    @property
    def heartbeat_rate_settable(self) -> bool:
        """ArduPilot takes MAV_CMD_SET_MESSAGE_INTERVAL for HEARTBEAT; PX4 v1.16 refuses it (MAV_RESULT_FAILED,
        measured on its SITL): its HEARTBEAT stays at 1 Hz."""
        return self.name == "ardupilot"

    @property
    def params_bytewise(self) -> bool:
        """PX4 sends an INT32 parameter's bits in PARAM_VALUE's float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_
        BYTEWISE); ArduPilot sends the number itself (PARAM_ENCODE_C_CAST)."""
        return self.name == "px4"

    def param_value(self, value: float, param_type: int) -> float:
        """The number a PARAM_VALUE holds, decoded the way this autopilot encodes it."""
        return decode_param_value(value, param_type, self.params_bytewise)

    def takeoff_params(self, home_alt_amsl_m: float, height_m: float) -> tuple[float, ...]:
        """MAV_CMD_NAV_TAKEOFF param1..7: straight up to ``height_m`` above home, here (lat/lon NaN: current).

        PX4 takes param7 as an altitude AMSL (AUTO.TAKEOFF, then AUTO.LOITER there); ArduPilot as metres
        above home, and only in GUIDED mode.
        """
        if self.name == "px4":
            nan = math.nan
            return 0.0, 0.0, 0.0, nan, nan, nan, home_alt_amsl_m + height_m
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, height_m

    def is_offboard(self, custom_mode: int) -> bool:
        if self.name == "px4":
            return px4_main_sub(custom_mode)[0] == PX4_MAIN_MODE_OFFBOARD
        return custom_mode == COPTER_GUIDED_NOGPS

    def mode_name(self, custom_mode: int) -> str:
        return px4_mode_name(custom_mode) if self.name == "px4" else copter_mode_name(custom_mode)


def set_attitude_target(
    time_boot_ms: int, target_system: int, target_component: int, q: tuple[float, ...], thrust: float
) -> mavlink.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET with attitude and thrust, body rates ignored; q normalized (w, x, y, z).

    Refuses (ValueError) anything non-finite or a thrust outside 0..1: the callers' last line of defence.
    """
    n = math.sqrt(sum(float(v) * float(v) for v in q))
    if not (math.isfinite(n) and n > 0.5 and math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise ValueError(f"refusing to send q={tuple(q)} thrust={thrust}")
    qn = [float(v) / n for v in q]
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & UINT32_MAX, target_system, target_component, TYPE_MASK_ATTITUDE_THRUST, qn,
        0.0, 0.0, 0.0, float(thrust),
    )  # fmt: skip


def command_long(
    target_system: int, target_component: int, command: int, params: tuple[float, ...], confirmation: int = 0
) -> mavlink.MAVLink_command_long_message:
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, target_component, command, confirmation, *p)


def gripper_release(target_system: int, target_component: int) -> mavlink.MAVLink_command_long_message:
    """MAV_CMD_DO_GRIPPER release: the autopilot's gripper output opens the Y cable's hook."""
    params = (GRIPPER_INSTANCE, float(mavlink.GRIPPER_ACTION_RELEASE))
    return command_long(target_system, target_component, mavlink.MAV_CMD_DO_GRIPPER, params)


INT_PARAM_FORMATS = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}  # fmt: skip


def decode_param_value(value: float, param_type: int, bytewise: bool) -> float:
    """PARAM_VALUE.param_value as a number: an integer type's bytes are in the float when ``bytewise``."""
    fmt = INT_PARAM_FORMATS.get(param_type)
    if fmt is None or not bytewise:
        return float(value)
    raw = struct.pack("<f", value)
    return float(struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0])


def encode_param_value(value: float, param_type: int, bytewise: bool) -> float:
    """The float to put in PARAM_VALUE.param_value for ``value`` (the inverse of ``decode_param_value``)."""
    fmt = INT_PARAM_FORMATS.get(param_type)
    if fmt is None or not bytewise:
        return float(value)
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def param_request_read(
    target_system: int, target_component: int, name: str
) -> mavlink.MAVLink_param_request_read_message:
    """PARAM_REQUEST_READ of ``name`` (index -1: by id)."""
    return mavlink.MAVLink_param_request_read_message(target_system, target_component, name.encode("ascii"), -1)
