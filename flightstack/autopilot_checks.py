"""The autopilot's own safety parameters that an offboard controller relies on, and the verdict on them (pure).

A dead or stuck companion computer leaves the autopilot flying the last attitude setpoint until its
offboard-loss failsafe, and then doing whatever that failsafe says. So before it arms anything,
``ycable offboard`` reads these back (PARAM_REQUEST_READ) and refuses to fly when they are unsafe for
two vehicles tied by a cable, or warns when they contradict its configuration:

========== ===================== ====================================================================
autopilot  parameter             rule (``configs/offboard.toml [autopilot_checks]``)
========== ===================== ====================================================================
PX4        COM_OF_LOSS_T         at most ``px4_offboard_loss_max_s``, else refuse
PX4        COM_OBL_RC_ACT        one of ``px4_loss_actions`` (Position, Hold), else refuse: Return
                                 flies each vehicle to its own home, Land/Terminate/Disarm drop the pair
PX4        MPC_THR_HOVER         within ``hover_thrust_tolerance`` of ``[thrust] hover_thrust``, else warn
ArduPilot  GUID_TIMEOUT          at most ``ardupilot_guid_timeout_max_s``, else refuse
ArduPilot  GUID_OPTIONS          bit 3 set exactly when ``[ardupilot] thrust_meaning = "thrust"``, else
                                 refuse (the thrust would mean a climb rate, or the other way round)
ArduPilot  MOT_THST_HOVER        within ``hover_thrust_tolerance`` of ``hover_thrust``, else warn
========== ===================== ====================================================================
"""

from __future__ import annotations

import math

from ground.offboard_config import OffboardConfig

GUID_OPTIONS_THRUST_BIT = 8  # ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust
PARAMS = {
    "px4": ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER"),
    "ardupilot": ("GUID_TIMEOUT", "GUID_OPTIONS", "MOT_THST_HOVER"),
}


def check(
    autopilot: str, values: dict[str, float], ocfg: OffboardConfig, hover_thrust: float, thrust_meaning: str
) -> tuple[list[str], list[str]]:
    """(refusals, warnings) for the parameters ``values`` read from an ``autopilot`` ("px4" | "ardupilot").

    A missing or non-finite value is a refusal: what cannot be read cannot be relied on.
    """
    refuse: list[str] = []
    warn: list[str] = []
    for name in PARAMS[autopilot]:
        if name not in values or not math.isfinite(values[name]):
            refuse.append(f"{name} not read")
    if refuse:
        return refuse, warn
    if autopilot == "px4":
        loss_t, action, hover = values["COM_OF_LOSS_T"], values["COM_OBL_RC_ACT"], values["MPC_THR_HOVER"]
        if loss_t > ocfg.px4_offboard_loss_max_s:
            refuse.append(f"COM_OF_LOSS_T {loss_t:g} s above {ocfg.px4_offboard_loss_max_s:g} s: a dead controller's "
                          "last setpoint would be flown that long")  # fmt: skip
        if int(action) not in ocfg.px4_loss_actions:
            allowed = ", ".join(str(a) for a in ocfg.px4_loss_actions)
            refuse.append(f"COM_OBL_RC_ACT {int(action)} is not a hold in place ({allowed} accepted)")
        hover_name = "MPC_THR_HOVER"
    else:
        timeout, options, hover = values["GUID_TIMEOUT"], int(values["GUID_OPTIONS"]), values["MOT_THST_HOVER"]
        if timeout > ocfg.ardupilot_guid_timeout_max_s:
            refuse.append(f"GUID_TIMEOUT {timeout:g} s above {ocfg.ardupilot_guid_timeout_max_s:g} s")
        real_thrust = bool(options & GUID_OPTIONS_THRUST_BIT)
        if real_thrust != (thrust_meaning == "thrust"):
            refuse.append(f"GUID_OPTIONS {options} {'has' if real_thrust else 'lacks'} bit 3 but offboard.toml "
                          f"says thrust_meaning = {thrust_meaning!r}")  # fmt: skip
        hover_name = "MOT_THST_HOVER"
    if abs(hover - hover_thrust) > ocfg.hover_thrust_tolerance:
        warn.append(f"{hover_name} {hover:.3f} differs from the hover thrust {hover_thrust:.3f} "
                    f"({ocfg.hover_thrust_origin()})")  # fmt: skip
    return refuse, warn
