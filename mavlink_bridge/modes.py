"""Flight-mode numbers of PX4 and ArduCopter as they appear in HEARTBEAT.custom_mode: the one place.

* PX4 (``src/modules/commander/px4_custom_mode.h``): ``custom_mode = main << 16 | sub << 24``;
  MAV_CMD_DO_SET_MODE takes param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main, param3 = sub.
* ArduCopter (``ArduCopter/mode.h``): ``custom_mode`` is the mode number; DO_SET_MODE takes it as
  param2.

Used by the offboard controllers (:mod:`mavlink_bridge.autopilot`) and by the simulated vehicles
(:mod:`sim_plant.px4_vehicle`, :mod:`sim_plant.arducopter_vehicle`), so both sides agree.
"""

from __future__ import annotations

PX4_MAIN_MODE_SHIFT = 16
PX4_SUB_MODE_SHIFT = 24
PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_OFFBOARD = 6
PX4_AUTO_SUB_MODE_LOITER = 3
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}

COPTER_GUIDED = 4
COPTER_LOITER = 5
COPTER_BRAKE = 17
COPTER_GUIDED_NOGPS = 20
COPTER_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS"}  # fmt: skip


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 mode: main << 16 | sub << 24."""
    return (main << PX4_MAIN_MODE_SHIFT) | (sub << PX4_SUB_MODE_SHIFT)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> PX4_MAIN_MODE_SHIFT) & 0xFF, (custom_mode >> PX4_SUB_MODE_SHIFT) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    main, sub = px4_main_sub(custom_mode)
    name = PX4_MAIN_MODES.get(main, f"main {main}")
    return f"{name}.{PX4_AUTO_SUB_MODES.get(sub, sub)}" if main == PX4_MAIN_MODE_AUTO else name


def copter_mode_name(custom_mode: int) -> str:
    return COPTER_MODES.get(custom_mode, f"mode {custom_mode}")


PX4_CUSTOM_MODE_POSCTL = px4_custom_mode(PX4_MAIN_MODE_POSCTL)
PX4_CUSTOM_MODE_HOLD = px4_custom_mode(PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_MODE_LOITER)  # "Hold" (AUTO.LOITER)
PX4_CUSTOM_MODE_OFFBOARD = px4_custom_mode(PX4_MAIN_MODE_OFFBOARD)
